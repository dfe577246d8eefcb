"""Observation encoders (point cloud, robot state) and the point sampling that feeds them."""

from __future__ import annotations

import itertools

import numpy as np
import torch
from torch import nn

POINT_ENCODERS = ("dp3", "pointnet", "none")


class DP3Encoder(nn.Module):
    """DP3's point encoder (Ze et al., "3D Diffusion Policy", 2024): a LayerNorm'd per-point MLP,
    max-pooled over points; LayerNorm keeps training stable without T-Nets."""

    def __init__(self, out_dim: int = 64):
        super().__init__()
        layers, widths = [], (3, 64, 128, 256)
        for i, o in itertools.pairwise(widths):
            layers += [nn.Linear(i, o), nn.LayerNorm(o), nn.ReLU()]
        self.point_mlp = nn.Sequential(*layers)
        self.projection = nn.Sequential(nn.Linear(256, out_dim), nn.LayerNorm(out_dim))

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        """(B, N, 3) -> (B, out_dim)."""
        return self.projection(self.point_mlp(points).amax(dim=-2))


class PointNetEncoder(nn.Module):
    """A plain PointNet (no normalisation, no T-Nets): the baseline DP3's encoder is compared with."""

    def __init__(self, out_dim: int = 64):
        super().__init__()
        self.point_mlp = nn.Sequential(nn.Linear(3, 64), nn.ReLU(), nn.Linear(64, 128), nn.ReLU(),
                                       nn.Linear(128, 256), nn.ReLU())
        self.projection = nn.Linear(256, out_dim)

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        """(B, N, 3) -> (B, out_dim)."""
        return self.projection(self.point_mlp(points).amax(dim=-2))


class StateEncoder(nn.Sequential):
    """DP3's 64-unit state MLP: (B, state_dim) -> (B, out_dim)."""

    def __init__(self, state_dim: int, out_dim: int = 64):
        super().__init__(nn.Linear(state_dim, 64), nn.ReLU(), nn.Linear(64, out_dim))


def make_point_encoder(kind: str, out_dim: int) -> nn.Module | None:
    """The point encoder named ``kind``; "none" gives None (the state-only ablation)."""
    if kind == "dp3":
        return DP3Encoder(out_dim)
    if kind == "pointnet":
        return PointNetEncoder(out_dim)
    if kind == "none":
        return None
    raise ValueError(f"unknown point encoder {kind!r}: choose one of {', '.join(POINT_ENCODERS)}")


def sample_points(points: np.ndarray, n: int,
                  bounds: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """Exactly ``n`` of ``points`` (N, 3) as float32: non-finite points dropped, cropped to the box
    ``bounds`` = (lo, hi) if given, then farthest point sampling (even coverage, unlike random
    sampling); a cloud with fewer than n points repeats its points in order to fill."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    pts = pts[np.isfinite(pts).all(axis=1)]
    if bounds is not None:
        lo, hi = (np.asarray(b, dtype=np.float64) for b in bounds)
        pts = pts[((pts >= lo) & (pts <= hi)).all(axis=1)]
    if len(pts) == 0:
        raise ValueError("no points to sample from" + (" inside the crop box" if bounds is not None else ""))
    if len(pts) <= n:
        return pts[np.arange(n) % len(pts)].astype(np.float32)
    import open3d as o3d  # lazily: a heavy import that only sampling needs

    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    return np.asarray(cloud.farthest_point_down_sample(n).points, dtype=np.float32)
