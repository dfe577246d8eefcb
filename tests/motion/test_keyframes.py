"""Gripper events with hysteresis, the closed status, and change-point interaction segments."""

import numpy as np
import pytest

from egoshot.motion.keyframes import (SegmentConfig, change_points, closed_status, gripper_events,
                                      interaction_segments, interaction_signals)


def _pinch_distances(rng):
    """(2, 60) distances: object 1 is approached (noisy 10-20 mm), pinched from sample 20, left at 40."""
    d1 = np.concatenate([
        np.linspace(0.10, 0.025, 10),  # approach
        rng.uniform(0.010, 0.020, 10) + rng.uniform(-0.003, 0.003, 10),  # hovering, never under 5 mm
        [0.004],  # sample 20: under 5 mm -> close
        rng.uniform(0.003, 0.020, 10),  # pinching jitter
        [0.028, 0.030, 0.015],  # two samples over 25 mm: not enough to open
        rng.uniform(0.003, 0.020, 6),
        np.linspace(0.03, 0.2, 20),  # leaves from sample 40
    ])
    d0 = np.full_like(d1, 0.3)  # object 0 stays far
    return np.stack([d0, d1])


def test_gripper_closes_once_and_opens_when_the_object_is_left():
    """Noise near the object does not close; the first sample under 5 mm closes; open at the first of 3 > 25 mm."""
    d = _pinch_distances(np.random.default_rng(0))
    assert d.shape == (2, 60) and d[1, 10:20].min() > 0.005
    frames = 100 + np.arange(d.shape[1])
    events = gripper_events(d, frames)
    assert events == [{"frame": 120, "event": "close", "object": 1}, {"frame": 140, "event": "open", "object": 1}]


def test_gripper_events_follow_the_held_object_only():
    """While holding object 0, object 1 coming close neither reopens nor recloses; object 1 is then grasped."""
    m = 30
    d = np.full((2, m), 0.3)
    d[0, 5:15] = 0.002  # grasp object 0
    d[1, 8:12] = 0.001  # object 1 passes close while 0 is held: ignored
    d[1, 20:] = 0.002  # later object 1 is grasped
    events = gripper_events(d, np.arange(m))
    found = [(e["frame"], e["event"], e["object"]) for e in events]
    assert found == [(5, "close", 0), (15, "open", 0), (20, "close", 1)]


def test_closed_status_is_true_between_close_and_open():
    """closed_status is True from a close event up to (not including) the next open."""
    frames = np.arange(100, 160)
    events = [{"frame": 120, "event": "close", "object": 1}, {"frame": 140, "event": "open", "object": 1}]
    closed = closed_status(frames, events)
    assert np.array_equal(np.flatnonzero(closed), np.arange(20, 40))


@pytest.mark.parametrize("at", [120, 117, 113])  # off ruptures' default 5-sample grid too
def test_change_points_find_a_step_within_two_samples(at):
    """PELT finds exactly one change point, within 2 samples of a clear step in one of three channels."""
    s = np.random.default_rng(1).normal(0, 0.01, (200, 3))
    s[at:, 0] += 0.1  # the hand speed jumps by 0.1 m/s
    cps = change_points(s)
    assert len(cps) == 1 and abs(cps[0] - at) <= 2, cps


def test_change_points_find_nothing_in_noise_or_short_signals():
    """Pure noise has no change point, and a signal shorter than two segments is not segmented."""
    noise = np.random.default_rng(2).normal(0, 0.01, (200, 3))
    assert len(change_points(noise)) == 0
    step = noise[:12].copy()
    step[6:] += 1.0
    assert len(change_points(step)) == 0


def test_interaction_segments_start_at_the_last_change_point_before_the_goal():
    """t_s is the latest change point strictly before each event's frame, else the first frame."""
    events = [{"frame": 20, "event": "close"}, {"frame": 50, "event": "open"}, {"frame": 120, "event": "close"}]
    segs = interaction_segments(events, np.array([30, 60, 100, 120]), first_frame=10)
    found = [(s["start"], s["goal"], s["event"]) for s in segs]
    assert found == [(10, 20, "close"), (30, 50, "open"), (100, 120, "close")]


