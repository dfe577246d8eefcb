"""Keyframes where the gripper closes and opens, and interaction segments by change-point detection.

Events: the core paper labels a keyframe where the hand-object distance falls under 5 mm.  A noisy
distance crosses any threshold several times, so the status switches with hysteresis: it closes
when the distance to an object falls under ``close_below`` and stays within a wider band,
``open_above``, for ``close_frames`` samples (a pinch's measured gap reads 0-20 mm: it is seldom
under 5 mm twice in a row), and opens only when the hand has left that object for ``open_frames``
samples (its distance over that band -- ``carried_open`` for an object it carries -- or the fingers
opened off it; see ``gripper_events``).  Where the fingertips are not seen, the distance is infinite
and counts for nothing.  Each event is stamped at the first sample of its run (or, where frames were
missed just before that sample, in the middle of them).

Segments: the interaction-centric paper (sec. III-C) runs PELT on S(t) = [v(t), w(t), d(t)] and
takes t_s = the last change point before each goal frame t_g (here: every gripper event).  v and w
are slopes over a few frames of the demo's smoothed trajectory (``interaction_signals``): an
extracted hand's frame-to-frame jitter, and the zero velocity a finite difference gives before every
frame missed, were changes to PELT.  d is zero while the gripper is closed: it holds what it
touches, though a fixed object's model stays where the drawer was as the hand pulls it (its measured
gap grew through the hold) and a carried one's gap follows the hand's noise.  The goal makes its own
change -- the hand stops at contact, the gap opens at release -- which PELT places up to about 0.4 s
before the event; one just before it would start a segment of a few frames and flip the real start
by the whole interaction as noise moves it by a frame.  So a change point counts as a segment's
start only ``goal_margin`` frames or more before its goal.  And a segment never reaches back past
the event before it: the gripper closing or opening is itself a change of the interaction.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from egoshot.motion.trajectory import window_velocities


@dataclass
class EventConfig:
    close_below: float = 0.005  # m, the core paper's threshold
    open_above: float = 0.025  # m: hysteresis band above it (the gap's noise while pinching)
    close_frames: int = 2  # samples seen in a row, the first under close_below, the rest within open_above
    open_frames: int = 3  # samples over open_above that open it
    carried_open: float = 0.06  # m: the band for an object the hand carries, whose model moves with the
    # hand's noisy pose (its gap reads up to 4 cm while held): mostly the fingers opening tell it is let go
    release_gap: float = 0.012  # m: fingertips this far off the surface they held have let go (a pinch's
    # measured width varies by +-15 mm sample to sample; a hand letting go opens by 30 mm or more)
    grasp_frames: int = 7  # samples from the close's confirmation whose median width is the grasp's
    arrived: float = 0.01  # m: a pinch this close to where the gripper closed had got there
    touching: float = 0.01  # m: fingertips seen this close were touching, wherever the pinch went next (a
    # drawer pulled at once carries it along in its cabinet's frame)
    min_hold_frames: int = 5  # a shorter hold is the hand brushing past, not a grasp
    closing: float = 0.02  # m: a close on a portable object waits for the pinch to be this much narrower
    aperture_samples: int = 30  # than its widest over these samples before: fingers pick a thing up by
    # closing on it from a wider aperture (an open hand around pull-drawer's part read 0 mm from it)


@dataclass
class SegmentConfig:
    # Each signal in units of a typical change: hand speed (m/s), angular speed (rad/s), distance (m).
    # Fixed physical scales, not the data's noise, so that clean and noisy signals segment alike.  The
    # angular one is large: a gripper turned from two fingertips 2-8 cm apart turns by about 1 rad/s
    # of noise even over the slope's window, where the hand holds still.
    scales: tuple[float, float, float] = (0.05, 2.0, 0.02)
    penalty: float = 30.0  # PELT penalty per signal, in those units squared (larger = fewer changes): at 10,
    # changes within a slow stretch (a carry, a hand easing in) came and went with the extraction's noise
    min_size: int = 8  # samples between change points
    model: str = "l2"
    goal_margin: int = 12  # frames: a change point nearer before a goal than this is the goal's own (at 8,
    # the hand's stop at contact, found 7-10 frames before the grasp, started the segment or did not)
    velocity_window: int = 4  # frames either side of a sample over which v and w are its slopes


def gripper_events(distances: np.ndarray, frames: np.ndarray, config: EventConfig = EventConfig(),
                   width: np.ndarray | None = None, pinch: np.ndarray | None = None,
                   portable: Sequence[bool] | None = None, end: int | None = None) -> list[dict]:
    """[{"frame", "event": "close" | "open", "object": k}] from the hand's distance to each object,
    ``distances`` (K objects, M samples): the gripper closes on the first object that comes close
    and opens when that same object is left (``portable``, per object: the hand may carry it).

    A held object moves with the hand, so its measured distance says little about letting go; the
    fingers' opening does: with the pinch ``width`` (M,), each fingertip is (w - w_grasp) / 2 off the
    surface it held, w_grasp the median width over the first ``grasp_frames`` samples from the one that
    confirmed the close (the fingers have closed there; a close dated back may not have).  The gripper
    opens where the distance stays over ``open_above`` (``carried_open`` if the object is portable), or
    that fingertip gap over ``release_gap``, for ``open_frames`` samples, at the first of them.  Fingers
    closing on an object are often hidden (behind it, or behind the hand): given the ``pinch`` point in
    each object's frame (K, M, 3), a close is dated back over the samples before it where the pinch was
    already within ``arrived`` of where it closed and the fingertips unseen or within the hysteresis
    band (``open_above``: a contact's gap reads that noisy), or the fingertips seen within ``touching``
    of it: the hand had got there.  A portable object is picked up by closing the fingers on it: its close
    waits for the pinch ``width`` to be ``closing`` narrower than its widest over the ``aperture_samples``
    before, and is not dated back over samples where it was not (an open hand around an object reads
    as touching it).  A hold shorter
    than ``min_hold_frames`` samples was the hand brushing past: no events (also where the take ends
    within it).  After letting go, the hand grasps again only once it has been seen over ``open_above``
    from every object (the opening fingers stay near what they put down, and what it stands on).  A
    take that ends while the fingers are letting go (fewer than ``open_frames`` samples left) ends with
    the opening; one whose hand is last seen holding on, given its frame count ``end``, with an opening
    in the middle of the frames after.
    """
    events, holding, run_start, run_len, held_from, let_go, gripped = [], None, 0, 0, 0, 0, 0

    def closing(k: int, j: int) -> bool:  # the fingers have closed from their aperture, where it matters
        if width is None or portable is None or not portable[k]:
            return True
        return bool(width[j] <= width[max(let_go, j - config.aperture_samples):j + 1].max() - config.closing)

    k, w_grasp = 0, 0.0  # the object being closed on, or held; its grasp width
    armed = True  # after letting go, the next grasp comes only once the hand has left
    for i in range(distances.shape[1]):
        seen = np.isfinite(distances[:, i])  # unseen fingertips have not shown the hand left
        armed |= bool(seen.any() and np.all(distances[seen, i] > config.open_above))
        if holding is None and run_len:  # closing on k: the gap stays in the band, where it is seen
            if not np.isfinite(distances[k, i]):
                continue
            switch = distances[k, i] < config.open_above
        elif holding is None:
            k = int(np.argmin(distances[:, i]))
            switch = armed and distances[k, i] < config.close_below and closing(k, i)
        else:
            k = holding
            widening = 0.0
            if width is not None and i >= gripped + config.grasp_frames:
                widening = (width[i] - w_grasp) / 2
            if not np.isfinite(distances[k, i]) and widening <= config.release_gap:
                continue  # the fingertips are not seen and the fingers have not opened: no evidence
            band = config.carried_open if portable is not None and portable[k] else config.open_above
            switch = distances[k, i] > band or widening > config.release_gap
        if switch:
            if run_len == 0:
                run_start = i
            run_len += 1
            if run_len >= (config.close_frames if holding is None else config.open_frames):
                if holding is None:
                    gripped = run_start  # the grasp's width is measured from here, where the fingers have closed
                    if width is not None:
                        w_grasp = float(np.median(width[gripped:gripped + config.grasp_frames]))
                    while pinch is not None and run_start > let_go:
                        before = distances[k, run_start - 1]
                        apart = np.isfinite(before) and before >= config.open_above  # seen off it
                        touching = np.isfinite(before) and before <= config.touching
                        slid = np.linalg.norm(pinch[k, run_start - 1] - pinch[k, i]) >= config.arrived
                        if apart or not closing(k, run_start - 1) or (slid and not touching):
                            break
                        run_start -= 1
                    holding, held_from = k, run_start
                    events.append({"frame": _onset(frames, run_start), "event": "close", "object": k})
                elif run_start - held_from < config.min_hold_frames:
                    holding = None
                    events.pop()
                else:
                    holding, armed, let_go = None, False, i
                    events.append({"frame": _onset(frames, run_start), "event": "open", "object": k})
                run_len = 0
        else:
            run_len = 0
    if holding is not None and run_len and run_start - held_from >= config.min_hold_frames:
        # The take ends as the fingers let go: too few samples are left to confirm it, but no one ends a
        # demonstration holding on, so what evidence there is decides.
        events.append({"frame": _onset(frames, run_start), "event": "open", "object": holding})
    elif holding is not None and end is not None and len(frames) - held_from >= config.min_hold_frames:
        # The hand is last seen holding on and the take ``end``s (its frame count) unseen: it let go
        # somewhere in the rest; as _onset does, the middle of it.
        events.append({"frame": int((frames[-1] + end) // 2), "event": "open", "object": holding})
    elif holding is not None and len(frames) - held_from < config.min_hold_frames:
        events.pop()  # the take ends before the hold lasted longer than a brush past: no grasp
    return events


def _onset(frames: np.ndarray, j: int) -> int:
    """The frame an event first seen at sample j happened: that sample's, or -- where frames were
    missed just before it (the hand hidden or the camera lost) -- the middle of those frames, the
    guess that is off by at most half of them."""
    if j == 0 or frames[j] - frames[j - 1] <= 1:
        return int(frames[j])
    return int((frames[j - 1] + frames[j] + 1) // 2)


def closed_status(frames: np.ndarray, events: list[dict]) -> np.ndarray:
    """(M,) bool: closed between each close event and the next open."""
    closed = np.zeros(len(frames), bool)
    for e in events:
        closed[frames >= e["frame"]] = e["event"] == "close"
    return closed


def interaction_signals(T_obj_gripper: np.ndarray, frames: np.ndarray, fps: float, distance: np.ndarray,
                        closed: np.ndarray, config: SegmentConfig = SegmentConfig()) -> np.ndarray:
    """S(t) = [v, w, d] (M, 3): the gripper's speed and angular speed in the object frame, slopes over
    ``config.velocity_window`` frames either side, and its ``distance`` to the nearest object, zero
    where the gripper is ``closed`` (M,)."""
    vel = window_velocities(T_obj_gripper, frames, fps, config.velocity_window)
    return np.column_stack([np.linalg.norm(vel[:, :3], axis=1), np.linalg.norm(vel[:, 3:], axis=1),
                            np.where(closed, 0.0, distance)])


def change_points(signals: np.ndarray, config: SegmentConfig = SegmentConfig()) -> np.ndarray:
    """Sample indices where PELT (ruptures) finds S(t)'s statistics change; signals (M, D)."""
    import ruptures

    noise = np.median(np.abs(np.diff(signals, axis=0)), axis=0) * 1.4826 / np.sqrt(2)
    z = signals / np.maximum(np.asarray(config.scales), 3 * noise)  # noisier signals need larger changes
    if len(z) < 2 * config.min_size:
        return np.zeros(0, int)
    pelt = ruptures.Pelt(model=config.model, min_size=config.min_size, jump=1)  # jump=1: any sample, not every 5th
    bkps = pelt.fit(z).predict(pen=config.penalty * z.shape[1])
    return np.array(bkps[:-1], int)  # the last "breakpoint" is the end of the signal


def interaction_segments(events: list[dict], cps_frames: np.ndarray, first_frame: int,
                         goal_margin: int = SegmentConfig.goal_margin) -> list[dict]:
    """[{"start", "goal", "event"}]: t_s = max{tau <= t_g - goal_margin}, and no earlier than the event
    before (or the first frame)."""
    segments = []
    for k, e in enumerate(events):
        earliest = events[k - 1]["frame"] if k else first_frame
        before = cps_frames[(cps_frames <= e["frame"] - goal_margin) & (cps_frames >= earliest)]
        segments.append({"start": int(before.max()) if len(before) else int(earliest), "goal": e["frame"],
                         "event": e["event"]})
    return segments
