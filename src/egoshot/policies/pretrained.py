"""Policies pretrained on simulated manipulation primitives (D_s), trained once and cached.

D_s is ``egoshot.data.pretraining``'s scripted reach / grasp / place / pull / rotate episodes on
simple objects (not the evaluation tasks), in the demo format.  Each demo becomes a few episodes by
the same proliferation as a human demo, and a policy is trained on all of them.  The trained policy
is stored under a cache folder named by a hash of everything that made it (primitives, counts,
seeds, the policy's and the training's configs, egoshot's version), so asking again for the same
configuration loads it instead of training, and any change trains a new one.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch

from egoshot import __version__
from egoshot.data.demo import Demo
from egoshot.data.proliferate import ProliferationConfig, proliferate
from egoshot.policies.diffusion.configuration import DiffusionConfig
from egoshot.policies.diffusion.modeling import DiffusionPolicy
from egoshot.policies.training import PRESETS, TrainConfig, WindowDataset, train

PRIMITIVE_KINDS = ("reach", "grasp", "place", "pull", "rotate")


def cache_root() -> Path:
    """``$EGOSHOT_CACHE`` or ``~/.cache/egoshot``."""
    return Path(os.environ.get("EGOSHOT_CACHE", Path.home() / ".cache" / "egoshot"))


@dataclass(frozen=True)
class PretrainConfig:
    kinds: tuple[str, ...] = PRIMITIVE_KINDS
    demos_per_kind: int = 20
    episodes_per_demo: int = 5  # proliferated from each demo
    # Of the demos, those starting low over the table, clear of the objects, and lifting off first
    # (``Primitive.start_pose``): in a task a primitive member takes over where the last step let go.
    low_starts: float = 0.5
    seed: int = 0
    policy: DiffusionConfig = field(default_factory=DiffusionConfig)
    train: TrainConfig = PRESETS["quick"]

    def proliferation(self, demo_index: int) -> ProliferationConfig:
        return ProliferationConfig(episodes=self.episodes_per_demo, n_points=self.policy.n_points,
                                   seed=self.seed + demo_index, from_demo_start=True)

    def key(self) -> str:
        # The proliferation's settings too: a policy trained on other episodes is another policy.
        doc = json.dumps({**asdict(self), "policy": self.policy.to_dict(), "egoshot": __version__,
                          "proliferation": asdict(self.proliferation(0))}, sort_keys=True, default=float)
        return hashlib.sha256(doc.encode()).hexdigest()[:16]


def pretrained_folder(config: PretrainConfig, cache: Path | None = None) -> Path:
    """Where the policy for ``config`` is cached: ``policy/``, and its demos under ``data/``."""
    return (cache or cache_root()) / "pretrained" / config.key()


def is_cached(config: PretrainConfig, cache: Path | None = None) -> bool:
    """Whether the policy for ``config`` is trained and in the cache."""
    return (pretrained_folder(config, cache) / "policy" / "config.json").is_file()


def pretrained_policy(config: PretrainConfig = PretrainConfig(), cache: Path | None = None,
                      progress: bool = True) -> DiffusionPolicy:
    """The policy for ``config``: loaded from the cache, or generated, trained and cached."""
    from egoshot.data.pretraining import generate_pretraining

    folder = pretrained_folder(config, cache)
    if is_cached(config, cache):
        return DiffusionPolicy.load(folder / "policy")
    folder.mkdir(parents=True, exist_ok=True)
    demos = generate_pretraining(folder / "data", config.demos_per_kind, seed=config.seed, kinds=list(config.kinds),
                                 progress=progress, low_starts=config.low_starts)
    episodes = []
    for i, path in enumerate(demos):
        episodes += proliferate(Demo.load(path), config.proliferation(i))
    torch.manual_seed(config.seed)
    policy = DiffusionPolicy(config.policy)
    data = WindowDataset(episodes, config.policy.n_obs_steps, config.policy.horizon)
    policy.fit_normalizers(data.points.reshape(-1, 3), data.state, data.action)
    train(policy, data, config.train, folder, resume=(folder / "checkpoint").is_dir(), progress=progress)
    policy.save(folder / "policy", overwrite=True)
    (folder / "pretrain.json").write_text(json.dumps({**asdict(config), "policy": config.policy.to_dict(),
                                                      "demos": len(demos), "episodes": len(episodes)}, indent=2))
    return policy
