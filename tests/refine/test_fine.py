"""The fine controller's environment and its SAC training, on a tiny bundle in the robot world."""

import numpy as np
import pytest
import torch

from egoshot.control.executor import CoarseExecutor
from egoshot.policies.bundle import Bundle
from egoshot.policies.diffusion.configuration import DiffusionConfig
from egoshot.policies.diffusion.modeling import DiffusionPolicy
from egoshot.policies.keypose import KeyposePolicy
from egoshot.refine.fine import OBS_DIM, FineConfig, FineController, FineEnv, train_fine
from egoshot.refine.reward import SPHERE, fine_reward, into_sphere
from egoshot.sim import make


@pytest.fixture(scope="module")
def world(pick_and_place_demo):
    from egoshot.data.proliferate import demo_phases

    phases = demo_phases(pick_and_place_demo)
    torch.manual_seed(0)
    policy = DiffusionPolicy(DiffusionConfig(n_points=64, down_dims=(16, 32), feature_dim=16, step_embed_dim=16))
    bundle = Bundle(policy=policy, references=phases.references, clouds=phases.clouds, facing=phases.facing,
                    keyposes=phases.keyposes())
    env = make("scale-grape", robot="panda")
    yield env, CoarseExecutor(bundle)
    env.close()


def test_fine_env_asks_only_where_its_offset_applies_and_pays_the_formula(world):
    env, ex = world
    ex = CoarseExecutor(ex.bundle, policy=KeyposePolicy(ex.bundle))  # classical control: it nears the keyposes
    fine = FineEnv(env, ex, budget=2000)
    obs, _ = fine.reset(seed=5)
    assert obs.shape == (OBS_DIM,) and fine.observation_space.contains(obs)
    asked = checked = 0
    while asked < 6 and not fine.spent:
        assert ex.fine_applies()  # every step it is asked for moves the coarse target
        before, action = fine.control_steps, np.array([0.5, -0.2, 0.3], np.float32) * (asked % 2)
        p0 = env.ee_T()[:3, 3].copy()
        target = ex.target[:3, 3].copy()
        obs, r, terminated, truncated, _ = fine.step(action)
        asked += 1
        # Paid at the position the step sends the arm to: the coarse target, moved by the fine action.
        if fine.control_steps == before + 1:  # the next step is its own again: ``commanded`` is still this one's
            p_next = ex.commanded[:3, 3]
            checked += 1
            assert np.allclose(p_next, target + ex.T_world[ex.reference][:3, :3] @ into_sphere(action))
            assert r == fine_reward(p_next, ex.p_target(), p_next - p0, ex.coarse_direction, fine.reward)
        if terminated or truncated:
            fine.reset()
    assert asked == 6 and fine.fine_steps == 6 and checked
    assert fine.control_steps > fine.fine_steps  # the coarse steps between ran without it
    # The target sits where the observation says, in the reference object's frame, in sphere radii.
    R = ex.T_world[ex.reference][:3, :3]
    assert np.allclose(R @ obs[:3] * SPHERE, ex.p_target() - env.ee_T()[:3, 3], atol=1e-5)


def test_fine_env_ends_its_search_when_the_budget_is_spent(world):
    env, ex = world  # an untrained policy: it never nears a keypose
    fine = FineEnv(env, ex, budget=150)
    fine.reset(seed=5)
    assert fine.spent and fine.fine_steps == 0
    _, r, terminated, truncated, _ = fine.step(np.zeros(3, np.float32))
    assert truncated and not terminated and r == 0.0 and fine.control_steps == 150


def test_the_fine_target_is_the_keypose_where_the_sphere_reaches_it_else_the_coarse_target(world):
    env, ex = world
    env.reset(seed=5)  # its own episode: run alone (as pytest-xdist may), the world was never reset
    ex.reset(env)
    key = ex.T_world[ex.reference] @ ex._keypose()
    for off, reached in ((0.03, True), (0.08, False)):
        ex.target = key.copy()
        ex.target[:3, 3] += [0.0, off, 0.0]
        assert np.allclose(ex.p_target(), key[:3, 3] if reached else ex.target[:3, 3])
    ex.phase = ex.bundle.n_events  # after the last event: the coarse target
    assert np.allclose(ex.p_target(), ex.target[:3, 3])


def test_the_fine_offset_moves_the_coarse_target_only_where_the_sphere_reaches_the_keypose(world):
    env, ex = world
    obs, _ = env.reset(seed=5)
    ex.reset(env)
    key = ex.T_world[ex.reference] @ ex._keypose()
    offset = np.array([0.0, 0.0, 0.02])
    for off, reached in ((0.03, True), (0.08, False)):
        ex.target = key.copy()
        ex.target[:3, 3] += [0.0, off, 0.0]
        ex.tick = 1  # between coarse steps: the coarse target stays
        ex.act(obs, offset=offset)
        moved = ex.T_world[ex.reference][:3, :3] @ offset if reached else np.zeros(3)
        assert np.allclose(ex.commanded[:3, 3], ex.target[:3, 3] + moved)


def test_sac_trains_and_round_trips(world, tmp_path):
    env, ex = world
    controller = train_fine(env, ex, FineConfig(steps=300, learning_starts=100, batch_size=32))
    controller.save(tmp_path / "fine")
    again = FineController.load(tmp_path / "fine")
    # What its training saw is kept: here all coarse steps (an untrained policy nears no keypose).
    assert again.trained == controller.trained == {"control_steps": 300, "fine_steps": 0, "updates": 0}
    obs = np.random.default_rng(0).normal(size=(5, OBS_DIM)).astype(np.float32)
    for o in obs:
        a, b = controller.offset(o), again.offset(o)
        assert np.allclose(a, b) and np.linalg.norm(a) <= SPHERE + 1e-9


def test_a_fine_controller_trained_on_other_observation_units_is_refused(world, tmp_path):
    import json

    from egoshot.errors import UserError

    env, ex = world
    train_fine(env, ex, FineConfig(steps=150, learning_starts=100, batch_size=32)).save(tmp_path / "fine")
    doc = json.loads((tmp_path / "fine" / "fine.json").read_text())
    del doc["observation_units"]  # as saved before observations were in sphere radii
    (tmp_path / "fine" / "fine.json").write_text(json.dumps(doc))
    with pytest.raises(UserError, match="trained on observations in metres"):
        FineController.load(tmp_path / "fine")

