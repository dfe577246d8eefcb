"""The arm's IK: it tracks targets inside the workspace within 2 mm and reports unreachable ones."""

import numpy as np
import pytest

from egoshot import geometry as geo
from egoshot.sim import make
from egoshot.sim.expert import Waypoint, WaypointExpert, top_down
from egoshot.sim.robot import PANDA_Q_MAX, PANDA_Q_MIN


def random_targets(n, seed=0):
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        p = rng.uniform([0.3, -0.25, 0.08], [0.65, 0.25, 0.4])
        T = top_down(p, rng.uniform(-np.pi / 2, np.pi / 2))
        tilt = geo.axis_angle_to_matrix(rng.normal(size=3) * 0.15)
        out.append(geo.make_T(tilt @ T[:3, :3], p))
    return out


def test_ik_solver_converges_inside_the_workspace():
    env = make("scale-grape", robot="panda")
    env.reset(seed=0)
    ik = env.controller.ik
    for T in random_targets(20):
        res = ik.solve(T)
        assert res.success, f"unsolved target {T[:3, 3]}: {res.pos_error:.4f} m"
        assert np.all(res.q >= PANDA_Q_MIN) and np.all(res.q <= PANDA_Q_MAX)
        assert np.linalg.norm(ik.fk(res.q)[:3, 3] - T[:3, 3]) < 1e-3


def test_ik_reports_unreachable_targets():
    env = make("scale-grape", robot="panda")
    env.reset(seed=0)
    for p in ([1.3, 0.0, 0.3], [0.0, 0.0, 1.4], [0.2, 0.95, 0.1]):
        res = env.controller.ik.solve(top_down(p))
        assert not res.success and res.pos_error > 0.05


@pytest.mark.parametrize("joint", [3, 5])
def test_ik_at_a_joint_limit_moves_the_other_joints(joint):
    """A target 0.3 rad past a joint's limit (from a posture near it): the joint stops at the limit and
    the others make up what they can, so the hand comes near the target's position instead of
    drifting off (clipping the joint after a step left the others moving as if it had gone on)."""
    from egoshot.sim.robot import PANDA_Q_HOME

    env = make("scale-grape", robot="panda")
    env.reset(seed=0)
    ik = env.controller.ik
    q = PANDA_Q_HOME.copy()
    q[joint] = ik.q_max[joint] - 0.05
    beyond = q.copy()
    beyond[joint] = ik.q_max[joint] + 0.3
    target = ik.fk(beyond)
    start = np.linalg.norm(target[:3, 3] - ik.fk(q)[:3, 3])
    for _ in range(30):
        q, _ = ik.step(q, target, max_dq=0.1)
    assert np.all(q <= ik.q_max) and np.all(q >= ik.q_min)
    assert np.linalg.norm(target[:3, 3] - ik.fk(q)[:3, 3]) < 0.3 * start


@pytest.mark.parametrize("robot", ["panda", "gripper"])
def test_closed_loop_tracking_within_2mm(robot):
    """Driving the physical robot with twist actions toward a target settles within 2 mm."""
    env = make("scale-grape", robot=robot)
    env.reset(seed=0)
    for T in random_targets(6, seed=1):
        expert = WaypointExpert([Waypoint(T, 0.0, pos_tol=1e-4, rot_tol=1e-3, timeout=10**6)], gain=4.0)
        for _ in range(120):
            env.step(expert(env))
        err = np.linalg.norm(env.ee_T()[:3, 3] - T[:3, 3])
        assert err < 0.002, f"{robot} settled {err * 1000:.1f} mm from {T[:3, 3]}"
        assert geo.rotation_distance(env.ee_T()[:3, :3], T[:3, :3]) < 0.02


def test_pushing_past_reach_respects_joint_limits_and_reports_residual():
    env = make("scale-grape", robot="panda")
    env.reset(seed=0)
    residuals = []
    for _ in range(200):  # straight up at full speed, then on toward the robot's base
        _, _, _, _, info = env.step(np.array([0.0, 0.0, 0.5, 0, 0, 0, 0]))
        residuals.append(info["ik_residual"])
    q = env.controller.joint_positions(env.data)
    assert np.all(q >= PANDA_Q_MIN - 1e-3) and np.all(q <= PANDA_Q_MAX + 1e-3)
    assert env.ee_T()[2, 3] <= 0.6 + 1e-3  # the workspace box caps the target
    assert np.all(np.isfinite(residuals))


def _dh(a, d, alpha, q):
    """Craig's modified DH: RotX(alpha) TransX(a) RotZ(q) TransZ(d)."""
    ca, sa, cq, sq = np.cos(alpha), np.sin(alpha), np.cos(q), np.sin(q)
    return np.array([[cq, -sq, 0, a],
                     [sq * ca, cq * ca, -sa, -d * sa],
                     [sq * sa, cq * sa, ca, d * ca],
                     [0, 0, 0, 1.0]])


def test_arm_kinematics_match_the_published_panda_dh_table():
    from egoshot.sim.robot import HAND_TCP_OFFSET, PANDA_DH, PANDA_FLANGE_D

    env = make("scale-grape", robot="panda")
    rng = np.random.default_rng(0)
    for _ in range(10):
        q = rng.uniform(PANDA_Q_MIN, PANDA_Q_MAX)
        T = np.eye(4)
        for (a, d, alpha), qi in zip(PANDA_DH, q):
            T = T @ _dh(a, d, alpha, qi)
        T = T @ _dh(0, PANDA_FLANGE_D, 0, -np.pi / 4) @ geo.make_T(p=[0, 0, HAND_TCP_OFFSET])
        assert np.allclose(env.controller.ik.fk(q), T, atol=1e-9)