def test_a_change_point_just_before_the_goal_is_the_goals_own():
    """PELT puts the goal's own change (the gap opening) a few frames before it: that starts no
    segment, so the start does not flip by the whole interaction as the change moves by a frame."""
    events = [{"frame": 50, "event": "open"}]
    margin = SegmentConfig.goal_margin
    for cp in range(50 - margin + 1, 50):
        assert interaction_segments(events, np.array([20, cp]), first_frame=0)[0]["start"] == 20
    assert interaction_segments(events, np.array([20, 50 - margin]), first_frame=0)[0]["start"] == 50 - margin
    assert interaction_segments(events, np.array([20, 49]), 0, goal_margin=0)[0]["start"] == 49


def test_a_segment_never_reaches_back_past_the_event_before_it():
    """The gripper closing is itself a change of the interaction: the release's segment starts no
    earlier, even where PELT found no change in between."""
    events = [{"frame": 20, "event": "close"}, {"frame": 90, "event": "open"}]
    assert [s["start"] for s in interaction_segments(events, np.array([5, 15]), first_frame=0)] == [5, 20]
    assert [s["start"] for s in interaction_segments(events, np.array([5, 40]), first_frame=0)] == [5, 40]


def test_the_distance_signal_is_zero_while_the_gripper_holds():
    """A fixed object's model stays where the drawer was as the hand pulls it: its measured distance
    grows while held, but the gripper holds what it touches."""
    T = np.tile(np.eye(4), (30, 1, 1))
    distance = np.linspace(0.1, 0.0, 30) + np.where(np.arange(30) >= 20, 0.05, 0.0)
    closed = np.arange(30) >= 20
    s = interaction_signals(T, np.arange(30), 30.0, distance, closed)
    assert np.all(s[20:, 2] == 0) and np.allclose(s[:20, 2], distance[:20])


def _held(m=60, close_at=10):
    """One object held from ``close_at``: it moves with the hand, so its distance stays small."""
    d = np.full((1, m), 0.1)
    d[0, close_at:] = 0.003
    return d


def test_a_held_object_is_let_go_where_the_fingers_open():
    """The carried object's distance never grows; the pinch widening by 2 x 12 mm from the grasp opens
    (a pinch's measured width varies by 15 mm: 2 x 10 mm does not)."""
    d, width = _held(), np.full(60, 0.05)
    width[30:] = 0.08  # each fingertip 15 mm off the surface it held
    events = gripper_events(d, np.arange(60), width=width)
    assert [(e["frame"], e["event"]) for e in events] == [(10, "close"), (30, "open")]
    width[30:] = 0.07
    assert [e["event"] for e in gripper_events(d, np.arange(60), width=width)] == ["close"]
    assert [e["event"] for e in gripper_events(d, np.arange(60), width=np.full(60, 0.05))] == ["close"]


def test_a_take_that_ends_as_the_fingers_open_ends_with_the_opening():
    """Two samples of open fingers at the very end (the hand was hidden before them) are too few to
    confirm a release anywhere else, but the take ends there: it opens; one sample more of the grasp
    at the end does not."""
    d, width = _held(40), np.full(40, 0.05)
    d[0, 20:38] = np.inf  # the hand hidden behind the door it swings
    width[38:] = 0.09
    events = gripper_events(d, np.arange(40), width=width)
    assert [(e["frame"], e["event"]) for e in events] == [(10, "close"), (38, "open")]
    width[39] = 0.05
    assert [e["event"] for e in gripper_events(d, np.arange(40), width=width)] == ["close"]


def test_a_hand_last_seen_holding_on_lets_go_in_the_middle_of_the_unseen_rest():
    """Samples 0-39 of a 60-frame take, the hand hidden after them still holding: no one ends a
    demonstration holding on, so it opened unseen -- in the middle of frames 40-59, at 49."""
    d = _held(40)
    events = gripper_events(d, np.arange(40), width=np.full(40, 0.05), end=60)
    assert [(e["frame"], e["event"]) for e in events] == [(10, "close"), (49, "open")]
    assert [e["event"] for e in gripper_events(d, np.arange(40), width=np.full(40, 0.05))] == ["close"]


def test_an_event_first_seen_after_missed_frames_is_dated_in_their_middle():
    """The fingers are seen holding up to frame 20 and open from frame 33 on (frames 21-32 missed):
    they opened somewhere in between, dated at 27; an event with no missed frames before it keeps its own."""
    frames = np.concatenate([np.arange(21), np.arange(33, 60)])
    d, width = _held(len(frames)), np.full(len(frames), 0.05)
    width[21:] = 0.08
    events = gripper_events(d, frames, width=width)
    assert [(e["frame"], e["event"]) for e in events] == [(10, "close"), (27, "open")]


