"""Demonstration proliferation: one demo becomes hundreds of robot training episodes (as BiPD/YOTO do).

A demo is a sequence of **phases**, split at its gripper events.  In each phase the gripper moves
relative to one **reference object**: the object it is about to close on; while it carries a portable
object, the object it puts it down on (the nearest one at the release); a fixed object it pulls or
turns stays the reference.  In its reference frame a phase's trajectory does not depend on where the
objects stand, so a new episode places the objects anew -- the first one in front of the robot,
turned to show it the side the person's hand came from, the others swung around it, moved and turned
(the robot's world may turn them any way) -- scales them, and rebuilds the world trajectory phase by
phase: each phase mapped through its reference's new pose, blended from where its first event happens
over its first half, after an approach from the robot's start pose; closes on portable objects are
bent onto the robot's grasp (``robot_grasp``) and the whole is retimed to the robot's pace (faster moves
split, slower stretches taken faster, through the demo's own poses).  Episodes out of reach or through
the table are dropped.  Each episode also gives recovery episodes: from a random step on, knocked off
its path and brought back (``recovery_episode``), so the policy learns to return to the path, not only
to replay it.

An episode is what a policy sees and does every coarse step (``COARSE_DT``): the reference object's
cloud and the robot state in its frame (``state_vector``), and the directional action to the next step
(linear and angular velocity in that frame, and the gripper command).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from egoshot import geometry as geo
from egoshot.data.demo import Demo
from egoshot.errors import UserError
from egoshot.perception.tracking import PORTABLE_SIZE

COARSE_DT = 0.5  # s: one coarse action; the fine controller (and the robot's control step) runs 10x faster
CARRIED = 0.03  # m: an object that moved this much while gripped was carried
TIP_BELOW, TABLE_GAP = 0.007, 0.003  # m: where fingertips closing from above go (see robot_grasp)
FINGER_HALF_WIDTH = 0.01  # m: the pads' half width (sim/robot.py): points this near the jaws' plane lie between them
PAD_LENGTH, JAW_OPENING = 0.045, 0.08  # m: the pads' length back from the fingertips, the jaws' widest opening
FIXED_REACH = 0.03  # m: how far along the pads' width a close on a fixed object may slide onto what it pinches
HANDLE_WIDTH = 0.3  # a part under this fraction of a portable object's width across the jaws is a handle
HANDLE_DEPTH = 0.03  # m: fingertips closing on a handle from above go at least this far under its top
SQUARE_TURN, SQUARE_REACH, SQUARE_BAND = 35, 0.015, 0.008  # deg, m, m: squaring the jaws to a handle (_square_to)
JAW_CLEARANCE = 0.005  # m: each side, between the open jaws and what they close across (_across_narrow)
PAD_EDGE = 0.005  # m: a part whose points come this near both edges of the pads' width fills them (sampled clouds)
# s either side of a gripper event: the frames whose mean rotation is the event's keypose's.  A pinch's
# closing axis comes from two fingertips a centimetre or two apart, so it turns by tens of degrees from
# one frame to the next where they are pinched or half hidden (pull-drawer's tab, reappearing after 17
# frames hidden: 130 deg, then 81 and 47), and the pose at one instant can put the jaws along a fin
# instead of across it (74 deg off the true grasp's; the mean over the frames around it, 4).
KEY_ROTATION_WINDOW = 0.5
HALF_TURN = np.diag([-1.0, -1.0, 1.0])  # about the gripper's z: the same parallel jaws, thumb and index swapped
FACING_FROM = 0.05  # m: a hand starting this far out (table plane) from an object shows the side it came from
STATE_DIM = 11  # ee position (3) and 6D rotation (6) in the reference frame, gripper closed (1), progress (1)


@dataclass
class ProliferationConfig:
    episodes: int = 200
    dt: float = COARSE_DT
    scale: tuple[float, float] = (0.9, 1.1)  # uniform object scale
    # m: the first reference object's distance from the robot base, out to the executor's workspace edge
    # (0.8 m; pull-drawer's cabinet stands at 0.72-0.78: to 0.70, its carry was never trained from there)
    distance: tuple[float, float] = (0.45, 0.80)
    bearing: float = np.radians(20)  # rad: its direction from the base, about +x
    facing: float = np.radians(25)  # rad: its turn away from showing the robot the side the hand came from
    around: float = np.pi  # rad: each other object's place swung about the first one by up to this,
    spread: tuple[float, float] = (0.5, 1.25)  # its distance from the first one scaled by this,
    turn: float = np.pi  # rad: and the object turned about the table normal by up to this
    clearance: float = 0.02  # m: objects placed closer than this (in the table plane) overlap: redrawn
    start: tuple[float, float, float] = (0.35, 0.0, 0.35)  # robot's start: ee position (base frame), pointing down
    start_jitter: float = 0.03  # m
    reach: tuple[tuple[float, ...], ...] = ((0.15, -0.45, 0.0), (0.85, 0.45, 0.6))  # base frame; z 0: table
    approach_speed: float = 0.12  # m/s from the start pose to where the robot joins the demo:
    join: float = 0.15  # m: its first phase's first pose this close to that phase's end (the person's hand
    #                     came from wherever it was; the robot comes from its start pose)
    # A robot's own demo (a pretraining primitive) starts where its expert did, moved with the objects:
    # no approach from ``start``, no join.  Its expert starts low where a task's previous step lets go
    # and lifts off first; joined at 15 cm from its grasp, every episode was a straight descent from
    # above, and in pull-drawer that member drove the fingers, just off the drawer's tab, on toward the
    # part, dragging the drawer shut.
    from_demo_start: bool = False
    # The demo's path at the robot's pace: a person moves faster than the arm may (the executor caps it
    # at 0.25 m/s, 1.5 rad/s); faster steps are split, so that every action is one the arm can follow.
    max_speed: float = 0.2  # m/s
    max_angular_speed: float = 1.0  # rad/s
    # Where the person went slower than that, the robot goes up to this many times faster, to that pace
    # (``_brisk``; 1: the person's time): pull-drawer's person took 12 s over the carry, half of it
    # hovering over the drawer at 3-7 cm/s, and the trials' 40 s ran out.
    speedup: int = 2
    dwell: int = 1  # coarse steps still at each gripper event, for the gripper to act
    robot_grasps: bool = True  # closes on portable objects bent onto ``robot_grasp``'s pose
    # Recovery episodes (``recovery_episode``): per episode, this many more, knocked off its path and back.
    recoveries: int = 1
    recovery_offset: float = 0.06  # m
    recovery_turn: float = np.radians(12)  # rad
    recovery_steps: int = 4  # coarse steps back onto the path
    jitter: float = 0.002  # m: per-point noise of the clouds
    dropout: float = 0.3  # up to this share of each cloud's points dropped
    n_points: int = 512
    seed: int = 0


@dataclass
class Episode:
    clouds: np.ndarray  # (K, n_points, 3) float32: the reference objects' clouds, each in its own frame
    cloud_index: np.ndarray  # (T,) int: the cloud each step sees (its phase's reference object's)
    state: np.ndarray  # (T, STATE_DIM) float32
    action: np.ndarray  # (T, 7) float32: v (m/s), w (rad/s) in the reference frame, gripper (1 closed)
    phase: np.ndarray  # (T,) int
    T_world_ee: np.ndarray  # (T, 4, 4) in the robot's base frame (for checks and plots)
    T_world_obj: dict[str, np.ndarray] = field(default_factory=dict)  # where each object was placed
    demo_start: int = 0  # the first step that follows the demo (before it: the approach from the start pose)
    scale: float = 1.0


@dataclass
class DemoPhases:
    """A demo resampled every ``dt`` seconds, as the gripper's pose in each phase's reference frame."""

    references: list[str]  # per phase
    clouds: dict[str, np.ndarray]  # each object's cloud in its own frame
    T_obj_gripper: np.ndarray  # (S, 4, 4): the gripper in the interactive object's frame
    T_obj_other: dict[str, np.ndarray]  # name -> (S, 4, 4): each object in the interactive object's frame
    closed: np.ndarray  # (S,) bool: the gripper command from each sample on (an event's sample: the new one)
    phase: np.ndarray  # (S,) int
    T_first_other: dict[str, np.ndarray] = field(default_factory=dict)  # demo place of each object, frame of
    #                                                                    references[0], at the first sample
    facing: dict[str, np.ndarray] = field(default_factory=dict)  # per object, unit (x, y): toward the
    #                                                              hand's start, in its own frame

    @property
    def n_events(self) -> int:
        return len(self.references) - 1

    def in_frame(self, name: str, idx) -> np.ndarray:
        """The gripper at samples ``idx`` in object ``name``'s frame."""
        return np.linalg.inv(self.T_obj_other[name][idx]) @ self.T_obj_gripper[idx]

    def keyposes(self) -> list[np.ndarray]:
        """Per event: the gripper's pose at it, in the frame of the phase it ends."""
        firsts = [int(np.argmax(self.phase == k + 1)) for k in range(self.n_events)]
        return [self.in_frame(self.references[k], [i])[0] for k, i in enumerate(firsts)]

    @property
    def T_ref_gripper(self) -> np.ndarray:
        """(S, 4, 4): each sample in its own phase's reference frame."""
        return np.stack([self.in_frame(self.references[k], i) for i, k in enumerate(self.phase)])


