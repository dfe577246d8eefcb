"""Lifting keypoints with depth, and the gripper pose from a hand, against synthetic ground truth."""

import numpy as np
import pytest

from egoshot import geometry as geo
from egoshot.motion.gripper import gripper_from_hand, palm_from_hand
from egoshot.perception.lifting import lift_keypoints
from egoshot.recording import Recording


@pytest.fixture(scope="module")
def rec(tmp_path_factory):
    from egoshot.sim.egocentric import SynthConfig, synthesize

    out = tmp_path_factory.mktemp("lift") / "rec"
    synthesize(SynthConfig(task="scale-grape", seed=2), out, progress=False)  # 640x480, as recorded
    return out


def test_visible_true_keypoints_lift_to_their_3d_positions(rec):
    r = Recording(rec)
    K = r.camera.color.K
    T = np.load(rec / "truth" / "world_from_camera.npy")
    joints = np.load(rec / "truth" / "hand_joints_world.npy")
    vis = np.load(rec / "truth" / "hand_visibility.npy")
    errors = []
    for i in range(0, len(r), 4):
        if vis[i].sum() < 5:
            continue
        uv, _ = geo.project(joints[i], T[i], K)
        pts, ok = lift_keypoints(uv, r.depth(i), K)
        truth_cam = geo.transform_points(geo.invert(T[i]), joints[i])
        sel = ok & vis[i]
        errors += list(np.linalg.norm(pts[sel] - truth_cam[sel], axis=1))
    assert len(errors) > 100
    assert np.median(errors) < 0.01 and np.percentile(errors, 90) < 0.02


def test_lifting_skips_holes_and_out_of_image_points():
    K = np.array([[100.0, 0, 15.5], [0, 100.0, 15.5], [0, 0, 1]])
    depth = np.zeros((32, 32), np.float32)
    depth[:, 16:] = 0.5
    pts, ok = lift_keypoints(np.array([[5, 5], [25, 5], [40, 5]]), depth, K)
    assert list(ok) == [False, True, False]
    assert pts[1, 2] == pytest.approx(0.508)


def test_gripper_pose_sits_on_the_fingertips_of_the_synthetic_hand():
    from egoshot.sim import make

    env = make("scale-grape", robot="hand")
    env.reset(seed=0)
    env.controller.effector.reset(env.data, 0.0)  # open pre-grasp
    import mujoco

    mujoco.mj_forward(env.model, env.data)
    kp = np.array([env.data.site(f"hand_kp{i}").xpos for i in range(21)])
    T, width = gripper_from_hand(kp)
    assert width == pytest.approx(np.linalg.norm(kp[8] - kp[4]))
    assert np.allclose(T[:3, 3], 0.5 * (kp[4] + kp[8]))
    assert np.allclose(T[:3, :3].T @ T[:3, :3], np.eye(3), atol=1e-9) and np.linalg.det(T[:3, :3]) > 0
    # Its approach agrees with the hand's own ee frame (the pinch frame the demos are driven by).
    assert geo.rotation_distance(T[:3, :3], env.ee_T()[:3, :3]) < np.deg2rad(35)


def test_the_palm_frame_moves_with_the_hand_and_not_with_its_fingers():
    """``palm_from_hand``: a rotation frame at the wrist that turns and moves as the whole hand does, and
    stays put when the thumb and index close (what a held object's carry must not follow)."""
    from egoshot.sim import make

    env = make("scale-grape", robot="hand")
    env.reset(seed=0)
    import mujoco

    kps = []
    for closure in (0.0, 1.0):
        env.controller.effector.reset(env.data, closure)
        mujoco.mj_forward(env.model, env.data)
        kps.append(np.array([env.data.site(f"hand_kp{i}").xpos for i in range(21)]))
    open_, closed = kps
    P = palm_from_hand(open_)
    assert np.allclose(P[:3, :3].T @ P[:3, :3], np.eye(3), atol=1e-9) and np.linalg.det(P[:3, :3]) > 0
    assert np.allclose(P[:3, 3], open_[0])
    T = geo.make_T(geo.axis_angle_to_matrix([0.4, -1.1, 2.0]), [0.1, -0.3, 0.7])
    assert np.allclose(palm_from_hand(geo.transform_points(T, open_)), T @ P, atol=1e-9)
    G_open, G_closed = gripper_from_hand(open_)[0], gripper_from_hand(closed)[0]
    assert np.linalg.norm(G_open[:3, 3] - G_closed[:3, 3]) > 0.01  # the fingertips moved ...
    assert geo.rotation_distance(palm_from_hand(closed)[:3, :3], P[:3, :3]) < np.radians(1)  # ... the palm not
    assert np.allclose(palm_from_hand(closed)[:3, 3], P[:3, 3], atol=1e-6)


