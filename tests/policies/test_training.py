"""Training on proliferated episodes: batches, resume after an interruption, the bundle on disk."""

import json
from dataclasses import replace

import numpy as np
import pytest
import torch

from egoshot.cli import main
from egoshot.data.proliferate import ProliferationConfig, proliferate
from egoshot.errors import UserError
from egoshot.policies.bundle import Bundle, train_bundle
from egoshot.policies.diffusion.configuration import DiffusionConfig
from egoshot.policies.diffusion.modeling import DiffusionPolicy
from egoshot.policies.training import CHECKPOINT, TrainConfig, WindowDataset, train

SMALL = DiffusionConfig(n_points=64, down_dims=(16, 32), feature_dim=16, step_embed_dim=16)


@pytest.fixture(scope="module")
def episodes(pick_and_place_demo):
    return proliferate(pick_and_place_demo, ProliferationConfig(episodes=6, n_points=64))


def _fresh(data: WindowDataset) -> DiffusionPolicy:
    torch.manual_seed(0)
    policy = DiffusionPolicy(SMALL)
    policy.fit_normalizers(data.points.reshape(-1, 3), data.state, data.action)
    return policy


def test_windows_and_grouped_batches(episodes):
    """Windows clamp at the start and pad with a still step at the end; a batch's steps come in groups
    that see one cloud, and each distinct cloud is in the batch once."""
    data = WindowDataset(episodes, n_obs_steps=2, horizon=16)
    assert len(data) == sum(len(e.state) for e in episodes)
    first = data.batch(torch.tensor([0]))
    assert torch.equal(first["state"][0, 0], first["state"][0, 1])  # t = 0: the first observation twice
    n = len(episodes[0].state)
    last = data.batch(torch.tensor([n - 1]))["action"][0]
    assert torch.all(last[1:, :6] == 0) and torch.all(last[1:, 6] == last[0, 6])
    per_cloud = TrainConfig().steps_per_cloud
    batch = data.sample(32, torch.Generator().manual_seed(0), per_cloud)
    assert batch["state"].shape == (32, 2, 11) and batch["action"].shape == (32, 16, 7)
    assert len(batch["points"]) == len(torch.unique(batch["cloud_index"])) <= 32 // per_cloud + 8


def test_resume_equals_uninterrupted(episodes, tmp_path):
    """Stopped after its first checkpoint and resumed, a run ends with the same weights as one that ran through."""
    data = WindowDataset(episodes, 2, 16)
    config = TrainConfig(steps=40, batch_size=8, checkpoint_every=20, warmup_steps=5)
    whole = _fresh(data)
    train(whole, data, config, tmp_path / "whole", progress=False)

    part = _fresh(data)
    train(part, data, replace(config, steps=40), tmp_path / "part", progress=False, stop_after=20)
    assert json.loads((tmp_path / "part" / CHECKPOINT / "step.json").read_text())["step"] == 20
    resumed = DiffusionPolicy(SMALL)  # a new process: weights come from the checkpoint
    train(resumed, data, config, tmp_path / "part", resume=True, progress=False)
    for (k, a), b in zip(whole.state_dict().items(), resumed.state_dict().values()):
        assert torch.equal(a, b), k
    with pytest.raises(UserError, match="another training or policy config"):
        train(DiffusionPolicy(SMALL), data, replace(config, lr=3e-4), tmp_path / "part", resume=True, progress=False)


def test_bundle_round_trip_and_cli_errors(pick_and_place_demo, tmp_path, capsys):
    """train_bundle writes a bundle that loads back to the same predictions; the CLI refuses to
    overwrite it, to resume what has no checkpoint, and to load what is not a bundle (exit 2)."""
    demo = tmp_path / "demo"
    pick_and_place_demo.save(demo)
    out = tmp_path / "bundle"
    bundle = train_bundle(demo, out, proliferation=ProliferationConfig(episodes=4, n_points=64),
                          train_config=TrainConfig(steps=10, batch_size=8, checkpoint_every=5), progress=False,
                          policy_config=SMALL)
    loaded = Bundle.load(out)
    assert loaded.references == ["cube", "box", "box"] and loaded.n_events == 2
    assert (out / "plots" / "loss.png").stat().st_size > 0
    pts, st = torch.randn(1, 2, 64, 3) * 0.05, torch.randn(1, 2, 11)
    g = lambda: torch.Generator().manual_seed(3)  # noqa: E731
    assert torch.equal(bundle.policy.predict_action(pts, st, g()), loaded.policy.predict_action(pts, st, g()))
    assert np.allclose(loaded.clouds["box"], bundle.clouds["box"], atol=1e-6)

    assert main(["train", str(demo), "--out", str(out)]) == 2
    assert "already exists" in capsys.readouterr().err
    assert main(["train", str(demo), "--out", str(tmp_path / "new"), "--resume"]) == 2
    assert "nothing to resume" in capsys.readouterr().err
    assert main(["eval", str(demo), "--task", "scale-grape", "--episodes", "1"]) == 2
    assert "not a bundle" in capsys.readouterr().err


def test_pretrained_policy_is_trained_once_and_cached(tmp_path, monkeypatch):
    """The same pretraining config loads the cached policy (same predictions, no new training);
    another config, or other proliferation settings, get another cache entry."""
    from egoshot.data.proliferate import ProliferationConfig
    from egoshot.policies.pretrained import PretrainConfig, pretrained_policy

    config = PretrainConfig(kinds=("reach",), demos_per_kind=2, episodes_per_demo=2, policy=SMALL,
                            train=TrainConfig(steps=5, batch_size=8, checkpoint_every=5))
    first = pretrained_policy(config, cache=tmp_path, progress=False)
    folder = tmp_path / "pretrained" / config.key()
    stamp = (folder / "policy" / "model.safetensors").stat().st_mtime_ns
    again = pretrained_policy(config, cache=tmp_path, progress=False)
    assert (folder / "policy" / "model.safetensors").stat().st_mtime_ns == stamp
    pts, st = torch.randn(1, 2, 64, 3) * 0.05, torch.randn(1, 2, 11)
    g = lambda: torch.Generator().manual_seed(0)  # noqa: E731
    assert torch.equal(first.predict_action(pts, st, g()), again.predict_action(pts, st, g()))
    assert replace(config, seed=1).key() != config.key()
    key = config.key()
    monkeypatch.setattr(PretrainConfig, "proliferation", lambda self, i: ProliferationConfig(recoveries=0))
    assert config.key() != key
