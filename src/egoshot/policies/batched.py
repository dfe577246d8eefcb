"""Many policies of one architecture evaluated in one call: their weights stacked, the network vmapped.

Each op then runs once for all M members (e.g. seeds of one ablation) instead of M times.  On a
2-core CPU at batch 1 this gains little over a loop (4 members: ~7-25 % less time), since vmap adds
~20-40 us to every op; the gain grows with cheaper per-op dispatch (GPU) or larger batches.
"""

from __future__ import annotations

import copy

import torch
from torch import nn
from torch.func import functional_call, stack_module_state

from egoshot.policies.diffusion.modeling import DiffusionPolicy

# Config fields the shared DDIM loop needs to be the same for every member.
SCHEDULE_FIELDS = ("num_train_timesteps", "beta_schedule", "prediction_type", "clip_sample", "num_inference_steps")


class _Method(nn.Module):
    """Calls ``module.<name>`` as forward: torch.func.functional_call can only call forward."""

    def __init__(self, module: nn.Module, name: str):
        super().__init__()
        self.inner, self.name = module, name

    def forward(self, *args):
        return getattr(self.inner, self.name)(*args)


class PolicyBatch:
    """M DiffusionPolicy members of the same architecture, predicting in one batched call.

    A snapshot: the members' weights (normalisers included) are copied when it is built.
    """

    def __init__(self, policies: list[DiffusionPolicy]):
        if not policies:
            raise ValueError("a PolicyBatch needs at least one policy")
        first = policies[0]
        shapes = {k: v.shape for k, v in first.state_dict().items()}
        for i, p in enumerate(policies[1:], 1):
            if {k: v.shape for k, v in p.state_dict().items()} != shapes:
                raise ValueError(f"policy {i} has a different architecture from policy 0")
            if any(getattr(p.config, f) != getattr(first.config, f) for f in SCHEDULE_FIELDS):
                raise ValueError(f"policy {i} has a different diffusion schedule from policy 0")
        params, buffers = stack_module_state(policies)
        self.state = {f"inner.{k}": v.detach() for k, v in {**params, **buffers}.items()}
        # Structure only (the tensors come from self.state): DiffusionPolicy.sample, the members' code.
        self._sample = _Method(copy.deepcopy(first).eval().to("meta"), "sample")
        self.config, self.size = first.config, len(policies)

    @torch.no_grad()
    def predict_action(self, points: torch.Tensor, state: torch.Tensor, generator: torch.Generator | None = None,
                       noise: torch.Tensor | None = None) -> torch.Tensor:
        """(M, B, horizon, action_dim) raw actions.  ``points`` (M, B, To, N, 3) or (B, To, N, 3), shared by
        all members; ``state`` likewise; ``noise`` (M, B, horizon, action_dim), default drawn with ``generator``.

        One vmap around the whole DDIM loop: the members step through the same schedule together, and
        the weights are swapped in once per call rather than once per step (~1 ms a step on CPU).
        """
        m, c = self.size, self.config
        points, state = points.expand(m, *points.shape[-4:]), state.expand(m, *state.shape[-3:])
        if noise is None:
            noise = torch.randn((m, state.shape[1], c.horizon, c.action_dim), generator=generator,
                                device=state.device, dtype=state.dtype)

        def member(weights, *args):
            return functional_call(self._sample, weights, args, tie_weights=False)  # no tied weights to untie

        return torch.vmap(member)(self.state, points, state, noise)
