"""The behaviour-cloning baseline: the diffusion policy's observation encoders and normalisers, but an
MLP that regresses the action chunk directly (mean squared error) instead of denoising it.

It is a ``DiffusionPolicy`` with the denoiser swapped for the MLP, so it trains with the same
``train`` loop on the same windows, saves and loads the same way, and predicts in one forward pass.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from egoshot.policies.diffusion.configuration import DiffusionConfig
from egoshot.policies.diffusion.modeling import DiffusionPolicy

HIDDEN = 256


class BCPolicy(DiffusionPolicy):
    def __init__(self, config: DiffusionConfig | None = None):
        super().__init__(config)
        c = self.config
        del self.unet
        features = c.feature_dim * (2 if self.point_encoder is not None else 1) * c.n_obs_steps
        self.head = nn.Sequential(nn.Linear(features, HIDDEN), nn.Mish(), nn.Linear(HIDDEN, HIDDEN), nn.Mish(),
                                  nn.Linear(HIDDEN, c.horizon * c.action_dim))

    def _forward(self, points, state, cloud_index=None) -> torch.Tensor:
        c = self.config
        return self.head(self.encode_observation(points, state, cloud_index)).reshape(-1, c.horizon, c.action_dim)

    def compute_loss(self, batch: dict[str, torch.Tensor], generator: torch.Generator | None = None) -> torch.Tensor:
        prediction = self._forward(batch["points"], batch["state"], batch.get("cloud_index"))
        return F.mse_loss(prediction, self.action_normalizer.normalize(batch["action"]))

    @torch.no_grad()
    def predict_action(self, points: torch.Tensor, state: torch.Tensor, generator: torch.Generator | None = None,
                       noise: torch.Tensor | None = None) -> torch.Tensor:
        was_training = self.training
        try:
            return self.action_normalizer.unnormalize(self.eval()._forward(points, state))
        finally:
            self.train(was_training)
