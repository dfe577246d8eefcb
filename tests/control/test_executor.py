"""The coarse executor: the robot finds the objects with its own cameras, and acts at keyframes."""

from collections import deque
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from egoshot import geometry as geo
from egoshot.control.executor import (GRASP_NEAR, JOINT_MARGIN, KEY_ON, PRE_GRASP, RELEASE_NEAR, SETTLE, STALL_GAIN,
                                      STALL_STEPS, CoarseExecutor, _floor, observe_objects)
from egoshot.perception.registration import register_upright
from egoshot.policies.bundle import Bundle
from egoshot.policies.diffusion.configuration import DiffusionConfig
from egoshot.policies.diffusion.modeling import DiffusionPolicy
from egoshot.sim import make


def _box_surface(size, n=12):
    g = [np.linspace(-s / 2, s / 2, n) for s in size]
    pts = np.array([[x, y, z] for x in g[0] for y in g[1] for z in g[2]])
    on_face = np.isclose(np.abs(pts / (np.asarray(size) / 2)), 1).any(axis=1)
    return pts[on_face] + [0.0, 0.0, size[2] / 2]


def test_register_upright_recovers_a_turned_and_moved_object():
    """An L-shaped object (no symmetry) turned 70 deg and moved is found within 5 mm and 3 deg."""
    model = np.concatenate([_box_surface((0.16, 0.05, 0.08)), _box_surface((0.05, 0.12, 0.08)) + [0.055, 0.085, 0]])
    T_true = geo.make_T(geo.axis_angle_to_matrix([0, 0, np.radians(70)]), [0.5, -0.1, 0.0])
    observed = geo.transform_points(T_true, model) + np.random.default_rng(0).normal(0, 0.001, model.shape)
    reg = register_upright(model, observed)
    assert np.linalg.norm(reg.T_world_obj[:3, 3] - T_true[:3, 3]) < 0.005
    assert np.degrees(geo.rotation_distance(reg.T_world_obj[:3, :3], T_true[:3, :3])) < 3
    assert not reg.ambiguous


def test_register_upright_keeps_to_turns_that_face_the_robot():
    """Told the object faces the robot to within 90 deg, a fit facing away is not taken: the L-shape,
    really turned to face away, is fitted facing the robot instead (its best fit that does)."""
    model = np.concatenate([_box_surface((0.16, 0.05, 0.08)), _box_surface((0.05, 0.12, 0.08)) + [0.055, 0.085, 0]])
    facing = np.array([-1.0, 0.0])  # its front, toward -x
    T_away = geo.make_T(geo.axis_angle_to_matrix([0, 0, np.radians(160)]), [0.5, -0.1, 0.0])
    observed = geo.transform_points(T_away, model) + np.random.default_rng(0).normal(0, 0.001, model.shape)

    def facing_robot(T):
        d, to = T[:2, :2] @ facing, -T[:2, 3]
        return np.degrees(np.arccos(d @ to / np.linalg.norm(to)))

    assert facing_robot(register_upright(model, observed, facing, np.zeros(3)).T_world_obj) > 150
    assert facing_robot(register_upright(model, observed, facing, np.zeros(3), np.radians(90)).T_world_obj) <= 90


