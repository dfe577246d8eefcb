"""``egoshot score-extraction``: an extracted demo against a synthetic recording's ground truth.

The demo's object frame is its own (set from the object's first cloud), so it is registered to the
true object once, at the demo's reference frame: T_true_demo = T_world_obj(ref)^-1 T_world_cam(ref)
T_cam_obj(ref).  A tracked cluster is the true object whose origin is nearest to its frame's there.
Everything after the reference frame -- tracking, hand lifting, smoothing -- shows up in the errors.

The true gripper events are the core paper's rule applied to the true geometry: the gripper closes
where both the thumb's and the index finger's surfaces come within 5 mm of an object
(``truth/contact_gaps.npz``, exact distances from the simulation) and opens where that gap grows
past 7.5 mm for a few frames.  The simulated hand's grasp welds are not the truth: a hand can
pull a drawer by its tab, fingers on it, without the weld ever engaging.

Segment boundaries have no physical truth; the true ones are PELT's on the true signals (true hand
motion in the true object frame, the true hand-object gap, zero between the true events), with the
same settings.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from egoshot import geometry as geo
from egoshot.data.demo import Demo
from egoshot.data.extract import FAR
from egoshot.data.proliferate import demo_phases, jaw_rotation_distance
from egoshot.errors import UserError
from egoshot.motion.gripper import gripper_from_hand
from egoshot.motion.keyframes import (EventConfig, SegmentConfig, change_points, closed_status, gripper_events,
                                      interaction_segments, interaction_signals)

FOLLOWS = 0.03  # m: a tracked object follows a true one if their origins stay this close (median)


def _match_object(T_cam_obj: np.ndarray, T_wc: np.ndarray, true_poses: dict, ref: int, frames: np.ndarray):
    """(name, T_true_demo) of the true object a tracked one is: registered at the reference frame,
    the nearest of those whose motion it follows (median gap under FOLLOWS over ``frames``) -- a
    cluster of a cabinet and its closed drawer is the cabinet when it stays put as the drawer opens."""
    T_world_demo = T_wc[ref] @ T_cam_obj[ref]
    ok = frames[np.isfinite(T_cam_obj[frames, 0, 0])]
    follows, near = {}, {}
    for name, T_true in true_poses.items():
        X = np.linalg.inv(T_true[ref]) @ T_world_demo
        seen = T_wc[ok] @ T_cam_obj[ok] @ np.linalg.inv(X)
        follows[name] = np.median(np.linalg.norm(seen[:, :3, 3] - T_true[ok][:, :3, 3], axis=1)) < FOLLOWS
        near[name] = np.linalg.norm(T_true[ref][:3, 3] - T_world_demo[:3, 3])
    name = min(true_poses, key=lambda k: (not follows[k], near[k]))
    return name, np.linalg.inv(true_poses[name][ref]) @ T_world_demo


def contact_gaps(truth: Path) -> tuple[list[str], np.ndarray]:
    """(object names, true hand-object gaps (K objects, N frames)) of a synthetic recording's truth."""
    path = truth / "contact_gaps.npz"
    if not path.is_file():
        raise UserError(f"{truth} has no contact_gaps.npz (made by an older egoshot synth): synthesise it again")
    try:
        with np.load(path) as z:
            return list(z.files), np.stack([z[k] for k in z.files])
    except (OSError, ValueError) as e:
        raise UserError(f"{path} is not a readable .npz ({e}); synthesise the recording again") from None


def true_events(truth: Path, close_below: float = EventConfig.close_below) -> list[dict]:
    """[{"frame", "event", "object"}]: the close/open events of the true hand-object gaps: closed where
    the gap falls under ``close_below``, open where it passes 1.5 times that for 3 frames.  The gaps are
    exact, but fingers resting on a handle shift by a millimetre: open-drawer-1's read 4-6 mm for 20
    frames of one grasp (the simulated hand's weld held throughout), which a band at 5 mm made a
    release and a grasp again."""
    return _gap_events(*contact_gaps(truth), close_below)


def _gap_events(names: list[str], gaps: np.ndarray, close_below: float) -> list[dict]:
    """``true_events`` on gaps already read (``contact_gaps``)."""
    config = EventConfig(close_below=close_below, open_above=1.5 * close_below, open_frames=3)
    events = gripper_events(gaps, np.arange(gaps.shape[1]), config)
    return [{**e, "object": names[e["object"]]} for e in events]


