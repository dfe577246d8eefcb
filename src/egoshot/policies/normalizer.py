"""Min/max normalisation to [-1, 1], the range diffusion samples are clipped to."""

from __future__ import annotations

import torch
from torch import nn

DEGENERATE_SPAN = 1e-6  # a dimension whose data range is narrower than this is treated as constant


class RangeNormalizer(nn.Module):
    """Maps the fitted per-dimension data range [min, max] of a D-dim quantity onto [-1, 1].

    The bounds are buffers, so they are saved with the model.  Before ``fit`` the map is the identity.
    A constant dimension maps to 0 and back to its value, never dividing by its zero range.
    """

    def __init__(self, dim: int):
        super().__init__()
        self.register_buffer("min", -torch.ones(dim))
        self.register_buffer("max", torch.ones(dim))

    @torch.no_grad()
    def fit(self, x: torch.Tensor) -> RangeNormalizer:
        flat = x.reshape(-1, self.min.numel()).to(self.min)
        self.min.copy_(flat.amin(0))
        self.max.copy_(flat.amax(0))
        return self

    def _centre_halfspan_degenerate(self):
        half = (self.max - self.min) / 2
        return (self.max + self.min) / 2, half, half < DEGENERATE_SPAN / 2

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        centre, half, degenerate = self._centre_halfspan_degenerate()
        return torch.where(degenerate, 0.0, (x - centre) / torch.where(degenerate, 1.0, half))

    def unnormalize(self, y: torch.Tensor) -> torch.Tensor:
        centre, half, degenerate = self._centre_halfspan_degenerate()
        return y * torch.where(degenerate, 0.0, half) + centre
