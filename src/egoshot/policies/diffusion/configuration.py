"""The diffusion policy's hyper-parameters, saved as JSON beside its weights."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

from egoshot.policies.encoders import POINT_ENCODERS

MAX_INFERENCE_STEPS = 10  # the latency budget allows at most 10 DDIM steps per prediction


@dataclass(frozen=True)
class DiffusionConfig:
    encoder: str = "dp3"  # point encoder: "dp3", "pointnet" or "none" (state only)
    n_points: int = 512  # points per observed cloud, in the object frame (m)
    state_dim: int = 11
    action_dim: int = 7
    n_obs_steps: int = 2  # observation history the policy conditions on
    horizon: int = 16  # predicted action steps
    n_action_steps: int = 8  # of which are executed before predicting again
    feature_dim: int = 64  # per observation step, of each of the point and state features
    # U-Net widths: the widest measured that predicts in <= 25 ms on 2 CPU cores (~21 ms; (32, 64, 128)
    # ~27 ms, (96, 192) ~30 ms, (64, 128, 256) ~36 ms: benchmarks/policy_latency.py).
    down_dims: tuple[int, ...] = (64, 128)
    step_embed_dim: int = 64
    kernel_size: int = 5
    n_groups: int = 8
    num_train_timesteps: int = 100
    beta_schedule: str = "squaredcos_cap_v2"
    # The network predicts the clean actions ("sample", as DP3) or the noise ("epsilon"): on one
    # proliferated demo "sample" fits the action chunks several times closer at the same budget.
    prediction_type: str = "sample"
    num_inference_steps: int = 10
    clip_sample: bool = True

    def __post_init__(self):
        object.__setattr__(self, "down_dims", tuple(self.down_dims))
        if self.encoder not in POINT_ENCODERS:
            raise ValueError(f"unknown encoder {self.encoder!r}: choose one of {', '.join(POINT_ENCODERS)}")
        if self.prediction_type not in ("epsilon", "sample"):
            raise ValueError(f"prediction_type must be 'epsilon' or 'sample', not {self.prediction_type!r}")
        if not 1 <= self.num_inference_steps <= min(MAX_INFERENCE_STEPS, self.num_train_timesteps):
            raise ValueError(f"num_inference_steps must be in 1..{MAX_INFERENCE_STEPS} (and at most "
                             f"num_train_timesteps), not {self.num_inference_steps}")
        if not 1 <= self.n_action_steps <= self.horizon:
            raise ValueError(f"n_action_steps must be in 1..horizon={self.horizon}, not {self.n_action_steps}")
        if self.horizon % 2 ** (len(self.down_dims) - 1):
            raise ValueError(f"horizon {self.horizon} must be divisible by 2**(len(down_dims) - 1) "
                             "(the U-Net halves it at each level but the last)")
        if any(d % self.n_groups for d in self.down_dims):
            raise ValueError(f"every down_dims entry must be divisible by n_groups={self.n_groups}")

    def to_dict(self) -> dict[str, Any]:
        """JSON-safe (tuples become lists; from_dict turns them back)."""
        return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(self).items()}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> DiffusionConfig:
        unknown = set(d) - {f.name for f in dataclasses.fields(cls)}
        if unknown:
            raise ValueError(f"unknown DiffusionConfig fields: {', '.join(sorted(unknown))}")
        return cls(**d)