def score_extraction(demo_path: str | Path, truth_rec: str | Path) -> dict:
    demo = Demo.load(demo_path)
    truth = Path(truth_rec) / "truth"
    if not (truth / "world_from_camera.npy").is_file():
        raise UserError(f"{truth_rec} has no truth/: only synthetic recordings (egoshot synth) can score a demo")
    T_wc = np.load(truth / "world_from_camera.npy")
    joints = np.load(truth / "hand_joints_world.npy")
    with np.load(truth / "object_poses.npz") as z:
        true_poses = {k: z[k] for k in z.files}
    events_true = json.loads((truth / "events.json").read_text())
    if len(T_wc) != demo.n_frames:
        raise UserError(f"the demo has {demo.n_frames} frames but {truth_rec} has {len(T_wc)}: not its recording")
    f = demo.frames
    ref = int(demo.meta.get("reference_frame", f[0]))

    # The gripper in the true object frame.
    main, T_true_demo = _match_object(demo.T_cam_obj, T_wc, true_poses, ref, f)
    G_world = np.stack([gripper_from_hand(j)[0] for j in joints])
    G_true = np.linalg.inv(true_poses[main][f]) @ G_world[f]
    G_demo = T_true_demo @ demo.T_obj_gripper
    pos_err = np.linalg.norm(G_demo[:, :3, 3] - G_true[:, :3, 3], axis=1)
    rot_err = np.degrees([geo.rotation_distance(a[:3, :3], b[:3, :3]) for a, b in zip(G_demo, G_true)])

    # Events, in order.
    close_below = demo.meta.get("config", {}).get("events", {}).get("close_below", EventConfig.close_below)
    names, gaps = contact_gaps(truth)
    truth_events = _gap_events(names, gaps, close_below)
    approach = f < truth_events[0]["frame"] if truth_events else np.ones(len(f), bool)
    kinds = [e["event"] for e in demo.events] == [e["event"] for e in truth_events]
    ev_err = [abs(a["frame"] - b["frame"]) for a, b in zip(demo.events, truth_events)] if kinds else []

    # Keyposes: the poses the robot is taught to act the gripper at (proliferation's, from the demo), against
    # the true gripper at the true events; rotation as a parallel gripper's (half a turn about z: the same jaws).
    key_pos, key_rot = [], []
    if kinds and demo.events:
        phases = demo_phases(demo)
        for k, e in enumerate(truth_events):
            K = T_true_demo @ phases.T_obj_gripper[int(np.argmax(phases.phase == k + 1))]
            G = np.linalg.inv(true_poses[main][e["frame"]]) @ G_world[e["frame"]]
            key_pos.append(float(np.linalg.norm(K[:3, 3] - G[:3, 3])))
            key_rot.append(float(np.degrees(jaw_rotation_distance(K[:3, :3], G[:3, :3]))))

    # Segments: PELT on the true signals, with the demo's settings, against the demo's segments.
    seg_config = SegmentConfig(**demo.meta.get("config", {}).get("segments", {}))
    true_dist = np.minimum(gaps[:, f].min(axis=0), FAR)
    signals = interaction_signals(G_true, f, demo.fps, true_dist, closed_status(f, truth_events), seg_config)
    true_segments = interaction_segments(truth_events, f[change_points(signals, seg_config)], int(f[0]),
                                         seg_config.goal_margin)
    seg_err = [abs(a["start"] - b["start"]) for a, b in zip(demo.segments, true_segments)] if kinds else []

    return {
        "object": main,
        "gripper_position_rmse_m": float(np.sqrt(np.mean(pos_err ** 2))),
        "gripper_position_max_m": float(pos_err.max()),
        "approach_position_rmse_m": float(np.sqrt(np.mean(pos_err[approach] ** 2))) if approach.any() else None,
        "gripper_rotation_error_deg": float(np.median(rot_err)),
        "events_in_order": bool(kinds),
        "events_found": len(demo.events), "events_true": len(truth_events),
        "event_error_frames": int(max(ev_err)) if ev_err else None,
        "segment_error_frames": int(max(seg_err)) if seg_err else None,
        "keypose_position_error_m": max(key_pos) if key_pos else None,
        "keypose_rotation_error_deg": max(key_rot) if key_rot else None,
        # Found by the detector, and kept (the same hand, lifted, the camera's pose known): apart, they
        # tell a hand the detector missed from frames lost to the scene odometry.
        "hand_detection_rate": demo.meta["frames_found"] / len(demo.hand_visible) if "frames_found" in demo.meta
        else None,  # a demo from before frames_found was recorded
        "frames_kept_share": float(demo.hand_visible.mean()),
        "true_hand_visible_share": float(events_true.get("hand_visible_share", np.nan)),
        "demo_events": [(e["frame"], e["event"]) for e in demo.events],
        "true_event_frames": [(e["frame"], e["event"]) for e in truth_events],
        "demo_segment_starts": [s["start"] for s in demo.segments],
        "true_segment_starts": [s["start"] for s in true_segments],
    }
