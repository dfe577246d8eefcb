"""The fine controller's environment and its SAC training, on a tiny bundle in the robot world."""

import numpy as np
import pytest
import torch

from egoshot.control.executor import CoarseExecutor
from egoshot.policies.bundle import Bundle
from egoshot.policies.diffusion.configuration import DiffusionConfig
from egoshot.policies.diffusion.modeling import DiffusionPolicy
from egoshot.refine.fine import OBS_DIM, FineConfig, FineController, FineEnv, train_fine
from egoshot.refine.reward import SPHERE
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


def test_fine_env_follows_the_gym_api_and_pays_the_formula(world):
    env, ex = world
    fine = FineEnv(env, ex)
    obs, _ = fine.reset(seed=5)
    assert obs.shape == (OBS_DIM,) and fine.observation_space.contains(obs)
    p_target = ex.p_target()
    obs, r, terminated, truncated, _ = fine.step(np.zeros(3, np.float32))
    assert np.isfinite(r) and r <= -fine.reward.alpha * np.linalg.norm(env.ee_T()[:3, 3] - p_target) + 0.101
    # The target keypose sits where the observation says, in the reference object's frame.
    R = ex.T_world[ex.reference][:3, :3]
    assert np.allclose(R @ obs[:3], ex.p_target() - env.ee_T()[:3, 3], atol=1e-5)


def test_sac_trains_and_round_trips(world, tmp_path):
    env, ex = world
    controller = train_fine(env, ex, FineConfig(steps=300, learning_starts=100, batch_size=32))
    controller.save(tmp_path / "fine")
    again = FineController.load(tmp_path / "fine")
    obs = np.random.default_rng(0).normal(size=(5, OBS_DIM)).astype(np.float32)
    for o in obs:
        a, b = controller.offset(o), again.offset(o)
        assert np.allclose(a, b) and np.linalg.norm(a) <= SPHERE + 1e-9
