"""Pretraining primitives: experts that succeed, and their demos in the demo format."""

import dataclasses

import numpy as np
import pytest

from egoshot.data import pretraining
from egoshot.data.demo import Demo
from egoshot.data.pretraining import generate_pretraining, record_primitive
from egoshot.sim import TASKS
from egoshot.sim.primitives import PRIMITIVES, make_primitive


def run_expert(env, seed: int) -> dict:
    env.reset(seed=seed)
    expert = env.task.expert(env)
    for _ in range(env.task.max_steps):
        *_, info = env.step(expert(env))
        if expert.done:
            break
    return info


@pytest.fixture(scope="module")
def demos() -> dict[str, Demo]:
    return {kind: record_primitive(kind, seed=11) for kind in PRIMITIVES}


def test_primitives_are_not_evaluation_tasks():
    assert set(PRIMITIVES) == {"reach", "grasp", "place", "pull", "rotate"}
    assert not set(PRIMITIVES) & set(TASKS)


@pytest.mark.parametrize("kind", PRIMITIVES)
def test_expert_succeeds(kind):
    env = make_primitive(kind, robot="gripper")
    for seed in (1, 2, 3):  # the variants come from the seed
        info = run_expert(env, seed)
        assert info["is_success"], f"{kind} seed {seed} ({info['variant']}): {info['subtasks']}"
    env.close()


@pytest.mark.parametrize("kind", PRIMITIVES)
def test_expert_succeeds_with_the_panda(kind):
    env = make_primitive(kind, robot="panda")
    info = run_expert(env, 4)
    assert info["is_success"], f"{kind} ({info['variant']}): {info['subtasks']}"
    env.close()


@pytest.mark.parametrize("kind", PRIMITIVES)
def test_a_low_start_lifts_straight_off_and_the_expert_succeeds(kind):
    """Started low over the table, clear of every object, the expert first rises straight up to LIFT_OFF
    (no sideways drag from where a previous step let go), then does the primitive."""
    from egoshot.sim.primitives import LIFT_OFF, LOW_START_CLEAR, LOW_START_Z

    env = make_primitive(kind, robot="gripper", low_starts=1.0)
    env.reset(seed=6)
    start = env.ee_T()[:3, 3]
    assert LOW_START_Z[0] - 0.005 < start[2] < LOW_START_Z[1] + 0.005
    assert all(np.linalg.norm(env.body_T(o)[:2, 3] - start[:2]) > LOW_START_CLEAR for o in env.task.objects)
    expert, lifted = env.task.expert(env), False
    for _ in range(env.task.max_steps):
        *_, info = env.step(expert(env))
        p = env.ee_T()[:3, 3]
        lifted |= p[2] > LIFT_OFF - 0.02
        if not lifted:
            assert np.linalg.norm(p[:2] - start[:2]) < 0.01, "moved sideways before lifting off"
        if expert.done:
            break
    assert info["is_success"], f"{kind} ({info['variant']}): {info['subtasks']}"
    env.close()


def test_pretraining_episodes_start_where_the_expert_did():
    """A primitive's proliferated episodes (from_demo_start) begin at its expert's start relative to the
    object, a low one too, and rise straight off from there; a person's demo gets an approach from the
    robot's start pose above the table instead."""
    from egoshot.data.proliferate import proliferate
    from egoshot.policies.pretrained import PretrainConfig
    from egoshot.sim.primitives import LIFT_OFF

    env = make_primitive("grasp", robot="gripper", low_starts=1.0)
    demo = record_primitive("grasp", seed=1001, env=env)
    env.close()
    config = PretrainConfig().proliferation(0)
    assert config.from_demo_start
    start = demo.T_obj_gripper[0, :3, 3]
    for ep in proliferate(demo, dataclasses.replace(config, episodes=3, recoveries=0)):
        T_obj = ep.T_world_obj["object"]
        first = (np.linalg.inv(T_obj) @ ep.T_world_ee[0])[:3, 3]
        assert np.allclose(first, ep.scale * start, atol=1e-6)
        rise = ep.T_world_ee[1, :3, 3] - ep.T_world_ee[0, :3, 3]
        assert rise[2] > 0.5 * (LIFT_OFF - ep.T_world_ee[0, 2, 3]) and np.linalg.norm(rise[:2]) < 0.01
    person = proliferate(demo, dataclasses.replace(config, episodes=1, recoveries=0, from_demo_start=False))[0]
    assert person.T_world_ee[0, 2, 3] > 0.3


@pytest.mark.parametrize("kind", PRIMITIVES)
def test_idle_robot_fires_no_subtask(kind):
    env = make_primitive(kind, robot="gripper")
    env.reset(seed=5)
    for _ in range(env.task.max_steps):
        *_, truncated, info = env.step(np.zeros(7))
        assert info["num_subtasks_done"] == 0
        if truncated:
            break
    env.close()


