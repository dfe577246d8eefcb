"""DiffusionPolicy: training lowers the loss, predictions, save/load, and PolicyBatch equals its members."""

import dataclasses
import json

import pytest
import torch

from egoshot.errors import UserError
from egoshot.policies.batched import PolicyBatch
from egoshot.policies.diffusion import DiffusionConfig, DiffusionPolicy

# Small enough to train in seconds; the full default architecture is exercised by test_predict_action_shape.
TINY = DiffusionConfig(n_points=32, state_dim=3, action_dim=2, down_dims=(16, 32), feature_dim=16,
                       step_embed_dim=16, n_action_steps=4)


def synthetic_dataset(config: DiffusionConfig, n: int, seed: int = 0) -> dict[str, torch.Tensor]:
    """Actions a simple function of the last state: a ramp from state[:2] with slope state[2]."""
    g = torch.Generator().manual_seed(seed)
    state = torch.rand(n, config.n_obs_steps, config.state_dim, generator=g)
    points = 0.1 * torch.rand(n, config.n_obs_steps, config.n_points, 3, generator=g)  # m
    ramp = torch.linspace(0, 1, config.horizon)[:, None]
    return {"points": points, "state": state, "action": state[:, -1, None, :2] + ramp * state[:, -1, None, 2:3]}


def trained_policy(config: DiffusionConfig, data: dict, steps: int, seed: int = 0) -> DiffusionPolicy:
    torch.manual_seed(seed)
    policy = DiffusionPolicy(config)
    policy.fit_normalizers(data["points"], data["state"], data["action"])
    optimizer = torch.optim.AdamW(policy.parameters(), lr=1e-3)
    g = torch.Generator().manual_seed(seed)
    for _ in range(steps):
        loss = policy.compute_loss(data, g)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    return policy


def mean_loss(policy: DiffusionPolicy, data: dict) -> float:
    with torch.no_grad():  # the same noise and steps for every call
        return sum(policy.compute_loss(data, torch.Generator().manual_seed(i)).item() for i in range(4)) / 4


def test_training_lowers_the_loss_markedly():
    data = synthetic_dataset(TINY, 32)
    torch.manual_seed(0)
    before = mean_loss(DiffusionPolicy(TINY), data)
    after = mean_loss(trained_policy(TINY, data, steps=200), data)
    assert after < 0.25 * before, (before, after)


def test_compute_loss_is_reproducible_with_a_generator():
    data = synthetic_dataset(TINY, 4)
    policy = DiffusionPolicy(TINY)
    assert policy.compute_loss(data, torch.Generator().manual_seed(3)) == \
        policy.compute_loss(data, torch.Generator().manual_seed(3))


@pytest.mark.parametrize("encoder", ["dp3", "pointnet", "none"])
def test_predict_action_shape(encoder):
    config = DiffusionConfig(encoder=encoder)
    torch.manual_seed(0)
    policy = DiffusionPolicy(config).train()
    points = torch.randn(2, config.n_obs_steps, config.n_points, 3)
    actions = policy.predict_action(points, torch.randn(2, config.n_obs_steps, config.state_dim))
    assert actions.shape == (2, config.horizon, config.action_dim) and torch.isfinite(actions).all()
    assert policy.training  # predicting does not leave training mode
    assert all(not k.startswith(("noise_scheduler", "inference_scheduler")) for k in policy.state_dict())


def test_predictions_lie_in_the_fitted_action_range():
    data = synthetic_dataset(TINY, 8)
    policy = DiffusionPolicy(TINY)
    policy.fit_normalizers(data["points"], data["state"], 10.0 + data["action"])
    actions = policy.predict_action(data["points"], data["state"], torch.Generator().manual_seed(0))
    lo, hi = policy.action_normalizer.min, policy.action_normalizer.max
    assert ((actions >= lo - 1e-5) & (actions <= hi + 1e-5)).all()  # clip_sample keeps samples in [-1, 1]


