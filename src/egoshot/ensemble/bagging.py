"""Contrastive morphology bagging: M diffusion policies' coarse actions mixed by how alike the observed
object is to each policy's objects (the core paper's section 4.2 and appendix "Ensemble Weight").

Each member has stored morphology prototypes: unit embeddings of the objects it learnt from -- a
pretrained member one, the mean over its many primitive objects; the egocentric member one per demo
object, since it learnt each (a mean of pull-drawer's cabinet and part matched neither: the part
weighed 0.81 to the pick-place member, 0.12 to the policy trained on it, and the pick-place member
then drove the part's phases).  At every coarse step the observed object is embedded and the weights
are the softmax of its cosine similarity to each member's nearest prototype, over the encoder's
contrastive temperature (the scale at which the encoder was trained to tell objects apart; at
temperature 1 cosines in [-1, 1] would give near-equal weights).  The members' linear velocities,
directional vectors, are added weighted (the parallelogram rule); the rotation and the gripper
command come from the highest-weighted member.  All members predict in one batched call (``PolicyBatch``).

The robot state ends with the task's progress (gripper events done / the task's events), whose values
mean different things to a member that learnt one primitive and was not fine-tuned on the task:
pull-drawer's grab of the part, at 0.5, is a pick-place primitive's carry (its two events), a state in
which that member never had its gripper open.  A ``primitive`` member sees the progress of the
primitive the current phase is: 0 before its grasp, 0.5 holding, 1 after letting go.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from egoshot.ensemble.morphology import MorphologyEncoder
from egoshot.policies.batched import PolicyBatch
from egoshot.policies.diffusion.modeling import DiffusionPolicy


def bagging_weights(observed: torch.Tensor, prototypes: torch.Tensor, temperature: float,
                    owners: torch.Tensor | None = None) -> torch.Tensor:
    """(M,) softmax over the M members of the cosine similarity of ``observed`` (D,) to each member's
    nearest prototype; ``prototypes`` (P, D), ``owners`` (P,) the member of each (default: one each)."""
    cos = F.cosine_similarity(prototypes, observed[None], dim=-1)
    if owners is not None:
        cos = torch.full((int(owners.max()) + 1,), -1.0).scatter_reduce(0, owners, cos, "amax")
    return torch.softmax(cos / temperature, dim=0)


def primitive_progress(state: torch.Tensor) -> torch.Tensor:
    """``state`` (..., D) with its progress (the last entry) as a two-event primitive's: 0 before the
    grasp (gripper open, events left), 0.5 holding (the gripper command, second last, closed), 1 once
    every event is done."""
    closed, progress = state[..., -2] > 0.5, state[..., -1]
    out = state.clone()
    out[..., -1] = torch.where(progress >= 1.0, 1.0, torch.where(closed, 0.5, 0.0))
    return out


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
                 names: list[str] | None = None, owners: list[int] | None = None,
                 primitive: list[bool] | None = None):
        owners = list(range(len(prototypes))) if owners is None else list(owners)
        if len(owners) != len(prototypes) or sorted(set(owners)) != list(range(len(policies))):
            raise ValueError(f"{len(policies)} policies but prototypes of members {sorted(set(owners))}")
        self.owners = torch.tensor(owners)
        self.batch = PolicyBatch(policies)
        self.config = self.batch.config
        self.prototypes = F.normalize(torch.as_tensor(prototypes, dtype=torch.float32), dim=-1)
        self.encoder = encoder
        self.names = names or [f"policy_{i}" for i in range(len(policies))]
        self.primitive = torch.tensor(primitive or [False] * len(policies))  # members that learnt primitives
        self.last_weights: torch.Tensor | None = None

    def weights(self, cloud: np.ndarray | torch.Tensor) -> torch.Tensor:
        observed = self.encoder.embed(np.asarray(cloud, dtype=np.float32))[0]
        return bagging_weights(observed, self.prototypes, self.encoder.config.temperature, self.owners)

    @torch.no_grad()
    def predict_action(self, points: torch.Tensor, state: torch.Tensor,
                       generator: torch.Generator | None = None) -> torch.Tensor:
        """(1, H, 7): the composed actions; the weights come from the latest observed cloud."""
        if points.shape[0] != 1:
            raise ValueError("the ensemble predicts for one robot at a time (batch 1)")
        self.last_weights = self.weights(points[0, -1])
        states = state.expand(len(self.primitive), *state.shape).clone()
        states[self.primitive] = primitive_progress(states[self.primitive])
        actions = self.batch.predict_action(points, states, generator=generator)[:, 0]  # (M, H, 7)
        return compose(actions, self.last_weights)[None]