def own_clouds(demo: Demo) -> dict[str, np.ndarray]:
    """Each object's cloud in its own frame (the demo stores them in the interactive object's frame)."""
    ref = int(demo.meta.get("reference_frame", demo.frames[0]))
    out = {demo.objects[0]: demo.clouds["object"]}
    for name in demo.objects[1:]:
        out[name] = geo.transform_points(np.linalg.inv(demo.T_obj_other[name][ref]), demo.clouds[name])
    return out


def poses_in_main(demo: Demo) -> dict[str, np.ndarray]:
    """Per object, (N, 4, 4): its pose in the interactive object's frame at every recording frame,
    gaps filled from the nearest tracked frame."""
    out = {demo.objects[0]: np.broadcast_to(np.eye(4), (demo.n_frames, 4, 4)).copy()}
    for name in demo.objects[1:]:
        T = demo.T_obj_other[name]
        ok = np.flatnonzero(np.isfinite(T[:, 0, 0]))
        if not len(ok):
            raise UserError(f"object {name} of the demo was never tracked: re-extract the demo")
        out[name] = T[ok[np.abs(np.arange(len(T))[:, None] - ok[None]).argmin(axis=1)]]
    return out


def _moved(demo: Demo, name: str, frames: tuple[int, int], clouds: dict[str, np.ndarray],
           T_main: dict[str, np.ndarray]) -> bool:
    """Whether object ``name`` moved at any time between two frames (its grasp and its release), relative
    to the largest other object (the furniture stays put): a carried object did -- also one put back
    where it stood, as a container lifted, poured out and put back --, a drawer's handle did not, much."""
    others = [o for o in demo.objects if o != name]
    if not others:
        return False
    base = max(others, key=lambda o: np.ptp(clouds[o][:, :2], axis=0).max())
    span = slice(frames[0], frames[1] + 1)
    rel = np.linalg.inv(T_main[base][span]) @ T_main[name][span]
    return bool(np.linalg.norm(rel[:, :3, 3] - rel[0, :3, 3], axis=1).max() > CARRIED)


def phase_references(demo: Demo, clouds: dict[str, np.ndarray], T_main: dict[str, np.ndarray]) -> list[str]:
    """The reference object of each phase (len(events) + 1), as the module docstring says; ``T_main``
    from ``poses_in_main``."""
    refs, closed_at = [], {}
    for e in demo.events:
        name, at = e["object"], min(e["frame"], demo.n_frames - 1)
        if e["event"] == "close":
            closed_at[name] = at
            refs.append(name)
            continue
        portable = np.ptp(clouds[name][:, :2], axis=0).max() < PORTABLE_SIZE
        if not (portable and _moved(demo, name, (closed_at.get(name, 0), at), clouds, T_main)):
            refs.append(name)  # a fixed object pulled or turned, or nothing carried
            continue
        # A carried object let go: the reference is what it was put on (the nearest other object).
        centre = T_main[name][at] @ np.append(clouds[name].mean(axis=0), 1.0)
        others = [o for o in demo.objects if o != name]
        refs.append(min(others, key=lambda o: np.linalg.norm(
            geo.transform_points(T_main[o][at], clouds[o]).mean(axis=0) - centre[:3])))
    return refs + [refs[-1] if refs else demo.objects[0]]


