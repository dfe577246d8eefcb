"""A 1-D temporal U-Net that predicts the noise on an action sequence, FiLM-conditioned on the
diffusion step and the observation (Chi et al., "Diffusion Policy", 2023)."""

from __future__ import annotations

import itertools
import math

import torch
import torch.nn.functional as F
from torch import nn


class SinusoidalStepEmbedding(nn.Module):
    """Transformer-style sin/cos features of the diffusion step, so nearby steps embed nearby."""

    def __init__(self, dim: int):
        super().__init__()
        half = dim // 2
        self.register_buffer("freqs", torch.exp(-math.log(10000.0) * torch.arange(half) / (half - 1)),
                             persistent=False)

    def forward(self, timestep: torch.Tensor) -> torch.Tensor:
        angles = timestep.float()[:, None] * self.freqs[None]
        return torch.cat([angles.sin(), angles.cos()], dim=-1)


class MatmulConv1d(nn.Conv1d):
    """nn.Conv1d (same parameters) computed as one matmul over the unfolded windows.

    At these sizes (T <= 16, batch 1, CPU) PyTorch's im2col and oneDNN convolutions are 2-4x slower
    than a plain matmul, and under torch.vmap with stacked weights this becomes one batched matmul.
    """

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        pad, (k,), (stride,) = self.padding[0], self.kernel_size, self.stride
        windows = (F.pad(x, (pad, pad)) if pad else x).unfold(-1, k, stride)  # (B, C_in, T_out, k)
        cols = windows.transpose(-3, -2).flatten(-2)  # (B, T_out, C_in * k), weight's (C_in, k) order
        return F.linear(cols, self.weight.flatten(-2), self.bias).transpose(-1, -2)


def conv_block(in_ch: int, out_ch: int, kernel_size: int, n_groups: int) -> nn.Sequential:
    """Conv1d -> GroupNorm -> Mish, length preserving."""
    return nn.Sequential(MatmulConv1d(in_ch, out_ch, kernel_size, padding=kernel_size // 2),
                         nn.GroupNorm(n_groups, out_ch), nn.Mish())


class ConditionalResidualBlock1D(nn.Module):
    """Two conv blocks; between them the condition sets a per-channel scale and bias (FiLM)."""

    def __init__(self, in_ch: int, out_ch: int, cond_dim: int, kernel_size: int, n_groups: int):
        super().__init__()
        self.conv1 = conv_block(in_ch, out_ch, kernel_size, n_groups)
        self.conv2 = conv_block(out_ch, out_ch, kernel_size, n_groups)
        self.film = nn.Linear(cond_dim, 2 * out_ch)  # applied to Mish(cond), which the U-Net computes once
        self.residual = MatmulConv1d(in_ch, out_ch, 1) if in_ch != out_ch else nn.Identity()

    def forward(self, x: torch.Tensor, mish_cond: torch.Tensor) -> torch.Tensor:
        scale, bias = self.film(mish_cond)[..., None].chunk(2, dim=-2)
        return self.conv2(torch.addcmul(bias, scale, self.conv1(x))) + self.residual(x)


class ConditionalUnet1D(nn.Module):
    """(B, T, input_dim) noisy sequence, diffusion step, (B, global_cond_dim) -> (B, T, input_dim).

    Each level of ``down_dims`` but the last halves T, so T must be divisible by 2**(len(down_dims) - 1).
    """

    def __init__(self, input_dim: int, global_cond_dim: int, step_embed_dim: int = 64,
                 down_dims: tuple[int, ...] = (64, 128, 256), kernel_size: int = 5, n_groups: int = 8):
        super().__init__()
        self.step_encoder = nn.Sequential(
            SinusoidalStepEmbedding(step_embed_dim), nn.Linear(step_embed_dim, 4 * step_embed_dim),
            nn.Mish(), nn.Linear(4 * step_embed_dim, step_embed_dim))
        cond_dim = step_embed_dim + global_cond_dim

        def block(i: int, o: int) -> ConditionalResidualBlock1D:
            return ConditionalResidualBlock1D(i, o, cond_dim, kernel_size, n_groups)

        widths = [input_dim, *down_dims]
        levels = list(itertools.pairwise(widths))
        self.down = nn.ModuleList(
            nn.ModuleList([block(i, o), block(o, o),
                           MatmulConv1d(o, o, 3, stride=2, padding=1) if k < len(levels) - 1 else nn.Identity()])
            for k, (i, o) in enumerate(levels))
        self.mid = nn.ModuleList([block(down_dims[-1], down_dims[-1]), block(down_dims[-1], down_dims[-1])])
        # Up path: each level takes its skip connection (hence 2 * o in) and doubles T back.
        self.up = nn.ModuleList(
            nn.ModuleList([block(2 * o, i), block(i, i), nn.ConvTranspose1d(i, i, 4, stride=2, padding=1)])
            for i, o in reversed(levels[1:]))
        self.final = nn.Sequential(conv_block(down_dims[0], down_dims[0], kernel_size, n_groups),
                                   MatmulConv1d(down_dims[0], input_dim, 1))

    def forward(self, sample: torch.Tensor, timestep: torch.Tensor | int,
                global_cond: torch.Tensor) -> torch.Tensor:
        timestep = torch.as_tensor(timestep, device=sample.device).expand(sample.shape[0])
        # Every block's FiLM projection starts with Mish(cond): computed once here.
        cond = F.mish(torch.cat([self.step_encoder(timestep), global_cond], dim=-1))
        x = sample.transpose(1, 2)  # convolve over time: (B, channels, T)
        skips = []
        for res1, res2, downsample in self.down:
            x = res2(res1(x, cond), cond)
            skips.append(x)
            x = downsample(x)
        for res in self.mid:
            x = res(x, cond)
        for res1, res2, upsample in self.up:
            x = upsample(res2(res1(torch.cat([x, skips.pop()], dim=1), cond), cond))
        return self.final(x).transpose(1, 2)