def test_demo_round_trips(demos, tmp_path):
    demo = demos["place"]
    loaded = Demo.load(demo.save(tmp_path / "place"))
    for name in ("frames", "T_obj_gripper", "width", "closed", "distance", "actions", "hand_visible", "T_cam_obj"):
        np.testing.assert_allclose(getattr(loaded, name), getattr(demo, name), err_msg=name)
    assert loaded.events == demo.events and loaded.objects == demo.objects and loaded.meta == demo.meta
    assert loaded.fps == pytest.approx(20.0) and loaded.camera["task"] == "place"
    assert set(loaded.clouds) == {"object", "pad"}
    np.testing.assert_allclose(loaded.clouds["pad"], demo.clouds["pad"], atol=1e-6)  # stored as float32
    np.testing.assert_allclose(loaded.T_obj_other["pad"], demo.T_obj_other["pad"])


@pytest.mark.parametrize("kind", PRIMITIVES)
def test_demo_is_consistent(demos, kind):
    demo = demos[kind]
    n = demo.n_frames
    assert demo.meta["success"] and demo.meta["primitive"] == kind and demo.meta["reference_frame"] == 0
    assert demo.hand_visible.all() and len(demo.frames) == n and demo.T_cam_obj.shape == (n, 4, 4)
    assert ((demo.distance >= 0) & (demo.distance <= 0.15)).all()
    np.testing.assert_array_equal(demo.actions[:, 6], demo.closed)
    assert set(demo.clouds) == {"object", *demo.objects[1:]} and all(len(c) > 50 for c in demo.clouds.values())
    # Events alternate close, open, ... in time, and the gripper status follows them.
    kinds = [e["event"] for e in demo.events]
    assert kinds == (["close", "open"] * 4)[: len(kinds)] and (kind == "reach") == (not kinds)
    frames = [e["frame"] for e in demo.events]
    assert frames == sorted(frames) and all(e["object"] == demo.objects[0] for e in demo.events)
    for e in demo.events:
        f = e["frame"]
        assert demo.closed[f] == (e["event"] == "close") and demo.closed[f - 1] != demo.closed[f]


@pytest.mark.parametrize("kind", ["grasp", "place", "pull", "rotate"])
def test_gripper_is_at_the_object_when_it_closes(demos, kind):
    demo = demos[kind]
    close = demo.events[0]["frame"]
    p = demo.T_obj_gripper[close, :3, 3]
    cloud = demo.clouds["object"]
    lo, hi = cloud.min(axis=0) - 0.01, cloud.max(axis=0) + 0.01
    assert np.all(p[:2] > lo[:2]) and np.all(p[:2] < hi[:2]), f"gripper at {p}, object spans {lo}..{hi}"
    assert 0.0 < p[2] < hi[2] + 0.03
    if kind in ("grasp", "place", "rotate"):  # grasped at its centre (rotate: on the knob's axis)
        assert np.linalg.norm(p[:2]) < 0.02
    assert demo.distance[close:close + 10].min() < 0.003  # the fingers touch it once closed


def test_object_frames_are_upright_on_the_table(demos):
    for kind, demo in demos.items():
        T_world_obj = np.array(demo.camera["T_world_cam"]) @ demo.T_cam_obj
        np.testing.assert_allclose(T_world_obj[0, :3, 2], [0, 0, 1], atol=1e-6, err_msg=kind)
        assert abs(T_world_obj[0, 2, 3]) < 1e-9  # the origin lies on the table
        for name, T in demo.T_obj_other.items():
            np.testing.assert_allclose(T[0, :3, 2], [0, 0, 1], atol=1e-6, err_msg=f"{kind}: {name}")


def test_mechanisms_keep_their_frame_and_the_motion_shows_in_the_trajectory(demos):
    pull, rotate = demos["pull"], demos["rotate"]
    for demo in (pull, rotate):
        np.testing.assert_allclose(demo.T_cam_obj, np.broadcast_to(demo.T_cam_obj[0], demo.T_cam_obj.shape))
    close, release = (e["frame"] for e in pull.events)
    pulled = pull.T_obj_gripper[close, :3, 3] - pull.T_obj_gripper[release, :3, 3]
    assert pulled[0] > 0.1 and abs(pulled[1]) < 0.01  # toward the robot along the crate's -x
    close, release = (e["frame"] for e in rotate.events)
    R = rotate.T_obj_gripper[release, :3, :3] @ rotate.T_obj_gripper[close, :3, :3].T
    assert np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))) > 80


def test_recording_is_deterministic(demos):
    again = record_primitive("place", seed=11)
    np.testing.assert_array_equal(again.T_obj_gripper, demos["place"].T_obj_gripper)
    assert again.events == demos["place"].events


def test_generation_resumes_without_redoing_demos(tmp_path, monkeypatch):
    paths = generate_pretraining(tmp_path, 2, seed=3, kinds=["reach", "grasp"], progress=False)
    assert [p.name for p in paths] == ["reach-0000", "reach-0001", "grasp-0000", "grasp-0001"]
    assert all(Demo.load(p).meta["success"] for p in paths)
    assert Demo.load(paths[0]).meta["seed"] != Demo.load(paths[1]).meta["seed"]

    def fail(*args, **kwargs):
        raise AssertionError("an existing demo was recorded again")

    monkeypatch.setattr(pretraining, "_record", fail)
    assert generate_pretraining(tmp_path, 2, seed=3, kinds=["reach", "grasp"], progress=False) == paths