def demo_phases(demo: Demo, dt: float = COARSE_DT, dwell: int = 1) -> DemoPhases:
    clouds = own_clouds(demo)
    T_main = poses_in_main(demo)
    refs = phase_references(demo, clouds, T_main)
    t = demo.timestamps
    times = np.arange(t[0], t[-1] + 1e-9, dt)
    event_t = np.array([e["frame"] / demo.fps for e in demo.events])
    # Each event gets a sample of its own at its time, then `dwell` more, still, with the new command.
    slot = lambda x: np.round((x - t[0]) / dt)  # noqa: E731 -- the grid sample an event takes the place of
    times = np.sort(np.concatenate([times[~np.isin(slot(times), slot(event_t))], event_t]))
    G = _interpolate_poses(t, demo.T_obj_gripper, times)
    for te in event_t:
        near = np.abs(t - te) <= KEY_ROTATION_WINDOW
        if near.sum() >= 3:
            at = np.isclose(times, te)
            G[at, :3, :3] = jaw_mean_rotation(demo.T_obj_gripper[near, :3, :3], G[at][0, :3, :3])
    frames = np.clip(np.round(times * demo.fps).astype(int), 0, demo.n_frames - 1)
    phase = np.searchsorted(event_t, times, side="right")  # events passed (an event's own sample: after it)
    closed = np.array([_closed_after(demo.events[:k]) for k in phase])
    idx = np.concatenate([[i] * (1 + dwell * (i > 0 and phase[i] != phase[i - 1])) for i in range(len(times))])
    first = frames[0]
    T_first = {o: np.linalg.inv(T_main[refs[0]][first]) @ T_main[o][first] for o in demo.objects}
    # Each object's side toward the hand's start, where the hand starts out to one side of it (the robot's
    # arm comes from its base; the camera on a person's head may look from well off that side: 54 deg on
    # pull-drawer's demo, which turned the cabinet's front that far from the robot in training); else
    # toward the person's camera; else +x.
    ref = int(demo.meta.get("reference_frame", demo.frames[0]))
    camera_seen = np.isfinite(demo.T_cam_obj[ref]).all()
    facing = {}
    for o in demo.objects:
        side = (np.linalg.inv(T_main[o][frames[0]]) @ G[0])[:2, 3] - clouds[o][:, :2].mean(axis=0)
        if np.linalg.norm(side) <= FACING_FROM:
            side = np.linalg.inv(demo.T_cam_obj[ref] @ T_main[o][ref])[:2, 3] if camera_seen else np.zeros(2)
        facing[o] = side / np.linalg.norm(side) if np.linalg.norm(side) > 1e-6 else np.array([1.0, 0.0])
    others = {o: T_main[o][frames][idx] for o in demo.objects}
    return DemoPhases(references=refs, clouds=clouds, T_obj_gripper=G[idx], T_obj_other=others, closed=closed[idx],
                      phase=phase[idx], T_first_other=T_first, facing=facing)


def jaw_mean_rotation(R: np.ndarray, near: np.ndarray, outlier: float = np.radians(45)) -> np.ndarray:
    """The mean (scipy's chordal one) of a parallel gripper's rotations ``R`` (N, 3, 3), each taken as
    itself or turned half a turn about its z, whichever is nearer the others (the same jaws: thumb and
    index swapped), after dropping those over ``outlier`` from the medoid; returned in the sign nearer
    ``near``."""
    both = np.stack([R, R @ HALF_TURN])  # (2, N, 3, 3)
    pair = np.minimum(*(geo.rotation_distances(b[:, None], R[None]) for b in both))  # (N, N)
    medoid = R[int(np.argmin(pair.sum(axis=1)))]
    flipped = geo.rotation_distances(both[1], medoid) < geo.rotation_distances(both[0], medoid)
    aligned = np.where(flipped[:, None, None], both[1], both[0])
    keep = geo.rotation_distances(aligned, medoid) <= outlier
    mean = Rotation.from_matrix(aligned[keep]).mean().as_matrix()
    nearer = geo.rotation_distances(mean, near) <= geo.rotation_distances(mean @ HALF_TURN, near)
    return mean if nearer else mean @ HALF_TURN


def jaw_rotation_distance(A: np.ndarray, B: np.ndarray) -> float:
    """The angle (rad) between two parallel grippers' rotations, half a turn about z being the same jaws."""
    return min(geo.rotation_distance(A, B), geo.rotation_distance(A @ HALF_TURN, B))


def _closed_after(events: list[dict]) -> bool:
    return bool(events) and events[-1]["event"] == "close"


def _interpolate_poses(t: np.ndarray, T: np.ndarray, times: np.ndarray) -> np.ndarray:
    """Poses at ``times``: positions linearly, rotations by slerp, across gaps in ``t``."""
    out = np.tile(np.eye(4), (len(times), 1, 1))
    for k in range(3):
        out[:, k, 3] = np.interp(times, t, T[:, k, 3])
    if len(t) == 1:
        out[:, :3, :3] = T[0, :3, :3]
    else:
        out[:, :3, :3] = Slerp(t, Rotation.from_matrix(T[:, :3, :3]))(np.clip(times, t[0], t[-1])).as_matrix()
    return out


