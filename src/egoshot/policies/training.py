"""Training a diffusion policy on episodes: observation/action windows, AdamW with a cosine schedule,
EMA weights, atomic checkpoints and a resume that continues exactly where the run stopped.

The batches and the diffusion noise come from generators seeded by ``TrainConfig.seed`` whose states
are saved in each checkpoint (with the weights, optimiser, schedule and EMA), so a run interrupted
and resumed gives the same weights as one that was not; the caller seeds the initial weights.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from egoshot.errors import UserError
from egoshot.io import atomic_path
from egoshot.policies.diffusion.modeling import DiffusionPolicy

CHECKPOINT = "checkpoint"  # the latest checkpoint's folder inside the training folder


@dataclass(frozen=True)
class TrainConfig:
    steps: int = 3000
    batch_size: int = 64
    lr: float = 1e-3  # our small U-Net and short budget: 1e-4 (DP3's) leaves the carry phases unlearnt at 3000 steps
    weight_decay: float = 1e-6
    warmup_steps: int = 100
    ema_power: float = 0.75  # EMA warm-up as diffusion_policy's: decay 1 - (1 + step)^-power, capped
    ema_max_decay: float = 0.9999
    checkpoint_every: int = 500
    # Steps drawn per cloud in a batch (each distinct cloud is encoded once per batch): 8 clouds of 8 steps
    # instead of 16 of 4 cut a step of pour-seasoning's egocentric policy 136 -> 113 ms, two trainings side
    # by side as ``egoshot run`` runs them (the cloud encoder's backward was most of it; alone, 4 clouds
    # of 16 gained 3 % more).
    steps_per_cloud: int = 8
    seed: int = 0


PRESETS = {"quick": TrainConfig(steps=3000), "full": TrainConfig(steps=20000, checkpoint_every=2000),
           "smoke": TrainConfig(steps=20, checkpoint_every=10)}  # smoke: checks that a flow runs, learns nothing


class WindowDataset:
    """Every step t of every episode as one sample: observations at t-To+1..t (clamped at the start),
    actions t..t+H-1 (past the end: still, with the last gripper command).

    A step's cloud is one of few per episode (one per reference object), so batches are drawn as
    groups of steps that see the same cloud, and each distinct cloud is encoded once per batch.
    """

    def __init__(self, episodes: list, n_obs_steps: int, horizon: int):
        if not episodes:
            raise UserError("no training episodes")
        self.clouds = torch.from_numpy(np.concatenate([e.clouds for e in episodes]))
        self.state = torch.from_numpy(np.concatenate([e.state for e in episodes]))
        action, obs_ix, act_ix, cloud_ix = [], [], [], []
        obs_offset = act_offset = cloud_offset = 0
        for e in episodes:
            n = len(e.state)
            still = e.action[-1].copy()
            still[:6] = 0
            action.append(np.concatenate([e.action, still[None]]))  # row n: the padding action
            t = np.arange(n)
            obs_ix.append(obs_offset + np.clip(t[:, None] + np.arange(1 - n_obs_steps, 1), 0, n - 1))
            act_ix.append(act_offset + np.minimum(t[:, None] + np.arange(horizon), n))
            cloud_ix.append(cloud_offset + e.cloud_index)
            obs_offset, act_offset, cloud_offset = obs_offset + n, act_offset + n + 1, cloud_offset + len(e.clouds)
        self.action = torch.from_numpy(np.concatenate(action))
        self.obs_ix = torch.from_numpy(np.concatenate(obs_ix))
        self.act_ix = torch.from_numpy(np.concatenate(act_ix))
        self.cloud_ix = torch.from_numpy(np.concatenate(cloud_ix))  # per step
        # Steps by the cloud they see, for drawing companions of an anchor step.
        order = torch.argsort(self.cloud_ix, stable=True)
        counts = torch.bincount(self.cloud_ix, minlength=len(self.clouds))
        self._by_cloud, self._start, self._count = order, torch.cumsum(counts, 0) - counts, counts

    def __len__(self) -> int:
        return len(self.obs_ix)

    @property
    def points(self) -> torch.Tensor:
        """Every step's cloud (for fitting the normaliser: the distinct clouds are enough)."""
        return self.clouds

    def sample(self, batch_size: int, generator: torch.Generator, per_cloud: int) -> dict[str, torch.Tensor]:
        """A batch: anchors drawn uniformly over steps, each with ``per_cloud`` - 1 companions seeing its
        cloud (so every step is still equally likely)."""
        anchors = torch.randint(0, len(self), (max(1, batch_size // per_cloud),), generator=generator)
        c = self.cloud_ix[anchors].repeat_interleave(per_cloud)
        pick = (torch.rand(len(c), generator=generator) * self._count[c]).long()
        return self.batch(self._by_cloud[self._start[c] + pick])

    def batch(self, ix: torch.Tensor) -> dict[str, torch.Tensor]:
        o = self.obs_ix[ix]
        used, index = torch.unique(self.cloud_ix[o], return_inverse=True)
        return {"points": self.clouds[used], "cloud_index": index, "state": self.state[o],
                "action": self.action[self.act_ix[ix]]}


def train(policy: DiffusionPolicy, data: WindowDataset, config: TrainConfig, out: Path, resume: bool = False,
          progress: bool = True, stop_after: int | None = None) -> dict:
    """Train ``policy`` in place (its weights end as the EMA's), checkpointing into ``out``/checkpoint.

    With ``resume``, the run continues from that checkpoint (the policy's own weights are replaced).
    ``stop_after`` ends the run after that many steps, as an interruption would (for tests).
    Returns the training log: loss per logged step, seconds, steps.
    """
    from diffusers.optimization import get_cosine_schedule_with_warmup
    from diffusers.training_utils import EMAModel
    from tqdm import tqdm

    out = Path(out)
    ckpt = out / CHECKPOINT
    batches = torch.Generator().manual_seed(config.seed)
    noise = torch.Generator().manual_seed(config.seed + 1)
    optimizer = torch.optim.AdamW(policy.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    schedule = get_cosine_schedule_with_warmup(optimizer, config.warmup_steps, config.steps)
    ema = EMAModel(policy.parameters(), decay=config.ema_max_decay, use_ema_warmup=True, power=config.ema_power)
    log = {"loss": [], "seconds": 0.0}
    step, running = 0, None
    if resume:
        if not (ckpt / "training.pt").is_file():
            raise UserError(f"nothing to resume: {ckpt} has no checkpoint (train without --resume)")
        try:
            saved = torch.load(ckpt / "training.pt", weights_only=False)
        except Exception as e:  # truncated or not a checkpoint: torch raises many kinds
            raise UserError(f"{ckpt / 'training.pt'} is corrupt ({type(e).__name__}): start afresh with "
                            "--force") from None
        if saved["config"] != asdict(config) or saved.get("policy_config") != policy.config.to_dict():
            raise UserError(f"{ckpt} was written with another training or policy config: resume with the same "
                            "preset, encoder and seed, or start afresh with --force")
        policy.load_state_dict(saved["policy"])
        optimizer.load_state_dict(saved["optimizer"])
        schedule.load_state_dict(saved["schedule"])
        ema.load_state_dict(saved["ema"])
        batches.set_state(saved["batches"])
        noise.set_state(saved["noise"])
        step, log, running = saved["step"], saved["log"], saved["running"]
    policy.train()
    t0 = time.perf_counter() - log["seconds"]
    bar = tqdm(total=config.steps, initial=step, desc="train", unit="step", disable=not progress, leave=False)
    while step < config.steps:
        loss = policy.compute_loss(data.sample(config.batch_size, batches, config.steps_per_cloud), generator=noise)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        schedule.step()
        ema.step(policy.parameters())
        step += 1
        running = loss.item() if running is None else 0.98 * running + 0.02 * loss.item()
        if step % 50 == 0 or step == config.steps:
            log["loss"].append((step, running))
            bar.set_postfix(loss=f"{running:.4f}")
        bar.update()
        if step % config.checkpoint_every == 0 or step == config.steps:
            log["seconds"] = time.perf_counter() - t0
            ckpt.mkdir(parents=True, exist_ok=True)
            with atomic_path(ckpt / "training.pt") as tmp:  # replaced in one rename: never half written
                torch.save({"policy": policy.state_dict(), "optimizer": optimizer.state_dict(),
                            "schedule": schedule.state_dict(), "ema": ema.state_dict(),
                            "batches": batches.get_state(), "noise": noise.get_state(), "step": step,
                            "log": log, "running": running, "config": asdict(config),
                            "policy_config": policy.config.to_dict()}, tmp)
            with atomic_path(ckpt / "step.json") as tmp:
                tmp.write_text(json.dumps({"step": step, "of": config.steps}))
        if stop_after is not None and step >= stop_after:
            bar.close()
            return log
    bar.close()
    ema.copy_to(policy.parameters())
    policy.eval()
    log["steps"] = step
    return log