def test_save_load_round_trip_gives_identical_actions(tmp_path):
    data = synthetic_dataset(TINY, 8)
    policy = trained_policy(TINY, data, steps=3)
    policy.save(tmp_path / "policy")
    assert sorted(p.name for p in (tmp_path / "policy").iterdir()) == ["config.json", "model.safetensors"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["policy"]  # no temporary folder left behind
    loaded = DiffusionPolicy.load(tmp_path / "policy")
    assert loaded.config == TINY
    assert torch.equal(loaded.action_normalizer.max, policy.action_normalizer.max)
    expected = policy.predict_action(data["points"], data["state"], torch.Generator().manual_seed(7))
    actual = loaded.predict_action(data["points"], data["state"], torch.Generator().manual_seed(7))
    assert torch.equal(actual, expected)


def test_save_replaces_an_existing_folder_only_when_asked(tmp_path):
    DiffusionPolicy(TINY).save(tmp_path / "p")
    with pytest.raises(FileExistsError):
        DiffusionPolicy(TINY).save(tmp_path / "p")
    other = dataclasses.replace(TINY, encoder="none")
    DiffusionPolicy(other).save(tmp_path / "p", overwrite=True)
    assert DiffusionPolicy.load(tmp_path / "p").config.encoder == "none"


def test_load_rejects_missing_and_corrupt_files(tmp_path):
    with pytest.raises(UserError, match="config.json is missing"):
        DiffusionPolicy.load(tmp_path / "nowhere")
    DiffusionPolicy(TINY).save(tmp_path / "p")
    (tmp_path / "p" / "model.safetensors").write_bytes(b"not a safetensors file")
    with pytest.raises(UserError, match="model.safetensors is corrupt"):
        DiffusionPolicy.load(tmp_path / "p")
    (tmp_path / "p" / "config.json").write_text("{")
    with pytest.raises(UserError, match="config.json is corrupt"):
        DiffusionPolicy.load(tmp_path / "p")
    (tmp_path / "p" / "config.json").write_text(json.dumps({**TINY.to_dict(), "num_inference_steps": 50}))
    with pytest.raises(UserError, match="num_inference_steps"):
        DiffusionPolicy.load(tmp_path / "p")


def test_load_rejects_weights_of_another_architecture(tmp_path):
    DiffusionPolicy(TINY).save(tmp_path / "a")
    DiffusionPolicy(dataclasses.replace(TINY, down_dims=(8, 16))).save(tmp_path / "b")
    (tmp_path / "b" / "config.json").replace(tmp_path / "a" / "config.json")
    with pytest.raises(UserError, match="does not match"):
        DiffusionPolicy.load(tmp_path / "a")


def members(config: DiffusionConfig, n: int) -> list[DiffusionPolicy]:
    """Policies with different weights and different normalisers."""
    policies = []
    for i in range(n):
        torch.manual_seed(i)
        policy = DiffusionPolicy(config)
        data = synthetic_dataset(config, 4, seed=i)
        policy.fit_normalizers(data["points"], data["state"], (i + 1) * data["action"])
        policies.append(policy)
    return policies


def test_policy_batch_equals_its_members_alone():
    policies = members(TINY, 3)
    data = synthetic_dataset(TINY, 2, seed=9)
    noise = torch.randn(3, 2, TINY.horizon, TINY.action_dim, generator=torch.Generator().manual_seed(0))
    batch = PolicyBatch(policies)
    together = batch.predict_action(data["points"], data["state"], noise=noise)  # observation broadcast
    alone = torch.stack([p.predict_action(data["points"], data["state"], noise=noise[i])
                         for i, p in enumerate(policies)])
    assert together.shape == (3, 2, TINY.horizon, TINY.action_dim)
    torch.testing.assert_close(together, alone, atol=1e-4, rtol=0)
    assert not torch.allclose(together[0], together[1])  # the members really differ
    per_member = batch.predict_action(data["points"].expand(3, -1, -1, -1, -1), data["state"].expand(3, -1, -1, -1),
                                      noise=noise)
    torch.testing.assert_close(per_member, together, atol=1e-6, rtol=0)


def test_policy_batch_draws_noise_from_the_generator():
    data = synthetic_dataset(TINY, 2)
    batch = PolicyBatch(members(TINY, 2))
    first = batch.predict_action(data["points"], data["state"], torch.Generator().manual_seed(1))
    assert torch.equal(first, batch.predict_action(data["points"], data["state"], torch.Generator().manual_seed(1)))


def test_policy_batch_rejects_different_architectures():
    wider = dataclasses.replace(TINY, down_dims=(32, 64))
    with pytest.raises(ValueError, match="architecture"):
        PolicyBatch([DiffusionPolicy(TINY), DiffusionPolicy(wider)])
    with pytest.raises(ValueError, match="architecture"):
        PolicyBatch([DiffusionPolicy(TINY), DiffusionPolicy(dataclasses.replace(TINY, encoder="none"))])
    fewer_steps = dataclasses.replace(TINY, num_inference_steps=5)
    with pytest.raises(ValueError, match="schedule"):
        PolicyBatch([DiffusionPolicy(TINY), DiffusionPolicy(fewer_steps)])


def test_behaviour_cloning_baseline_learns_and_round_trips(tmp_path):
    """The BC baseline (the same encoders, an MLP head) fits the synthetic actions and saves/loads."""
    from egoshot.policies.bc import BCPolicy

    data = synthetic_dataset(TINY, 32)
    torch.manual_seed(0)
    policy = BCPolicy(TINY)
    policy.fit_normalizers(data["points"], data["state"], data["action"])
    optimizer = torch.optim.AdamW(policy.parameters(), lr=1e-3)
    first = policy.compute_loss(data).item()
    for _ in range(200):
        loss = policy.compute_loss(data)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    assert loss.item() < 0.1 * first
    predicted = policy.predict_action(data["points"][:4], data["state"][:4])
    assert predicted.shape == (4, TINY.horizon, TINY.action_dim)
    assert torch.mean((predicted - data["action"][:4]) ** 2) < 0.01
    policy.save(tmp_path / "bc")
    again = BCPolicy.load(tmp_path / "bc")
    assert torch.equal(again.predict_action(data["points"][:4], data["state"][:4]), predicted)