def robot_grasp(key: np.ndarray, cloud: np.ndarray) -> np.ndarray:
    """The pose a parallel gripper closes at, for a hand's grasp pose ``key`` on a free-standing portable
    object (``cloud`` in the same frame, z up from the table); the demo's pose is a few mm off (the
    hand is seen, not measured), and a hand is not a gripper.  A hand's pinch may roll, but jaws
    closing on a standing object must close level: the closing axis (y) is put in the table plane, the
    approach kept.  A handle near the hand's place (``_handle``: pour-seasoning's tab) is gripped, the
    jaws centred across it and turned to lie flat on it (``_square_to``), from above at least
    HANDLE_DEPTH under its top: across the container's
    middle the pads met a round wall, which turned in them by 20-60 deg as it was carried.  Otherwise
    the pads must cover the object's middle, or the pinch squeezes it out instead of lifting it: from
    above, the fingertips (the ee point) go ``TIP_BELOW`` under the middle (never closer than
    ``TABLE_GAP`` to the table); from the side, the pose is raised to at least the middle.  And the
    jaws must straddle the object: along the closing axis the pose goes to the middle of the object's
    points between the fingers (a pinch seen 1 cm off a grape's middle puts one finger on its top,
    which rolls it away); along the fingers' width, on an object long along them the hand's place is
    kept (a tube held by its end) as far as the pads still rest wholly on it, and a compact one is
    gripped across its middle (a wheel pinched 1 cm off it sits at a pad's edge, and slides out as the
    wrist turns).  Other grasps are the hand's."""
    if np.ptp(cloud[:, :2], axis=0).max() >= PORTABLE_SIZE:
        return key
    key = key.copy()
    y = key[:3, 1] - key[2, 1] * np.array([0.0, 0.0, 1.0])
    if np.linalg.norm(y) > 1e-6:
        y /= np.linalg.norm(y)
        z = key[:3, 2] - (key[:3, 2] @ y) * y
        z /= np.linalg.norm(z)
        key[:3, :3] = np.stack([np.cross(y, z), y, z], axis=1)
    key = _across_narrow(key, cloud)
    from_above = key[2, 2] < -np.cos(np.radians(45))
    handle = _handle(cloud, key) if from_above else None
    if handle is not None:
        return handle
    middle = 0.5 * cloud[:, 2].max()
    if from_above:
        key[2, 3] = max(middle - TIP_BELOW, TABLE_GAP)
    else:
        key[2, 3] = max(key[2, 3], middle)
    local = (cloud - key[:3, 3]) @ key[:3, :3]
    (x_lo, y_lo), (x_hi, y_hi) = np.percentile(local[:, :2], [2, 98], axis=0)  # a stray point is no edge
    if x_hi - x_lo > 2 * (y_hi - y_lo):  # long along the pads: the hand's place, the pads wholly on it
        dx = float(np.clip(0.0, x_lo + FINGER_HALF_WIDTH, max(x_lo, x_hi - FINGER_HALF_WIDTH)))
    else:  # compact: the jaws close across its middle
        dx = 0.5 * (x_lo + x_hi)
    between = local[np.abs(local[:, 0] - dx) < FINGER_HALF_WIDTH]
    dy = 0.5 * (between[:, 1].min() + between[:, 1].max()) if len(between) else 0.0
    key[:2, 3] += (dx * key[:3, 0] + dy * key[:3, 1])[:2]  # across the object, at the height set above
    if from_above:
        key[2, 3] = _pinch_height(key, cloud)
    return key


def _pinch_height(key: np.ndarray, cloud: np.ndarray) -> float:
    """The fingertips' height (z over the table) for ``key``, closing from above on ``cloud``: its own,
    unless what the pads would touch there -- the object's points in the column under the pads (level:
    a tilted gripper's own x leans into what stands above), TIP_BELOW to PAD_LENGTH over the tips -- is
    off the middle of the span the jaws close across: the jaws close together, so one pad would meet it
    alone, or none would.  Then the highest height, down to TABLE_GAP, at which it is centred (within
    JAW_CLEARANCE).  pull-drawer's bracket, pinched 7 mm under half its height: across its 1.2 cm plate
    the tips were 3 mm over it and closed on air; along it, on its 4.4 cm flange at one end alone (5 of
    10 development trials closed on it and missed).  A knob on a wider base is pinched by the knob, centred."""
    y = key[:3, 1]
    x = np.cross(y, [0.0, 0.0, 1.0])
    offset = cloud - key[:3, 3]
    pads = np.abs(offset @ x) < FINGER_HALF_WIDTH
    if not np.any(pads):
        return float(key[2, 3])
    across, heights = offset[pads] @ y, cloud[pads, 2]
    middle = 0.5 * (across.min() + across.max())
    for tip in np.arange(key[2, 3], TABLE_GAP - 1e-9, -0.001):
        touched = across[(heights >= tip + TIP_BELOW) & (heights <= tip + PAD_LENGTH)]
        if len(touched) and abs(0.5 * (touched.min() + touched.max()) - middle) < JAW_CLEARANCE:
            return float(tip)
    return float(key[2, 3])


def _across_narrow(key: np.ndarray, cloud: np.ndarray) -> np.ndarray:
    """``key`` (its jaws level), on a portable object (``cloud``), turned about the vertical where the jaws
    could not close across it: what lies between the pads at the object's middle is wider than the jaws
    open (less JAW_CLEARANCE either side).  Then the turn (to a degree, up to a quarter turn either way) is
    the least one within JAW_CLEARANCE of the narrowest there.  A grasp taught on a round part carries
    its turn to a long one (open-box's controller, 8 x 4.4 cm and its grips: where the demo's turn put
    the closing axis within 25 deg of its length, 10 cm of it lay across the jaws, and the grab missed
    in 3 of 3 such trials, the fingers on its top or on a grip).  An object that fits keeps the hand's turn."""
    def across(R: np.ndarray) -> float:
        local = (cloud - key[:3, 3]) @ R
        x_lo, x_hi = np.percentile(local[:, 0], [2, 98])  # a stray point is no edge
        band = local[np.abs(local[:, 0] - 0.5 * (x_lo + x_hi)) < FINGER_HALF_WIDTH, 1]
        return float(np.subtract(*np.percentile(band, [98, 2]))) if len(band) >= 5 else np.inf

    if across(key[:3, :3]) <= JAW_OPENING - 2 * JAW_CLEARANCE:
        return key
    turned = [geo.axis_angle_to_matrix([0.0, 0.0, t]) @ key[:3, :3] for t in _turns_least_first(90)]
    widths = np.array([across(R) for R in turned])
    if not np.isfinite(widths.min()):
        return key
    out = key.copy()
    out[:3, :3] = turned[int(np.argmax(widths <= widths.min() + JAW_CLEARANCE))]
    return out