def test_no_new_grasp_until_the_hand_has_left():
    """Fingers opening next to what they put down do not grasp it again; after leaving, they may."""
    d, width = _held(90), np.full(90, 0.05)
    width[30:] = 0.08
    d[0, 30:45] = 0.002  # still touching the put-down object while opening
    d[0, 45:55] = 0.05  # the hand leaves
    d[0, 55:65] = 0.07
    d[0, 65:] = 0.002  # and comes back to grasp it again
    width[65:] = 0.05
    events = gripper_events(d, np.arange(90), width=width)
    assert [(e["frame"], e["event"]) for e in events] == [(10, "close"), (30, "open"), (65, "close")]


def test_unseen_fingertips_have_not_left():
    """A frame where the fingertips are not seen (infinite distance) is no evidence the hand left:
    the fingers still next to what they put down do not grasp it again after it."""
    d, width = _held(60), np.full(60, 0.05)
    width[30:] = 0.08
    d[0, 30:] = 0.002  # the opened fingers stay at the put-down object
    d[0, 40] = np.inf  # a frame without the fingertips
    events = gripper_events(d, np.arange(60), width=width)
    assert [(e["frame"], e["event"]) for e in events] == [(10, "close"), (30, "open")]


def test_a_hidden_close_is_dated_back_to_where_the_pinch_arrived():
    """Fingertips hidden on arrival (infinite distance): the close goes back to the pinch's arrival."""
    m = 40
    d = np.full((1, m), 0.1)
    d[0, 10:20] = np.inf  # hidden behind the hand
    d[0, 20:] = 0.002
    pinch = np.zeros((1, m, 3))
    pinch[0, :14, 0] = np.linspace(0.2, 0.02, 14)  # approaching, then still from sample 14
    events = gripper_events(d, np.arange(m), pinch=pinch)
    assert events[0]["frame"] == 14 and events[0]["event"] == "close"
    assert gripper_events(d, np.arange(m))[0]["frame"] == 20  # without the pinch: where it is seen


def test_a_noisy_contact_is_dated_back_to_the_pinchs_arrival():
    """A contact's gap reads 0-20 mm (the fingertips' noise): the first sample under 5 mm comes late,
    and the close goes back over the noisy ones, as long as the pinch was already there -- but not
    over a sample that saw the hand apart (over the 25 mm band)."""
    m = 50
    d = np.full((1, m), 0.1)
    d[0, 12:30] = [0.006, 0.008, 0.012, 0.013, 0.015, 0.007, 0.014, 0.011, 0.006, 0.009, 0.012, 0.016,
                   0.013, 0.007, 0.018, 0.010, 0.006, 0.012]
    d[0, 30:] = 0.002  # first under 5 mm: sample 30
    pinch = np.zeros((1, m, 3))
    pinch[0, :12, 0] = np.linspace(0.2, 0.005, 12)  # arriving, then at the grasp from sample 12
    width = np.full(m, 0.09)
    width[12:] = 0.04  # the fingers close on arrival
    events = gripper_events(d, np.arange(m), width=width, pinch=pinch)
    assert [(e["frame"], e["event"]) for e in events] == [(12, "close")]
    d[0, 20] = 0.04  # seen apart on the way: the close is no earlier than after it
    assert gripper_events(d, np.arange(m), width=width, pinch=pinch)[0]["frame"] == 21


def test_a_close_goes_back_over_touching_samples_even_where_the_pinch_slid_on():
    """A drawer pulled as soon as it is gripped carries the pinch along in its cabinet's frame: the
    samples that saw the fingertips within 1 cm of it were touching already, wherever the pinch was."""
    frames = np.r_[0:10, 14:40]  # the hand hidden over frames 10-13 as the fingers arrive
    d = np.full((1, len(frames)), 0.1)
    d[0, 10:] = [0.008] + [0.002] * (len(frames) - 11)  # seen touching at frame 14, then under 5 mm
    pinch = np.zeros((1, len(frames), 3))
    pinch[0, :, 0] = 0.01 * frames  # pulling all along
    assert gripper_events(d, frames, pinch=pinch)[0]["frame"] == 12  # the middle of the hidden frames
    d[0, 10] = 0.015  # in the band but not touching: the sliding pinch says nothing about before
    assert gripper_events(d, frames, pinch=pinch)[0]["frame"] == 15


