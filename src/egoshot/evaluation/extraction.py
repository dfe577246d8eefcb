"""``egoshot score-extraction``: an extracted demo against a synthetic recording's ground truth.

The demo's object frame is its own (set from the object's first cloud), so it is registered to the
true object once, at the demo's reference frame: T_true_demo = T_world_obj(ref)^-1 T_world_cam(ref)
T_cam_obj(ref).  A tracked cluster is the true object whose origin is nearest to its frame's there.
Everything after the reference frame -- tracking, hand lifting, smoothing -- shows up in the errors.

Segment boundaries have no physical truth; the true ones are PELT's on the true signals (true hand
motion in the true object frame, true fingertips' distance to the objects), with the same settings.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from egoshot import geometry as geo
from egoshot.data.demo import Demo
from egoshot.data.extract import FAR, FINGER_RADIUS
from egoshot.errors import UserError
from egoshot.motion.gripper import INDEX_TIP, THUMB_TIP, gripper_from_hand
from egoshot.motion.keyframes import SegmentConfig, change_points, interaction_segments
from egoshot.motion.trajectory import directional_actions

TRUE_EVENT = {"grasp": "close", "release": "open"}


def _match_object(T_cam_obj: np.ndarray, T_wc: np.ndarray, true_poses: dict, ref: int):
    """(name, T_true_demo) of the true object a tracked one is: the nearest at the reference frame."""
    T_world_demo = T_wc[ref] @ T_cam_obj[ref]
    name = min(true_poses, key=lambda k: np.linalg.norm(true_poses[k][ref][:3, 3] - T_world_demo[:3, 3]))
    return name, np.linalg.inv(true_poses[name][ref]) @ T_world_demo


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
    main, T_true_demo = _match_object(demo.T_cam_obj, T_wc, true_poses, ref)
    G_world = np.stack([gripper_from_hand(j)[0] for j in joints])
    G_true = np.linalg.inv(true_poses[main][f]) @ G_world[f]
    G_demo = T_true_demo @ demo.T_obj_gripper
    pos_err = np.linalg.norm(G_demo[:, :3, 3] - G_true[:, :3, 3], axis=1)
    rot_err = np.degrees([geo.rotation_distance(a[:3, :3], b[:3, :3]) for a, b in zip(G_demo, G_true)])

    # Events, in order.
    true_events = [{"frame": e["frame"], "event": TRUE_EVENT[e["event"]]} for e in events_true["grasp_events"]]
    approach = f < true_events[0]["frame"] if true_events else np.ones(len(f), bool)
    kinds = [e["event"] for e in demo.events] == [e["event"] for e in true_events]
    ev_err = [abs(a["frame"] - b["frame"]) for a, b in zip(demo.events, true_events)] if kinds else []

    # Segments: PELT on the true signals, with the demo's settings, against the demo's segments.
    seg_config = SegmentConfig(**demo.meta.get("config", {}).get("segments", {}))
    true_dist = _true_distance(demo, f, T_wc, joints, true_poses, ref)
    act = directional_actions(G_true, f, demo.fps, np.zeros(len(f)))
    signals = np.column_stack([np.linalg.norm(act[:, :3], axis=1), np.linalg.norm(act[:, 3:6], axis=1), true_dist])
    true_segments = interaction_segments(true_events, f[change_points(signals, seg_config)], int(f[0]))
    seg_err = [abs(a["start"] - b["start"]) for a, b in zip(demo.segments, true_segments)] if kinds else []

    return {
        "object": main,
        "gripper_position_rmse_m": float(np.sqrt(np.mean(pos_err ** 2))),
        "gripper_position_max_m": float(pos_err.max()),
        "approach_position_rmse_m": float(np.sqrt(np.mean(pos_err[approach] ** 2))) if approach.any() else None,
        "gripper_rotation_error_deg": float(np.median(rot_err)),
        "events_in_order": bool(kinds),
        "events_found": len(demo.events), "events_true": len(true_events),
        "event_error_frames": int(max(ev_err)) if ev_err else None,
        "segment_error_frames": int(max(seg_err)) if seg_err else None,
        "hand_detection_rate": float(demo.hand_visible.mean()),
        "true_hand_visible_share": float(events_true.get("hand_visible_share", np.nan)),
        "demo_events": [(e["frame"], e["event"]) for e in demo.events],
        "true_event_frames": [(e["frame"], e["event"]) for e in true_events],
        "demo_segment_starts": [s["start"] for s in demo.segments],
        "true_segment_starts": [s["start"] for s in true_segments],
    }


def _true_distance(demo, f, T_wc, joints, true_poses, ref) -> np.ndarray:
    """True fingertips' distance to the nearest tracked object's surface (its cloud, registered to the truth)."""
    out = np.full(len(f), np.inf)
    for name in demo.objects:
        T_cam = demo.T_cam_obj if name == demo.objects[0] else demo.T_cam_obj @ demo.T_obj_other[name]
        if not np.isfinite(T_cam[ref]).all():
            continue
        match, T_true_demo = _match_object(T_cam, T_wc, true_poses, ref)
        cloud = demo.clouds["object"] if name == demo.objects[0] else geo.transform_points(
            np.linalg.inv(demo.T_obj_other[name][ref]), demo.clouds[name])
        tree = cKDTree(geo.transform_points(T_true_demo, cloud))
        T_ow = np.linalg.inv(true_poses[match][f])
        tips = np.einsum("mij,mtj->mti", T_ow[:, :3, :3], joints[f][:, [THUMB_TIP, INDEX_TIP]]) + T_ow[:, None, :3, 3]
        d = tree.query(tips.reshape(-1, 3))[0].reshape(-1, 2).max(axis=1) - FINGER_RADIUS
        out = np.minimum(out, d)
    return np.minimum(out, FAR)