def _turns_least_first(most: int) -> np.ndarray:
    """Turns (rad) of whole degrees up to ``most`` either way, the least first (minus before plus)."""
    turns = np.radians(np.arange(-most, most + 1, 1.0))
    return turns[np.argsort(np.abs(turns), kind="stable")]


def _handle(cloud: np.ndarray, key: np.ndarray) -> np.ndarray | None:
    """A handle near a pinch from above (``key``, its jaws level, on an object's points ``cloud``): a
    part that sticks up or out of the object, thinner across the jaws than HANDLE_WIDTH of the object
    is, with the pads wholly on it (its points reach both edges of the pads' width), within FIXED_REACH
    of the pinch along the pads' width.  The pinch moved onto it, the jaws centred across it and the
    fingertips at least HANDLE_DEPTH under its top; None where there is none.  Seen from above, so in
    the table plane: a pinch tilted 15 deg would cut a tall handle's points aslant.  (A disc's rim is
    thin too, but only over a sliver narrower than the pads.)"""
    y = key[:3, 1]
    x = np.cross(y, [0.0, 0.0, 1.0])
    x *= np.sign(x @ key[:3, 0])  # the pads' width, level, on the gripper's x side
    local = np.column_stack([(cloud - key[:3, 3]) @ x, (cloud - key[:3, 3]) @ y])
    width = np.subtract(*np.percentile(local[:, 1], [98, 2]))  # a stray point is no edge
    jaws = np.abs(local[:, 1]) < JAW_OPENING / 2
    for dx in sorted(np.arange(-FIXED_REACH, FIXED_REACH + 1e-9, 0.002), key=abs):
        pads = jaws & (np.abs(local[:, 0] - dx) < FINGER_HALF_WIDTH)
        part = local[pads]
        if (len(part) >= 5 and np.ptp(part[:, 1]) < HANDLE_WIDTH * width
                and part[:, 0].min() < dx - FINGER_HALF_WIDTH + PAD_EDGE
                and part[:, 0].max() > dx + FINGER_HALF_WIDTH - PAD_EDGE):
            out = key.copy()
            out[:3, 3] += dx * x + 0.5 * (part[:, 1].min() + part[:, 1].max()) * y
            out[2, 3] = max(min(key[2, 3], cloud[pads, 2].max() - HANDLE_DEPTH), cloud[pads, 2].min() + TABLE_GAP)
            return _square_to(out, x, y, cloud)
    return None


def _square_to(key: np.ndarray, x: np.ndarray, y: np.ndarray, cloud: np.ndarray) -> np.ndarray:
    """``key``, on a handle (level directions: ``x`` the pads' width, ``y`` the closing axis), turned
    about the vertical so that its pads lie flat on it, and centred across it again.  Closing at an
    angle to a flat tab squares the tab to the pads, and the container turns in the hand by as much
    (pour-seasoning, 8 trials: jaws 7-21 deg off the tab, the container then 4-27 deg turned in the
    hand, one 57; set down that far from upright, it fell over).  The turn, to a degree within
    SQUARE_TURN, is the one under which the handle's points -- SQUARE_REACH either side of the pinch
    along it, SQUARE_BAND across -- bunch up most across it (in 1 mm bins): each of its faces falls on
    one line.  (Their long axis would do if both faces were seen alike; a face seen to the root and the
    other only at the tip tilt it.)"""
    offset = cloud - key[:3, 3]
    best, best_score = 0.0, 0.0
    for turn in _turns_least_first(SQUARE_TURN):  # on a tie, the least turn
        along = offset @ (np.cos(turn) * x + np.sin(turn) * y)
        across = offset @ (np.cos(turn) * y - np.sin(turn) * x)
        part = across[(np.abs(along) < SQUARE_REACH) & (np.abs(across) < SQUARE_BAND)]
        if len(part) < 5:
            continue
        counts, _ = np.histogram(part, bins=int(round(2 * SQUARE_BAND * 1000)), range=(-SQUARE_BAND, SQUARE_BAND))
        score = np.sum(counts ** 2) / len(part) ** 2
        if score > best_score:
            best, best_score = float(turn), score
    out = key.copy()
    out[:3, :3] = geo.axis_angle_to_matrix(best * np.cross(x, y)) @ key[:3, :3]  # x toward y: about the vertical
    x, y = np.cos(best) * x + np.sin(best) * y, np.cos(best) * y - np.sin(best) * x
    across = offset @ y
    between = across[(np.abs(offset @ x) < FINGER_HALF_WIDTH) & (np.abs(across) < SQUARE_BAND)]
    if len(between):
        out[:3, 3] += 0.5 * (between.min() + between.max()) * y
    return out


def fixed_grasp(key: np.ndarray, cloud: np.ndarray) -> np.ndarray:
    """The pose a parallel gripper closes at, for a hand's grasp pose ``key`` on a fixed object (``cloud``
    in the same frame): the hand pinched a part of it thinner than the jaws open (a case lid's fin, a
    cabinet's tab), seen a centimetre or two off -- the person's pinch behind the fin's middle, then
    the extraction's and the robot's registration errors -- and there the pads would close on the lid
    behind the fin (open-box: traced, 0.8 cm short of it; in 10 of 10 trials the case stayed shut).
    Along the pads' width (the gripper's x) the pose slides, by up to ``FIXED_REACH``, onto the middle
    of the nearest stretch where the pads have (nearly) the most of the object's points between them
    and none beside the jaws at that depth (a surface wider than the opening cannot be pinched); along
    the closing axis (y) it centres the jaws on those points: the fingers close together, so a fin
    1.7 cm off the middle stops the near finger against it with the far one short of it, and the
    lid's arc then pulls the fin out of that one-sided hold (open-box, traced).  Where there is no
    such stretch, the hand's pose.  Portable objects are ``robot_grasp``'s."""
    if np.ptp(cloud[:, :2], axis=0).max() < PORTABLE_SIZE:
        return key
    local = (cloud - key[:3, 3]) @ key[:3, :3]  # the object's points in the gripper's frame
    along_pads = (local[:, 2] > -PAD_LENGTH) & (local[:, 2] < 0.005)  # the pads' length, and just past the tips
    near = along_pads & (np.abs(local[:, 1]) < JAW_OPENING / 2 + FIXED_REACH)  # between the jaws, or beside them
    between = np.abs(local[:, 1]) < JAW_OPENING / 2
    shifts = np.arange(-FIXED_REACH, FIXED_REACH + 1e-9, 0.002)
    counts = np.zeros(len(shifts))
    for i, dx in enumerate(shifts):
        column = near & (np.abs(local[:, 0] - dx) < FINGER_HALF_WIDTH)
        if not np.any(column & ~between):
            counts[i] = np.count_nonzero(column)
    if counts.max() < 3:  # a pinch needs a few points: a stray one is no fin
        return key
    good = np.flatnonzero(counts >= 0.8 * counts.max())  # sampled clouds: counts vary by a point or two
    runs = np.split(good, np.flatnonzero(np.diff(good) > 1) + 1)
    nearest = min(runs, key=lambda run: np.abs(shifts[run]).min())
    dx = shifts[nearest].mean()
    pinched = local[near & between & (np.abs(local[:, 0] - dx) < FINGER_HALF_WIDTH), 1]
    dy = 0.5 * (pinched.min() + pinched.max()) if len(pinched) else 0.0
    out = key.copy()
    out[:3, 3] += dx * key[:3, 0] + dy * key[:3, 1]
    return out