def test_a_portable_object_is_closed_on_only_once_the_fingers_close():
    """An open hand around a part reads as touching it; the pick-up is where the pinch has narrowed by
    2 cm from the hand's aperture, and the close is not dated back over the open hand.  A fixed object
    (a door's handle, pushed or pulled) needs no closing."""
    m = 60
    d = np.full((1, m), 0.1)
    d[0, 10:] = 0.0  # around the part from sample 10
    width = np.full(m, 0.09)
    width[25:] = np.linspace(0.09, 0.06, 5).tolist() + [0.06] * (m - 30)  # closing on it from sample 25
    pinch = np.zeros((1, m, 3))
    closes = [e["frame"] for e in gripper_events(d, np.arange(m), width=width, pinch=pinch, portable=[True])
              if e["event"] == "close"]
    assert closes == [28]  # 90, 82.5, 75, 67.5 mm: 2 cm narrower at sample 28
    fixed = gripper_events(d, np.arange(m), width=width, pinch=pinch, portable=[False])
    assert fixed[0]["frame"] == 10


def test_a_pinch_seldom_under_5_mm_twice_in_a_row_closes():
    """The gap dips under 5 mm and stays in the 25 mm band (hidden samples neither confirm nor
    break): the gripper closes at the dip; a dip that leaves the band at once does not close."""
    d = np.full((1, 40), 0.1)
    d[0, 10:30] = [0.003, np.inf, 0.012, 0.004, 0.017, 0.009, 0.002, 0.021, 0.008, 0.011] * 2
    assert [(e["frame"], e["event"]) for e in gripper_events(d, np.arange(40))] == [(10, "close"), (30, "open")]
    d[0, 11:14] = 0.04
    assert [e["frame"] for e in gripper_events(d, np.arange(40))] == [16, 30]  # the next dip, at 16


def test_a_carried_object_is_let_go_where_the_fingers_open_not_by_its_noisy_gap():
    """A carried object's model moves with the hand's noisy pose: its gap reads 3-4 cm while held.
    Portable, it is let go where the fingers open; fixed, that gap is the hand leaving it."""
    d, width = _held(), np.full(60, 0.05)
    width[:8] = 0.09  # the fingers close on it
    d[0, 20:30] = 0.035
    width[40:] = 0.08
    events = gripper_events(d, np.arange(60), width=width, portable=[True])
    assert [(e["frame"], e["event"]) for e in events] == [(10, "close"), (40, "open")]
    events = gripper_events(d, np.arange(60), width=width, portable=[False])
    assert [(e["frame"], e["event"]) for e in events][:2] == [(10, "close"), (20, "open")]


def test_the_grasp_width_is_measured_where_the_close_was_confirmed():
    """A close dated back to where the fingers were still open: their later, closed width is not
    the fingers opening (it is narrower), and their opening is judged against the closed width."""
    m = 60
    d = np.full((1, m), 0.1)
    d[0, 10:20] = np.inf  # hidden on arrival, the fingers still wide
    d[0, 20:] = 0.002
    pinch = np.zeros((1, m, 3))
    width = np.full(m, 0.09)
    width[20:] = 0.04
    width[45:] = 0.065  # they open by 25 mm: 12.5 mm off each side
    events = gripper_events(d, np.arange(m), width=width, pinch=pinch)
    assert [(e["frame"], e["event"]) for e in events] == [(10, "close"), (45, "open")]


def test_a_brush_past_is_no_grasp():
    """Under 5 mm for a few samples, then gone: no close and no open."""
    d = np.full((1, 40), 0.1)
    d[0, 10:13] = 0.002
    assert gripper_events(d, np.arange(40)) == []


def test_a_brush_past_as_the_take_ends_is_no_grasp():
    """After the release, the open hand passes within 5 mm of what it put down in the last 4 samples
    (fewer than a grasp holds): no second close, whether or not the take's frame count is given."""
    d, width = _held(60), np.full(60, 0.05)
    width[30:] = 0.08
    d[0, 30:] = 0.05  # let go and left
    d[0, 56:] = 0.003
    for end in (None, 70):
        events = gripper_events(d, np.arange(60), width=width, end=end)
        assert [(e["frame"], e["event"]) for e in events] == [(10, "close"), (30, "open")]
