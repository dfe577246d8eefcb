"""The contrastive morphology encoder: how alike two objects' shapes are, learnt without labels.

As the core paper's contrastive morphology bagging (after SimCLR and Dengxiong et al.'s contrastive
point-cloud comparison): each object cloud is augmented twice (resized, flipped, turned about the
table normal, jittered), a point encoder f gives representations h, a projection MLP g maps them
to z, and the NT-Xent loss pulls the two views of one object together and pushes the other objects
in the batch away.  The representation h, normalised, is what objects are compared by; cosine
similarity of two such embeddings is their morphological similarity.

Clouds are in their object's frame (origin at the object's centre on the table, z up): centring on
the centroid removes where the frame's origin sits, not the object's size, which is part of its shape.
The turn about z is an augmentation because an object's frame is defined only up to that turn.
"""

from __future__ import annotations

import json
import os
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from safetensors.torch import load_file, save_file
from torch import nn

from egoshot.errors import UserError
from egoshot.io import atomic_folder
from egoshot.policies.encoders import DP3Encoder, sample_points

CONFIG_FILE, WEIGHTS_FILE = "config.json", "model.safetensors"


@dataclass(frozen=True)
class MorphologyConfig:
    n_points: int = 256  # points per cloud the encoder sees
    embed_dim: int = 128  # h: the representation objects are compared by
    projection_dim: int = 64  # z: where the contrastive loss is computed
    temperature: float = 0.1  # tau of NT-Xent
    resize: tuple[float, float] = (0.8, 1.25)  # per-axis scale of an augmented view
    jitter: float = 0.002  # m: per-point noise of an augmented view
    steps: int = 600
    batch_size: int = 32  # objects per batch (2 views each)
    lr: float = 1e-3
    seed: int = 0

    @classmethod
    def from_dict(cls, d: dict) -> MorphologyConfig:
        return cls(**{**d, "resize": tuple(d["resize"])})


class MorphologyEncoder(nn.Module):
    def __init__(self, config: MorphologyConfig = MorphologyConfig()):
        super().__init__()
        self.config = config
        self.f = DP3Encoder(config.embed_dim)  # the representation
        self.g = nn.Sequential(nn.Linear(config.embed_dim, config.embed_dim), nn.ReLU(),
                               nn.Linear(config.embed_dim, config.projection_dim))  # the projection head

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        """(B, N, 3) in metres -> h (B, embed_dim), of the cloud centred on its centroid."""
        centred = points - points.mean(dim=-2, keepdim=True)
        return self.f(centred / 0.1)  # decimetres: object sizes near 1, as the encoder's inputs expect

    @torch.no_grad()
    def embed(self, clouds: list[np.ndarray] | np.ndarray) -> torch.Tensor:
        """Unit embeddings (B, embed_dim) of clouds (each (P, 3), any P), farthest-point sampled."""
        if isinstance(clouds, np.ndarray) and clouds.ndim == 2:
            clouds = [clouds]
        pts = torch.from_numpy(np.stack([sample_points(c, self.config.n_points) for c in clouds]))
        was = self.training
        self.eval()
        try:
            return F.normalize(self(pts), dim=-1)
        finally:
            self.train(was)

    def save(self, path: str | os.PathLike, overwrite: bool = False) -> None:
        with atomic_folder(path, force=overwrite) as tmp:
            (tmp / CONFIG_FILE).write_text(json.dumps(asdict(self.config), indent=2))
            save_file({k: v.detach().contiguous() for k, v in self.state_dict().items()}, tmp / WEIGHTS_FILE)

    @classmethod
    def load(cls, path: str | os.PathLike) -> MorphologyEncoder:
        path = Path(path)
        try:
            encoder = cls(MorphologyConfig.from_dict(json.loads((path / CONFIG_FILE).read_text())))
            encoder.load_state_dict(load_file(path / WEIGHTS_FILE))
        except Exception as e:  # missing, truncated or foreign files: many kinds of error
            raise UserError(f"{path} is not a readable morphology encoder ({type(e).__name__}: {e})") from None
        return encoder.eval()


def augment(points: torch.Tensor, config: MorphologyConfig, generator: torch.Generator) -> torch.Tensor:
    """A random view of each cloud (B, N, 3): resized per axis, maybe mirrored across x or y, turned
    about z, jittered."""
    b = points.shape[0]
    u = lambda *shape: torch.rand(*shape, generator=generator)  # noqa: E731
    lo, hi = config.resize
    scale = lo + (hi - lo) * u(b, 1, 3)
    flip = torch.where(u(b, 1, 3) < 0.5, -1.0, 1.0)
    flip[..., 2] = 1.0  # the table stays below
    angle = 2 * np.pi * u(b)
    c, s, zero, one = torch.cos(angle), torch.sin(angle), torch.zeros(b), torch.ones(b)
    R = torch.stack([c, -s, zero, s, c, zero, zero, zero, one], dim=-1).reshape(b, 3, 3)
    out = (points * scale * flip) @ R.transpose(1, 2)
    return out + config.jitter * torch.randn(out.shape, generator=generator)


def nt_xent(z1: torch.Tensor, z2: torch.Tensor, temperature: float) -> torch.Tensor:
    """The normalised temperature-scaled cross entropy (SimCLR's eq. 1; the core paper's eq. 2),
    averaged over the 2N views: each view's positive is the other view of its object."""
    z = F.normalize(torch.cat([z1, z2]), dim=-1)
    n = len(z1)
    sim = z @ z.T / temperature
    sim = sim.masked_fill(torch.eye(2 * n, dtype=torch.bool), float("-inf"))  # k != i
    positive = torch.cat([torch.arange(n, 2 * n), torch.arange(n)])
    return F.cross_entropy(sim, positive)


def train_morphology(clouds: list[np.ndarray], config: MorphologyConfig = MorphologyConfig(),
                     progress: bool = False) -> tuple[MorphologyEncoder, list[float]]:
    """Train the encoder on object clouds (each (P, 3) in its object's frame); returns it and its loss
    per step.  Each step draws distinct objects (a repeated one would be its own negative)."""
    from tqdm import tqdm

    if len(clouds) < 2:
        raise UserError("the morphology encoder needs at least two object clouds to contrast")
    generator = torch.Generator().manual_seed(config.seed)
    torch.manual_seed(config.seed)
    encoder = MorphologyEncoder(config)
    pool = torch.from_numpy(np.stack([sample_points(c, 2 * config.n_points) for c in clouds]))
    optimizer = torch.optim.Adam(encoder.parameters(), lr=config.lr)
    losses = []
    for _ in tqdm(range(config.steps), desc="morphology", unit="step", disable=not progress, leave=False):
        pick = torch.randperm(len(pool), generator=generator)[:config.batch_size]
        views = []
        for _view in range(2):
            sub = torch.stack([torch.randperm(pool.shape[1], generator=generator)[:config.n_points]
                               for _ in pick])
            views.append(augment(pool[pick[:, None], sub], config, generator))
        loss = nt_xent(encoder.g(encoder(views[0])), encoder.g(encoder(views[1])), config.temperature)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        losses.append(loss.item())
    return encoder.eval(), losses