def state_vector(T_ref_ee: np.ndarray, closed: bool, progress: float) -> np.ndarray:
    """What the policy knows of the robot: ee pose in the reference frame, gripper command, events done."""
    return np.concatenate([T_ref_ee[:3, 3], geo.rot6d_from_matrix(T_ref_ee[:3, :3]), [float(closed), progress]])


def directional_action(T0: np.ndarray, T1: np.ndarray, dt: float, gripper: float) -> np.ndarray:
    v, w = geo.twist_between(T0, T1, dt)
    return np.concatenate([v, w, [gripper]])


def _yaw(angle: float, p=(0.0, 0.0, 0.0)) -> np.ndarray:
    return geo.make_T(Rotation.from_rotvec([0.0, 0.0, angle]).as_matrix(), p)


def _scaled(T: np.ndarray, s: float) -> np.ndarray:
    out = np.array(T, dtype=float)
    out[..., :3, 3] *= s
    return out


def _blend(T: np.ndarray, T_was: np.ndarray, T_is: np.ndarray, n: int) -> np.ndarray:
    """Poses T (S, 4, 4) bent by the offset from T_is to T_was (where the phase's first pose happens, and
    where this phase's frame puts it), in full over the still samples it starts with (the event and
    its dwell), then fading out over n samples."""
    out = T.copy()
    dp = T_was[:3, 3] - T_is[:3, 3]
    dr = geo.matrix_to_axis_angle(T_was[:3, :3] @ T_is[:3, :3].T)
    still = int(np.argmax(~np.all(np.isclose(T, T[0], atol=1e-12), axis=(1, 2)))) or len(T)
    for i in range(len(T)):
        a = 1.0 if i < still else 0.5 * (1 + np.cos(np.pi * min(1.0, (i - still + 1) / n)))  # 1 -> 0
        out[i] = _nudged(T[i], a, dp, dr)
    return out


def _nudged(T: np.ndarray, a: float, dp: np.ndarray, dr: np.ndarray) -> np.ndarray:
    """Pose T moved by the share ``a`` of the offset ``dp`` and turned by that of the rotation vector
    ``dr`` (world frame, about its own position)."""
    out = T.copy()
    out[:3, 3] += a * dp
    out[:3, :3] = geo.axis_angle_to_matrix(a * dr) @ T[:3, :3]
    return out


def _approach(T_from: np.ndarray, T_to: np.ndarray, n: int) -> np.ndarray:
    s = 0.5 * (1 - np.cos(np.pi * np.arange(n) / n))
    rots = Slerp([0.0, 1.0], Rotation.from_matrix(np.stack([T_from[:3, :3], T_to[:3, :3]])))(s).as_matrix()
    out = np.tile(np.eye(4), (n, 1, 1))
    out[:, :3, :3] = rots
    out[:, :3, 3] = T_from[:3, 3] + s[:, None] * (T_to[:3, 3] - T_from[:3, 3])
    return out


