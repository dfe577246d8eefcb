"""Contrastive morphology bagging: M diffusion policies' coarse actions mixed by how alike the observed
object is to each policy's objects (the core paper's section 4.2 and appendix "Ensemble Weight").

Each member has a stored morphology prototype: the unit embedding of the objects it learnt from.
At every coarse step the observed object is embedded and the weights are the softmax of its cosine
similarities to the prototypes, over the encoder's contrastive temperature (the scale at which the
encoder was trained to tell objects apart; at temperature 1 cosines in [-1, 1] would give near-equal
weights).  The members' linear velocities, directional vectors, are added weighted (the
parallelogram rule); the rotation and the gripper command come from the highest-weighted member.
All members predict in one batched call (``PolicyBatch``).
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from egoshot.ensemble.morphology import MorphologyEncoder
from egoshot.policies.batched import PolicyBatch
from egoshot.policies.diffusion.modeling import DiffusionPolicy


def bagging_weights(observed: torch.Tensor, prototypes: torch.Tensor, temperature: float) -> torch.Tensor:
    """(M,) softmax of the cosine similarities of ``observed`` (D,) to each of ``prototypes`` (M, D)."""
    return torch.softmax(F.cosine_similarity(prototypes, observed[None], dim=-1) / temperature, dim=0)


def compose(actions: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """One action sequence (H, 7) from the members' (M, H, 7): linear velocity the weighted vector sum,
    angular velocity and gripper the highest-weighted member's."""
    out = actions[int(torch.argmax(weights))].clone()
    out[..., :3] = torch.einsum("m,mhd->hd", weights.to(actions.dtype), actions[..., :3])
    return out


class Ensemble:
    """Members and their prototypes behind a single policy's ``predict_action`` (batch 1), so the
    executor drives it as it drives one policy; ``last_weights`` keeps the latest step's weights."""

    def __init__(self, policies: list[DiffusionPolicy], prototypes: torch.Tensor, encoder: MorphologyEncoder,
                 names: list[str] | None = None):
        if len(policies) != len(prototypes):
            raise ValueError(f"{len(policies)} policies but {len(prototypes)} prototypes")
        self.batch = PolicyBatch(policies)
        self.config = self.batch.config
        self.prototypes = F.normalize(torch.as_tensor(prototypes, dtype=torch.float32), dim=-1)
        self.encoder = encoder
        self.names = names or [f"policy_{i}" for i in range(len(policies))]
        self.last_weights: torch.Tensor | None = None

    def weights(self, cloud: np.ndarray | torch.Tensor) -> torch.Tensor:
        observed = self.encoder.embed(np.asarray(cloud, dtype=np.float32))[0]
        return bagging_weights(observed, self.prototypes, self.encoder.config.temperature)

    @torch.no_grad()
    def predict_action(self, points: torch.Tensor, state: torch.Tensor,
                       generator: torch.Generator | None = None) -> torch.Tensor:
        """(1, H, 7): the composed actions; the weights come from the latest observed cloud."""
        if points.shape[0] != 1:
            raise ValueError("the ensemble predicts for one robot at a time (batch 1)")
        self.last_weights = self.weights(points[0, -1])
        actions = self.batch.predict_action(points, state, generator=generator)[:, 0]  # (M, H, 7)
        return compose(actions, self.last_weights)[None]
