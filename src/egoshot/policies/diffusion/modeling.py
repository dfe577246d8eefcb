"""The diffusion policy: observation encoders, a conditional U-Net denoiser and in-model normalisers."""

from __future__ import annotations

import json
import os
from pathlib import Path

import torch
import torch.nn.functional as F
from diffusers import DDIMScheduler, DDPMScheduler
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file
from torch import nn

from egoshot.errors import UserError
from egoshot.io import atomic_folder
from egoshot.policies.diffusion.configuration import DiffusionConfig
from egoshot.policies.encoders import StateEncoder, make_point_encoder
from egoshot.policies.normalizer import RangeNormalizer
from egoshot.policies.unet import ConditionalUnet1D

CONFIG_FILE, WEIGHTS_FILE = "config.json", "model.safetensors"


class DiffusionPolicy(nn.Module):
    """Action sequences (B, horizon, action_dim) from n_obs_steps of object-frame point clouds
    (B, To, N, 3) and states (B, To, state_dim).  The normalisers are buffers, so a saved policy
    takes and returns raw SI quantities."""

    def __init__(self, config: DiffusionConfig | None = None):
        super().__init__()
        self.config = c = config or DiffusionConfig()
        self.point_normalizer = RangeNormalizer(3)  # one for all coordinates of all points
        self.state_normalizer = RangeNormalizer(c.state_dim)
        self.action_normalizer = RangeNormalizer(c.action_dim)
        self.point_encoder = make_point_encoder(c.encoder, c.feature_dim)
        self.state_encoder = StateEncoder(c.state_dim, c.feature_dim)
        features_per_step = c.feature_dim * (2 if self.point_encoder is not None else 1)
        self.unet = ConditionalUnet1D(c.action_dim, c.n_obs_steps * features_per_step, c.step_embed_dim,
                                      c.down_dims, c.kernel_size, c.n_groups)
        # Plain attributes, not modules: the schedules are fixed by the config, not learned.
        self.noise_scheduler = DDPMScheduler(
            num_train_timesteps=c.num_train_timesteps, beta_schedule=c.beta_schedule,
            prediction_type=c.prediction_type, clip_sample=c.clip_sample)
        self.inference_scheduler = DDIMScheduler.from_config(self.noise_scheduler.config)

    @torch.no_grad()
    def fit_normalizers(self, points: torch.Tensor, states: torch.Tensor, actions: torch.Tensor) -> None:
        """Fit the normalisers to training data: points (..., 3), states (..., state_dim), actions (..., action_dim)."""
        self.point_normalizer.fit(points)
        self.state_normalizer.fit(states)
        self.action_normalizer.fit(actions)

    def encode_observation(self, points: torch.Tensor, state: torch.Tensor,
                           cloud_index: torch.Tensor | None = None) -> torch.Tensor:
        """(B, To, N, 3), (B, To, state_dim) -> the U-Net's global condition (B, To * features).

        With ``cloud_index`` (B, To), ``points`` (U, N, 3) are the distinct clouds and each observation
        step names its own: each cloud is encoded once (training batches share few clouds)."""
        features = [self.state_encoder(self.state_normalizer.normalize(state))]
        if self.point_encoder is not None:
            if cloud_index is None:
                b, to, n, _ = points.shape
                cloud = self.point_normalizer.normalize(points).reshape(b * to, n, 3)
                features.insert(0, self.point_encoder(cloud).reshape(b, to, -1))
            else:
                features.insert(0, self.point_encoder(self.point_normalizer.normalize(points))[cloud_index])
        return torch.cat(features, dim=-1).flatten(1)

    def compute_loss(self, batch: dict[str, torch.Tensor], generator: torch.Generator | None = None) -> torch.Tensor:
        """DDPM training loss: MSE of the denoiser's prediction on a randomly noised action sequence."""
        cond = self.encode_observation(batch["points"], batch["state"], batch.get("cloud_index"))
        actions = self.action_normalizer.normalize(batch["action"])
        noise = torch.randn(actions.shape, generator=generator, device=actions.device, dtype=actions.dtype)
        t = torch.randint(0, self.config.num_train_timesteps, (actions.shape[0],), generator=generator,
                          device=actions.device)
        prediction = self.unet(self.noise_scheduler.add_noise(actions, noise, t), t, cond)
        return F.mse_loss(prediction, noise if self.config.prediction_type == "epsilon" else actions)

    @torch.no_grad()
    def predict_action(self, points: torch.Tensor, state: torch.Tensor, generator: torch.Generator | None = None,
                       noise: torch.Tensor | None = None) -> torch.Tensor:
        """(B, horizon, action_dim) raw actions by DDIM from ``noise`` (default: drawn with ``generator``)."""
        c, p = self.config, next(self.parameters())
        if noise is None:
            noise = torch.randn((state.shape[0], c.horizon, c.action_dim), generator=generator,
                                device=p.device, dtype=p.dtype)
        was_training = self.training
        try:
            return self.eval().sample(points, state, noise)
        finally:
            self.train(was_training)  # a mid-training evaluation leaves training mode as it was

    def sample(self, points: torch.Tensor, state: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        """Denoise ``noise`` (B, horizon, action_dim) by deterministic DDIM (eta = 0) into raw actions."""
        cond = self.encode_observation(points, state)  # once: the observation is the same at every step
        scheduler, x = self.inference_scheduler, noise
        scheduler.set_timesteps(self.config.num_inference_steps)
        for t in scheduler.timesteps:
            x = scheduler.step(self.unet(x, t, cond), t, x).prev_sample
        return self.action_normalizer.unnormalize(x)

    def save(self, path: str | os.PathLike, overwrite: bool = False) -> None:
        """Write ``config.json`` and ``model.safetensors`` into the folder ``path``, atomically."""
        if Path(path).exists() and not overwrite:
            raise FileExistsError(f"{path} already exists: pass overwrite=True to replace it")
        with atomic_folder(path, force=overwrite) as tmp:
            (tmp / CONFIG_FILE).write_text(json.dumps(self.config.to_dict(), indent=2))
            save_file({k: v.detach().contiguous().cpu() for k, v in self.state_dict().items()}, tmp / WEIGHTS_FILE)

    @classmethod
    def load(cls, path: str | os.PathLike) -> DiffusionPolicy:
        """A policy saved by ``save``; a missing or corrupt file raises UserError."""
        path = Path(path)
        for name in (CONFIG_FILE, WEIGHTS_FILE):
            if not (path / name).is_file():
                raise UserError(f"{path} is not a saved policy: {name} is missing")
        try:
            config = DiffusionConfig.from_dict(json.loads((path / CONFIG_FILE).read_text()))
        except (ValueError, TypeError) as e:  # bad JSON, unknown or invalid fields
            raise UserError(f"{path / CONFIG_FILE} is corrupt: {e}") from None
        policy = cls(config)
        try:
            policy.load_state_dict(load_file(path / WEIGHTS_FILE))
        except (SafetensorError, RuntimeError, OSError) as e:  # unreadable file, or weights not of this config
            raise UserError(f"{path / WEIGHTS_FILE} is corrupt or does not match {CONFIG_FILE}: {e}") from None
        return policy