def _grasp_as_robot(T: np.ndarray, phases: DemoPhases, kept: np.ndarray, T_world: dict, s: float) -> np.ndarray:
    """World poses T (one per ``kept`` demo sample) bent so that each close on a portable object happens
    at the pose the executor closes at (``robot_grasp``): in full at the event and its dwell, fading in
    over the samples before and out over those after it (half the neighbouring phases each).  A
    sample the bend lowers goes no deeper than the close (the object stood on the table there: a
    noisy demo's hand 1 cm lower just after it would put the jaws into the table)."""
    out = T.copy()
    ph = phases.phase[kept]
    for k in range(phases.n_events):
        if not np.any(ph == k + 1) or not phases.closed[np.flatnonzero(phases.phase == k + 1)[0]]:
            continue  # an opening, or a phase left out
        ref = phases.references[k]
        at = np.flatnonzero(ph == k + 1)
        still = at[np.all(np.isclose(out[at], out[at[0]], atol=1e-12), axis=(1, 2))]  # the event and its dwell
        T_ref = T_world[ref]
        key = np.linalg.inv(T_ref) @ out[still[0]]
        goal = T_ref @ robot_grasp(key, phases.clouds[ref] * s)
        dp = goal[:3, 3] - out[still[0], :3, 3]
        dr = geo.matrix_to_axis_angle(goal[:3, :3] @ out[still[0], :3, :3].T)
        before, after = np.flatnonzero(ph == k), at[len(still):]
        weights = {i: 1.0 for i in still}
        for side, n in ((before[::-1], max(1, len(before) // 2)), (after, max(1, len(after) // 2))):
            for m, i in enumerate(side[:n]):
                weights[i] = 0.5 * (1 + np.cos(np.pi * (m + 1) / (n + 1)))
        for i, a in weights.items():
            out[i] = _nudged(out[i], a, dp, dr)
            out[i, 2, 3] = max(out[i, 2, 3], min(goal[2, 3], T[i, 2, 3]))  # lowered no deeper than the close
    return out


def _brisk(T: np.ndarray, step: float, angle: float, most: int) -> np.ndarray:
    """Indices of the poses T (S, 4, 4) that keep to the robot's pace where the person was slower: a pose
    is skipped while the move from the last kept one to the next stays within ``step`` (m) and ``angle``
    (rad) and spans at most ``most`` of the demo's steps.  The first and the last are kept: the path still
    passes only demo poses."""
    if len(T) <= 2:
        return np.arange(len(T))
    keep = [0]
    for j in range(1, len(T) - 1):
        a, b = T[keep[-1]], T[j + 1]
        if (j + 1 - keep[-1] > most or np.linalg.norm(b[:3, 3] - a[:3, 3]) > step
                or geo.rotation_distance(a[:3, :3], b[:3, :3]) > angle):
            keep.append(j)
    return np.array(keep + [len(T) - 1])


def _retime(T: np.ndarray, step: float, angle: float) -> tuple[np.ndarray, np.ndarray]:
    """Poses T (S, 4, 4) with every move longer than ``step`` (m) or turn wider than ``angle`` (rad) split
    into equal parts (positions linearly, rotations by slerp): the same path, no step faster.  Also,
    per new pose, the sample whose phase and command it has: an inserted pose the move's start's (an
    event happens on arriving at its pose)."""
    out, source = [T[:1]], [0]
    for i, (a, b) in enumerate(zip(T[:-1], T[1:])):
        n = int(np.ceil(max(np.linalg.norm(b[:3, 3] - a[:3, 3]) / step,
                            geo.rotation_distance(a[:3, :3], b[:3, :3]) / angle, 1.0) - 1e-9))
        f = np.arange(1, n + 1) / n
        seg = np.tile(np.eye(4), (n, 1, 1))
        seg[:, :3, 3] = a[:3, 3] + f[:, None] * (b[:3, 3] - a[:3, 3])
        seg[:, :3, :3] = Slerp([0.0, 1.0], Rotation.from_matrix(np.stack([a[:3, :3], b[:3, :3]])))(f).as_matrix()
        seg[-1] = b
        out.append(seg)
        source += [i] * (n - 1) + [i + 1]
    return np.concatenate(out), np.array(source)


def _overlap(T_world: dict, clouds: dict, s: float, clearance: float) -> bool:
    """Whether any two placed objects' footprints come closer than ``clearance``."""
    from scipy.spatial import cKDTree

    flat = {n: geo.transform_points(T, clouds[n] * s)[:, :2] for n, T in T_world.items()}
    names = list(flat)
    return any(cKDTree(flat[a]).query(flat[b])[0].min() < clearance
               for i, a in enumerate(names) for b in names[i + 1:])


def _augment_cloud(cloud: np.ndarray, s: float, config: ProliferationConfig, rng: np.random.Generator) -> np.ndarray:
    from egoshot.policies.encoders import sample_points

    keep = rng.random(len(cloud)) >= rng.uniform(0, config.dropout)
    pts = cloud[keep] if keep.sum() >= 10 else cloud
    pts = sample_points(pts * s, config.n_points)
    return (pts + rng.normal(0, config.jitter, pts.shape)).astype(np.float32)


def make_episode(phases: DemoPhases, config: ProliferationConfig, rng: np.random.Generator) -> Episode | None:
    """One new episode (see the module docstring), or None if it is out of reach or through the table."""
    s = float(rng.uniform(*config.scale))
    r0 = phases.references[0]
    d, bearing = rng.uniform(*config.distance), rng.uniform(-config.bearing, config.bearing)

    centre = d * np.array([np.cos(bearing), np.sin(bearing), 0.0])
    # Turn r0 so that its side toward the hand's start faces the robot's base (+- facing).
    to_base = np.arctan2(-centre[1], -centre[0])
    f = phases.facing[r0]
    T_world = {r0: _yaw(to_base - np.arctan2(f[1], f[0]) + rng.uniform(-config.facing, config.facing), centre)}
    for name, T in phases.T_first_other.items():
        if name != r0:
            place = _scaled(T, s * rng.uniform(*config.spread))
            swing = _yaw(rng.uniform(-config.around, config.around))
            T_world[name] = T_world[r0] @ swing @ place @ _yaw(rng.uniform(-config.turn, config.turn))
    if _overlap(T_world, phases.clouds, s, config.clearance):
        return None
    # The world trajectory, phase by phase, at the robot's pace.
    parts = []
    first = np.flatnonzero(phases.phase == 0)
    if len(first) and not config.from_demo_start:
        T0 = phases.in_frame(phases.references[0], first)
        near = np.linalg.norm(T0[:, :3, 3] - T0[-1, :3, 3], axis=1) <= config.join
        first = first[int(np.argmax(near)):]  # from the first sample within ``join`` of the phase's end
    kept = []  # the demo samples in parts, in order
    for k in range(phases.n_events + 1):
        idx = first if k == 0 else np.flatnonzero(phases.phase == k)
        if not len(idx):
            continue
        in_ref = phases.in_frame(phases.references[k], idx)
        still = 0 if k == 0 else config.dwell  # the event's sample and its dwell stay, as they are
        sel = np.concatenate([np.arange(still), still + _brisk(in_ref[still:], config.max_speed * config.dt,
                                                               config.max_angular_speed * config.dt, config.speedup)])
        idx = idx[sel]
        kept.append(idx)
        P = T_world[phases.references[k]] @ _scaled(in_ref[sel], s)
        if parts:  # the event that starts this phase happens where the previous phase's frame puts it
            prev = phases.references[k - 1]
            T_event = T_world[prev] @ _scaled(phases.in_frame(prev, [idx[0]])[0], s)
            P = _blend(P, T_event, P[0], max(1, len(idx) // 2))
        parts.append(P)
    kept = np.concatenate(kept)
    T_ee = np.concatenate(parts)
    if config.robot_grasps:
        T_ee = _grasp_as_robot(T_ee, phases, kept, T_world, s)
    T_ee, source = _retime(T_ee, config.max_speed * config.dt, config.max_angular_speed * config.dt)
    start = geo.make_T(np.diag([1.0, -1.0, -1.0]),
                       np.asarray(config.start) + rng.uniform(-config.start_jitter, config.start_jitter, 3))
    # As many steps as the move at approach_speed takes, and as the turn does within the arm's angular
    # limit (the cosine profile peaks at pi/2 times its mean).
    turn = np.linalg.norm(geo.matrix_to_axis_angle(T_ee[0, :3, :3] @ start[:3, :3].T))
    n_app = 0 if config.from_demo_start else max(
        2, int(np.ceil(np.linalg.norm(T_ee[0, :3, 3] - start[:3, 3]) / config.approach_speed / config.dt)),
        int(np.ceil(np.pi / 2 * turn / config.max_angular_speed / config.dt)))
    T_ee = np.concatenate([_approach(start, T_ee[0], n_app), T_ee])
    phase = np.concatenate([np.zeros(n_app, int), phases.phase[kept[source]]])
    closed = np.concatenate([np.zeros(n_app, bool), phases.closed[kept[source]]])
    lo, hi = (np.asarray(b) for b in config.reach)
    if np.any(T_ee[:, :3, 3] < lo) or np.any(T_ee[:, :3, 3] > hi):
        return None
    clouds = np.stack([_augment_cloud(phases.clouds[name], s, config, rng) for name in phases.clouds])
    # The executor knows the phase only from its own gripper commands, so a step's frame, state and
    # action belong to the phase before its command is given: the event's step still sits in the old
    # phase, and issues the new command.
    seen_phase = np.concatenate([[0], phase[:-1]])
    command_before = np.concatenate([[False], closed[:-1]])
    return _policy_view(phases, T_world, clouds, T_ee, seen_phase, command_before, closed, config.dt,
                        demo_start=n_app, scale=s)


def _policy_view(phases: DemoPhases, T_world: dict, clouds: np.ndarray, T_ee: np.ndarray, seen_phase: np.ndarray,
                 command_before: np.ndarray, closed: np.ndarray, dt: float, demo_start: int = 0,
                 scale: float = 1.0) -> Episode:
    """The episode along the world path ``T_ee``: per step, the phase and gripper command the
    executor knows before it, and the command it gives."""
    names = list(phases.clouds)
    n = len(T_ee)
    cloud_index = np.empty(n, int)
    state = np.empty((n, STATE_DIM), np.float32)
    action = np.empty((n, 7), np.float32)
    for j in range(n):
        ref = phases.references[seen_phase[j]]
        T_inv = np.linalg.inv(T_world[ref])
        cloud_index[j] = names.index(ref)
        state[j] = state_vector(T_inv @ T_ee[j], command_before[j], seen_phase[j] / max(1, phases.n_events))
        nxt = min(j + 1, n - 1)
        action[j] = directional_action(T_inv @ T_ee[j], T_inv @ T_ee[nxt], dt, float(closed[j]))
    return Episode(clouds=clouds, cloud_index=cloud_index, state=state, action=action, phase=seen_phase,
                   T_world_ee=T_ee, T_world_obj=T_world, demo_start=demo_start, scale=scale)


def recovery_episode(ep: Episode, phases: DemoPhases, config: ProliferationConfig,
                     rng: np.random.Generator) -> Episode | None:
    """``ep`` from a random step on, knocked off its path there (up to ``recovery_offset`` and
    ``recovery_turn``) and brought back onto it over ``recovery_steps`` steps, within one phase (as
    DART does for behaviour cloning): a policy trained on the path alone replays its motion from
    wherever its own imprecision leaves the arm, and drifts further; one that has seen the way back
    returns.  None if no phase is long enough or the knocked path leaves the robot's reach."""
    n, m = len(ep.state), config.recovery_steps
    j = np.arange(max(1, ep.demo_start), n - m - 1)
    j = j[ep.phase[j - 1] == ep.phase[j + m + 1]]  # no event from j - 1 to j + m
    if not len(j):
        return None
    j = int(rng.choice(j))
    direction = rng.normal(size=(2, 3))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    dp = direction[0] * config.recovery_offset * rng.random() ** (1 / 3)  # uniform in the ball
    dr = direction[1] * config.recovery_turn * rng.random()
    fade = np.concatenate([[1.0], 0.5 * (1 + np.cos(np.pi * np.arange(m + 1) / m))])  # steps j-1 .. j+m
    T = ep.T_world_ee[j - 1:].copy()
    for i, a in enumerate(fade):
        T[i] = _nudged(T[i], a, dp, dr)
    lo, hi = (np.asarray(b) for b in config.reach)
    if np.any(T[:, :3, 3] < lo) or np.any(T[:, :3, 3] > hi):
        return None
    return _policy_view(phases, ep.T_world_obj, ep.clouds, T, ep.phase[j - 1:], ep.state[j - 1:, 9] > 0.5,
                        ep.action[j - 1:, 6] > 0.5, config.dt, demo_start=max(0, ep.demo_start - j + 1),
                        scale=ep.scale)


def proliferate(demo: Demo, config: ProliferationConfig = ProliferationConfig(), progress: bool = False,
                phases: DemoPhases | None = None) -> list[Episode]:
    """``config.episodes`` valid episodes from one demo (drawing more where some are dropped), then
    ``config.recoveries`` recovery episodes of each (fewer where they leave the reach); ``phases``: the
    demo's ``demo_phases`` at ``config``'s dt and dwell, if the caller has them already."""
    from tqdm import tqdm

    phases = phases or demo_phases(demo, config.dt, config.dwell)
    rng = np.random.default_rng(config.seed)
    episodes, recoveries, tries = [], [], 0
    bar = tqdm(total=config.episodes, desc="proliferate", unit="ep", disable=not progress, leave=False)
    while len(episodes) < config.episodes:
        tries += 1
        if tries > 20 * config.episodes:
            raise UserError(f"only {len(episodes)} of {tries} proliferated episodes are within the robot's "
                            "reach: "
                            "the demo's motion does not fit the robot's workspace")
        ep = make_episode(phases, config, rng)
        if ep is not None:
            episodes.append(ep)
            recoveries += [r for r in (recovery_episode(ep, phases, config, rng) for _ in range(config.recoveries))
                           if r is not None]
            bar.update()
    bar.close()
    return episodes + recoveries