def _hand_behind_a_forearm(hidden: int):
    """A flat synthetic hand 0.8 m away whose first ``hidden`` keypoints are covered by a forearm
    0.3 m nearer (a hand seen from behind): (uv, shape, depth, K, true keypoints)."""
    K = np.array([[433.0, 0, 319.5], [0, 433.0, 239.5], [0, 0, 1]])
    angles = np.linspace(-1.2, 1.2, 21)
    radii = np.tile([0.0, 0.03, 0.05, 0.07], 6)[:21]
    shape = np.stack([radii * np.sin(angles), -radii * np.cos(angles), np.zeros(21)], axis=1)
    shape -= shape.mean(axis=0)
    truth = shape + [0.0, 0.0, 0.8]
    uv = truth[:, :2] / truth[:, 2:] * 433.0 + [319.5, 239.5]
    depth = np.full((480, 640), 1.2)
    for j, (u, v) in enumerate(np.round(uv).astype(int)):
        depth[v - 4:v + 5, u - 4:u + 5] = 0.5 if j < hidden else 0.792
    return uv, shape, depth, K, truth


def test_a_forearm_covering_most_of_the_hand_does_not_pull_it_forward():
    """With 15 of 21 keypoints on a forearm 30 cm nearer, the hand a frame ago keeps the fit on the hand."""
    from egoshot.perception.lifting import lift_hand

    uv, shape, depth, K, truth = _hand_behind_a_forearm(hidden=15)
    alone = lift_hand(uv, shape, depth, K)
    assert abs(alone[:, 2].mean() - 0.8) > 0.1  # the depths alone say "forearm"
    tracked = lift_hand(uv, shape, depth, K, previous=truth + [0.01, 0.0, 0.01])
    assert np.linalg.norm(tracked.mean(axis=0) - truth.mean(axis=0)) < 0.02
    uv, shape, depth, K, truth = _hand_behind_a_forearm(hidden=0)
    assert np.linalg.norm(lift_hand(uv, shape, depth, K).mean(axis=0) - truth.mean(axis=0)) < 0.02


def test_a_hand_placed_on_a_nearer_surface_looks_too_big_for_its_depth():
    """apparent_scale tells extraction which lifts to drop: ~1 where the hand is, far over SCALE_BAND's
    top where the depth of the forearm in front pulled it 30 cm nearer."""
    from egoshot.data.extract import SCALE_BAND
    from egoshot.perception.lifting import apparent_scale, lift_hand

    uv, shape, depth, K, truth = _hand_behind_a_forearm(hidden=15)
    assert apparent_scale(truth, uv, K) == pytest.approx(1.0)
    assert apparent_scale(lift_hand(uv, shape, depth, K), uv, K) > SCALE_BAND[1]
    tracked = lift_hand(uv, shape, depth, K, previous=truth)
    assert abs(np.log(apparent_scale(tracked, uv, K))) < np.log(SCALE_BAND[1]) / 4


def test_the_hand_fit_rotation_has_the_right_jacobian_it_claims():
    """The hand fit's analytic Jacobian rests on R(w + d) = R(w) exp([J_r d]x); check it against SciPy."""
    from scipy.spatial.transform import Rotation

    from egoshot.perception.lifting import _exp_so3

    rng = np.random.default_rng(0)
    for w in [np.zeros(3), np.array([1e-9, 0, 0]), rng.normal(size=3), 2.5 * np.array([0.6, -0.0, 0.8])]:
        R, J_r = _exp_so3(w)
        assert np.allclose(R, Rotation.from_rotvec(w).as_matrix(), atol=1e-9)
        d = 1e-6 * rng.normal(size=3)
        step = Rotation.from_matrix(R.T @ Rotation.from_rotvec(w + d).as_matrix()).as_rotvec()
        assert np.allclose(step, J_r @ d, atol=1e-11)