def _container(radius, height, n=900, seed=0):
    """A standing cup's wall (no top) with a flat tab handle on its -x side: surface points, origin on the table."""
    rng = np.random.default_rng(seed)
    a, z = rng.uniform(-np.pi, np.pi, n), rng.uniform(0, height, n)
    wall = np.column_stack([radius * np.cos(a), radius * np.sin(a), z])
    tab = rng.uniform([-radius - 0.03, -0.004, 0.3 * height], [-radius, 0.004, height + 0.01], (n // 3, 3))
    return np.concatenate([wall, tab])


def test_register_upright_keeps_an_object_on_the_table_it_stands_on():
    """A tall narrow container's model fitted to a short wide one (another variant): ICP slides the model
    down onto the other's rim; told the table's height under it, the fit stands on the table."""
    model, observed = _container(0.022, 0.12), _container(0.03, 0.08, seed=1) + [0.5, -0.1, 0.0]
    assert register_upright(model, observed).T_world_obj[2, 3] < -0.01
    fit = register_upright(model, observed, floor=0.0).T_world_obj
    assert fit[2, 3] == 0.0 and np.allclose(fit[:3, 2], [0.0, 0.0, 1.0])


def test_small_object_faces_the_robot():
    """A grape-sized object shows no usable turn: its demo 'facing' direction is turned toward the robot."""
    model = _box_surface((0.02, 0.02, 0.02), n=5)
    reg = register_upright(model, model + [0.5, 0.2, 0.0], facing=np.array([0.0, 1.0]), toward=np.zeros(3))
    facing_world = reg.T_world_obj[:2, :2] @ [0.0, 1.0]
    to_robot = -np.array([0.5, 0.2]) / np.linalg.norm([0.5, 0.2])
    assert facing_world @ to_robot > 0.99


@pytest.fixture(scope="module")
def grape_env():
    env = make("scale-grape", robot="panda")
    env.reset(seed=1000)
    yield env
    env.close()


def test_robot_cameras_find_the_objects(grape_env):
    """observe_objects (depth + segmentation of the front and side cameras) gives one cluster per object,
    each centred within 3 cm of the object, and the table they stand on (world z 0) to within 2 mm (the
    truth is read here only to check)."""
    clusters, plane = observe_objects(grape_env)
    truth = grape_env.object_poses()
    assert len(clusters) == 2
    for c in clusters:
        assert min(np.linalg.norm(c.mean(axis=0)[:2] - T[:2, 3]) for T in truth.values()) < 0.03
        assert abs(_floor(plane, c)) < 0.002


def _tiny_bundle(pick_and_place_demo) -> Bundle:
    from egoshot.data.proliferate import demo_phases

    phases = demo_phases(pick_and_place_demo)
    torch.manual_seed(0)
    policy = DiffusionPolicy(DiffusionConfig(n_points=64, down_dims=(16, 32), feature_dim=16, step_embed_dim=16))
    return Bundle(policy=policy, references=phases.references, clouds=phases.clouds,
                  facing=phases.facing, keyposes=phases.keyposes())


def test_executor_reads_no_privileged_state(grape_env, pick_and_place_demo, monkeypatch):
    """Reset and a few coarse steps never touch the simulator's object poses; actions are finite twists."""
    def forbidden(*args, **kwargs):
        raise AssertionError("the executor read privileged simulator state")

    ex = CoarseExecutor(_tiny_bundle(pick_and_place_demo))

    def blind(call, *args):  # the simulator's own success detectors may read the state; the executor not
        with monkeypatch.context() as m:
            m.setattr(grape_env, "object_poses", forbidden)
            m.setattr(grape_env, "body_T", forbidden)
            return call(*args)

    blind(ex.reset, grape_env)
    for _ in range(2 * ex.ticks_per_step):
        a = blind(ex.act, None)
        assert a.shape == (7,) and np.all(np.isfinite(a))
        grape_env.step(a)
    assert set(ex.T_world) == {"cube", "box"}


def test_a_trial_plays_the_same_whichever_trials_ran_before_it(pick_and_place_demo, monkeypatch):
    """The policy's noise comes from the trial's seed, so an evaluation in parts (``egoshot run``, one per
    core) gives what one in one go does."""
    from egoshot.evaluation import rollout

    env = make("scale-grape", robot="panda")
    monkeypatch.setattr(env.task, "max_steps", 25)  # a few coarse steps: enough to differ
    bundle = _tiny_bundle(pick_and_place_demo)

    def path(executor, seed):
        ee = []
        rollout(env, executor, seed, on_step=lambda e: ee.append(e.ee_T()[:3, 3].copy()))
        return np.array(ee)

    in_one_go = CoarseExecutor(bundle, seed=3)
    path(in_one_go, 40)
    second = path(in_one_go, 41)
    alone, other_noise = path(CoarseExecutor(bundle, seed=3), 41), path(CoarseExecutor(bundle, seed=4), 41)
    env.close()
    assert np.array_equal(second, alone)
    assert not np.allclose(second[-1], other_noise[-1])  # the noise does move the arm


def test_fine_offsets_stay_inside_the_sphere_around_the_coarse_target(grape_env, pick_and_place_demo):
    """Whatever the fine policy outputs, the target the arm is sent is within 5 cm of the coarse target,
    and the fine step runs ten times per coarse step."""
    from egoshot.refine.reward import SPHERE, into_sphere

    class Wild:  # a fine policy gone wrong: huge offsets
        calls = 0

        def offset(self, observation):
            Wild.calls += 1
            assert observation.shape == (9,) and np.all(np.isfinite(observation))
            return into_sphere(np.random.default_rng(Wild.calls).uniform(-50, 50, 3))

    ex = CoarseExecutor(_tiny_bundle(pick_and_place_demo), fine=Wild())
    sent = []
    ex.reset(grape_env)
    ex._key_in_reach = lambda: ex.target[:3, 3]  # as if by a keypose: where the fine offsets apply
    real = ex.guard.command
    ex.guard.command = lambda T, target, g: (sent.append((target.copy(), ex.target.copy())), real(T, target, g))[1]
    for _ in range(2 * ex.ticks_per_step):
        grape_env.step(ex.act(None))
    assert ex.ticks_per_step == 10 and Wild.calls == 2 * ex.ticks_per_step
    gaps = [np.linalg.norm(t[:3, 3] - c[:3, 3]) for t, c in sent]
    assert max(gaps) <= SPHERE + 1e-9 and max(gaps) > 0.5 * SPHERE


def _at_first_phase(demo):
    """A tiny bundle's executor at its first phase, every object at the world origin (no env)."""
    bundle = _tiny_bundle(demo)
    ex = CoarseExecutor(bundle)
    ex.T_world = {n: np.eye(4) for n in bundle.clouds}
    ex.clouds = {n: torch.from_numpy(c.astype(np.float32)) for n, c in bundle.clouds.items()}
    ex.env = SimpleNamespace(controller=None)  # a robot without an arm: any grasp is holdable
    ex._first_phase()
    return bundle, ex


def test_gripper_acts_on_the_keyframe_pose(pick_and_place_demo):
    """Near the event's pose the executor goes onto it, then closes there and moves to the next phase;
    far from it, nothing happens even if the policy asks."""
    bundle, ex = _at_first_phase(pick_and_place_demo)
    key = ex._keypose()
    assert np.allclose(key[:3, 3], bundle.keyposes[0][:3, 3], atol=0.021) and abs(key[2, 1]) < 1e-9  # level jaws
    ee = {"T": key @ geo.make_T(p=[0.0, 0.0, -0.5 * GRASP_NEAR])}  # within GRASP_NEAR, not yet reached
    ex.env = SimpleNamespace(ee_T=lambda: ee["T"], controller=None)
    ex.queue = [np.array([0, 0, 0, 0, 0, 0, 1.0])]  # the policy asks to close
    assert ex._at_keyframe(np.eye(4)) and np.allclose(ex.target, key) and not ex.closed
    ee["T"] = key @ geo.make_T(p=[0.0, 0.0, 2 * KEY_ON])  # nearly there: not yet
    assert ex._at_keyframe(np.eye(4)) and not ex.closed
    ee["T"] = key @ geo.make_T(p=[0.0, 0.0, 0.5 * KEY_ON])  # arrived
    assert ex._at_keyframe(np.eye(4)) and ex.closed and ex.phase == 1
    ex._first_phase()
    ex.queue = [np.array([0, 0, 0, 0, 0, 0, 1.0])]
    ee["T"] = key @ geo.make_T(p=[0.0, 0.0, 2 * GRASP_NEAR])  # too far: the request is not granted
    assert not ex._at_keyframe(np.eye(4)) and not ex.closed
    # Asked from beside the object, low: the arm backs out along the approach where it is, lines up
    # over the pose, then comes down onto it.
    ex.queue = [np.array([0, 0, 0, 0, 0, 0, 1.0])]
    ee["T"] = key @ geo.make_T(p=[0.05, 0.0, 0.0])
    assert ex._at_keyframe(np.eye(4)) and not ex.closed
    assert np.allclose(ex.target[:3, 3], key[:3, 3] + 0.05 * key[:3, 0] - PRE_GRASP * key[:3, 2])
    ee["T"] = ex.target.copy()
    assert ex._at_keyframe(np.eye(4)) and not ex.closed
    assert np.allclose(ex.target[:3, 3], key[:3, 3] - PRE_GRASP * key[:3, 2])
    ee["T"] = key @ geo.make_T(p=[0.003, 0.0, -PRE_GRASP])  # over it
    assert ex._at_keyframe(np.eye(4)) and np.allclose(ex.target, key) and not ex.closed
    ee["T"] = key
    assert ex._at_keyframe(np.eye(4)) and ex.closed and ex.phase == 1


def test_the_plan_is_done_settle_steps_after_its_last_event(pick_and_place_demo):
    """With no gripper event left to make, the executor's plan is over once what it let go has had
    SETTLE control steps to come to rest (evaluation ends the trial there)."""
    bundle, ex = _at_first_phase(pick_and_place_demo)
    ex.tick = ex.last_event = 0
    for _ in range(bundle.n_events):
        ex.tick += 5 * SETTLE
        assert not ex.done  # an event is still to come
        ex._event(not ex.closed)
    ex.tick += SETTLE - 1
    assert not ex.done
    ex.tick += 1
    assert ex.done


def test_a_refused_event_drops_the_rest_of_the_plan(pick_and_place_demo):
    """Asked for the close too far from its pose, the executor makes the step's move but not the close,
    and plans afresh at the next step: the plan's later steps presuppose the close (pull-drawer's
    policy, refused the drawer's release 35 deg off its pull, went on to back away with the tab still
    in its fingers and pushed the drawer shut)."""
    _, ex = _at_first_phase(pick_and_place_demo)
    ee = {"T": ex._keypose() @ geo.make_T(p=[0.0, 0.0, -2 * GRASP_NEAR])}
    ex.env = SimpleNamespace(ee_T=lambda: ee["T"], controller=None)
    ex.history, ex.still = deque(maxlen=2), 0
    ask = np.array([0.0, 0.0, -0.1, 0, 0, 0, 1.0])  # down, and close
    ex.queue = deque([ask, np.array([0.0, 0.0, 0.1, 0, 0, 0, 1.0]), np.array([0.0, 0.2, 0.0, 0, 0, 0, 1.0])])
    plans = []
    ex._plan = lambda: (plans.append(1), ex.queue.append(np.zeros(7)))
    ex._next_target()
    assert not ex.closed and ex.phase == 0 and not ex.queue and not plans
    assert np.allclose(ex.target[:3, 3], ee["T"][:3, 3] + [0.0, 0.0, -0.1 * ex.bundle.coarse_dt])
    ex._next_target()
    assert plans == [1]


def test_a_policy_hovering_by_the_keyframe_pose_is_taken_onto_it(pick_and_place_demo):
    """Within GRASP_NEAR, a policy that keeps closing in is left to it; one that stops (STALL_STEPS coarse
    steps gaining under STALL_GAIN) without asking for the event is taken onto the pose."""
    _, ex = _at_first_phase(pick_and_place_demo)
    key = ex._keypose()
    ee = {"T": key}
    ex.env = SimpleNamespace(ee_T=lambda: ee["T"], controller=None)
    ex.queue = [np.zeros(7)]  # the policy keeps the gripper open: it does not ask
    for k in range(STALL_STEPS + 2):  # closing in, 2 STALL_GAIN a step
        ee["T"] = key @ geo.make_T(p=[0.0, 0.0, -0.9 * GRASP_NEAR + 2 * STALL_GAIN * k])
        assert not ex._at_keyframe(np.eye(4))
    for _ in range(STALL_STEPS - 1):  # hovering: not yet STALL_STEPS steps of it
        assert not ex._at_keyframe(np.eye(4))
    assert ex._at_keyframe(np.eye(4)) and ex.servo == 1 and not ex.closed
    ex._event(True)  # the next phase starts its own count
    assert ex.gaps == []


def test_a_policy_turning_away_from_the_keyframe_pose_is_taken_onto_it(pick_and_place_demo):
    """Once within GRASP_NEAR, a policy that turns away (the gap STALL_GAIN over its least so far) has
    passed the event's pose: it is taken onto it, though still closing in fast enough not to stall; one
    that turns away without coming within GRASP_NEAR is left to it."""
    _, ex = _at_first_phase(pick_and_place_demo)
    key = ex._keypose()
    ee = {"T": key}
    ex.env = SimpleNamespace(ee_T=lambda: ee["T"], controller=None)
    ex.queue = [np.zeros(7)]  # the policy does not ask
    at = lambda gap: key @ geo.make_T(p=[0.0, 0.0, -gap])
    for gap in (2.0 * GRASP_NEAR, 1.2 * GRASP_NEAR, 1.5 * GRASP_NEAR):  # nearest outside GRASP_NEAR: left alone
        ee["T"] = at(gap)
        assert not ex._at_keyframe(np.eye(4))
    ex.gaps = []
    nearest = 0.9 * GRASP_NEAR - 9 * STALL_GAIN
    for k in range(4):  # closing in, 3 STALL_GAIN a step
        ee["T"] = at(0.9 * GRASP_NEAR - 3 * STALL_GAIN * k)
        assert not ex._at_keyframe(np.eye(4))
    ee["T"] = at(nearest + 0.5 * STALL_GAIN)  # a wobble
    assert not ex._at_keyframe(np.eye(4))
    ee["T"] = at(nearest + 1.5 * STALL_GAIN)  # turned away
    assert ex._at_keyframe(np.eye(4)) and ex.servo == 1 and not ex.closed


def test_a_release_is_made_nearer_its_pose_than_a_close(pick_and_place_demo):
    """Between RELEASE_NEAR and GRASP_NEAR from the event's pose, a policy that turns away is taken onto
    a close's pose, not onto a release's: the servo's few steps carrying a part from there left it short
    of the drawer."""
    between = 0.5 * (RELEASE_NEAR + GRASP_NEAR)
    for closed in (False, True):
        _, ex = _at_first_phase(pick_and_place_demo)
        if closed:
            ex._event(True)
        key = ex._keypose()
        ex.queue = [np.array([0, 0, 0, 0, 0, 0, float(closed)])]  # the policy does not ask for the event
        ex.env = SimpleNamespace(ee_T=lambda p=key @ geo.make_T(p=[0.0, 0.0, -between]): p, controller=None)
        assert not ex._at_keyframe(np.eye(4))
        turned_away = key @ geo.make_T(p=[0.0, 0.0, -between - 1.5 * STALL_GAIN])
        ex.env = SimpleNamespace(ee_T=lambda p=turned_away: p, controller=None)
        assert ex._at_keyframe(np.eye(4)) is not closed and ex.servo == int(not closed)


def test_a_close_the_arm_cannot_hold_is_turned_about_its_closing_axis(grape_env, pick_and_place_demo):
    """A grasp pose tilted forward, far out, until the Panda's wrist is at its limit there (as open-box's
    demo pinched its lid's fin) is turned about the jaws' closing axis until every joint is JOINT_MARGIN
    from its limits: the fingertips and the closing axis stay where they were."""
    _, ex = _at_first_phase(pick_and_place_demo)
    ex.env = grape_env
    ik = grape_env.controller.ik
    q = grape_env.controller.joint_positions(grape_env.data)
    for tilt in np.radians(np.arange(0, 60, 2)):  # top-down, tilted forward about the closing axis
        key = geo.make_T(geo.axis_angle_to_matrix([0.0, -tilt, 0.0]) @ np.diag([1.0, -1.0, -1.0]), [0.42, 0.0, 0.1])
        result = ik.solve(key, q)
        if not result.success or ik.limit_margin(result.q) < 0.05:  # the IK stops a joint at its limit
            break
    else:
        pytest.fail("no tilt puts a joint at its limit")
    held = ex._holdable(key)
    assert np.allclose(held[:3, 3], key[:3, 3]) and np.allclose(held[:3, 1], key[:3, 1])
    assert geo.rotation_distance(held[:3, :3], key[:3, :3]) > np.radians(4)
    assert ik.solve(held, q).success and ik.limit_margin(ik.solve(held, q).q) >= JOINT_MARGIN
    assert np.allclose(ex._holdable(held), held)  # holdable as it is: kept


def test_while_holding_the_policy_moves_the_taught_gripper(pick_and_place_demo):
    """A close made at another pose than the taught one holds the object by that offset: the policy sees
    the taught gripper (where the demo's was, holding it so) and the robot's target follows its moves by
    the offset; an opening is where the taught gripper opens, carried by it too, and ends the offset."""
    _, ex = _at_first_phase(pick_and_place_demo)
    taught = ex.bundle.keyposes[0]
    G = geo.make_T(geo.axis_angle_to_matrix([0.0, 0.3, 0.0]), [0.015, 0.0, 0.0])
    ex.keyposes[0], ex.grasps[0] = taught @ G, G  # as ``_keypose`` leaves a close it moved
    ex._event(True)
    ee = taught @ G
    ex.env = SimpleNamespace(ee_T=lambda: ee, controller=None)
    _, state = ex._observe()
    assert np.allclose(state[:3], taught[:3, 3]) and np.allclose(state[3:9], geo.rot6d_from_matrix(taught[:3, :3]))
    ex.still, ex.keyframes = 0, False
    ex.queue = deque([np.array([0.0, 0.0, 0.1, 0.0, 0.4, 0.0, 1.0])])  # up and turning, still holding
    ex.history = deque(maxlen=2)
    ex._next_target()
    moved = geo.integrate_twist(taught, [0.0, 0.0, 0.1], [0.0, 0.4, 0.0], ex.bundle.coarse_dt)
    assert np.allclose(ex.target, moved @ G)
    assert np.allclose(ex._keypose(), ex.bundle.keyposes[1] @ G)
    ex._event(False)
    assert np.allclose(ex.grasp, np.eye(4))


def test_nan_prediction_holds_the_arm(pick_and_place_demo):
    """A policy that predicts NaN makes the executor stay where it is, not raise or move."""
    bundle = _tiny_bundle(pick_and_place_demo)
    ex = CoarseExecutor(bundle)
    ex.policy.predict_action = lambda *a, **k: torch.full((1, 16, 7), float("nan"))
    ex._first_phase()
    ex.generator = None
    ex.history.append((torch.zeros(64, 3), torch.zeros(11)))
    ex._plan()
    assert ex.nan_plans == 1 and len(ex.queue) == 1 and np.all(ex.queue[0] == 0)


def _guard_case():
    from egoshot.control.safety import ArmGuard

    guard = ArmGuard(0.05)
    T = np.eye(4)
    T[:3, 3] = [0.4, 0.0, 0.3]
    target = T.copy()
    target[:3, 3] += [0.1, 0.0, 0.0]
    return guard, T, target


def test_guard_caps_speed_and_keeps_the_target_in_the_workspace():
    guard, T, target = _guard_case()
    far = target.copy()
    far[:3, 3] = [2.0, 0.0, -1.0]  # beyond the box and under the table
    a = guard.command(T, far, 1.0)
    assert np.linalg.norm(a[:3]) == pytest.approx(guard.limits.max_speed) and a[6] == 1.0
    goal = np.clip(far[:3, 3], *guard.limits.workspace)
    assert np.allclose(a[:3] / np.linalg.norm(a[:3]), (goal - T[:3, 3]) / np.linalg.norm(goal - T[:3, 3]))


def test_watchdog_stops_the_arm_when_targets_stop_arriving():
    from egoshot.control.safety import WATCHDOG

    guard, T, target = _guard_case()
    assert np.linalg.norm(guard.command(T, target, 0.0)[:3]) > 0
    for _ in range(WATCHDOG):  # the last target still holds for WATCHDOG missed steps
        assert np.linalg.norm(guard.command(T, None, 0.0)[:3]) > 0
    a = guard.command(T, None, 0.0)
    assert np.all(a[:6] == 0.0) and guard.stopped == "watchdog"
    assert np.linalg.norm(guard.command(T, target, 0.0)[:3]) > 0  # a fresh target moves it again


def test_non_finite_target_stops_the_arm_at_once():
    guard, T, target = _guard_case()
    guard.command(T, target, 1.0)
    bad = target.copy()
    bad[0, 3] = np.nan
    a = guard.command(T, bad, 1.0)
    assert np.all(a[:6] == 0.0) and a[6] == 1.0 and guard.stopped == "non-finite target"
    assert np.all(guard.command(T, None, 1.0)[:6] == 0.0)  # and stays stopped until a finite target comes
