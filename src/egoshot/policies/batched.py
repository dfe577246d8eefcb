"""Many policies of one architecture evaluated in one call: their U-Nets fused into one wide network.

The M members' channels sit side by side (member-major), so every convolution is one batched
matmul over its windows, every GroupNorm one GroupNorm with M times the groups, and every FiLM or
step-embedding layer one batched matmul: the denoiser, which runs at every DDIM step, costs about
one member's number of ops instead of M times it.  (torch.vmap over stacked weights does the same
arithmetic but adds tens of microseconds to every op: at batch 1 on a CPU that ate the gain.)  The
observation encoders run once per prediction, member by member.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from egoshot.policies.diffusion.modeling import DiffusionPolicy

# Config fields the shared DDIM loop needs to be the same for every member.
SCHEDULE_FIELDS = ("num_train_timesteps", "beta_schedule", "prediction_type", "clip_sample", "num_inference_steps")


class _Conv:
    """M convolutions of one shape as one op: a batched matmul over the unfolded windows (as
    ``MatmulConv1d``: at these sizes a CPU's grouped convolution is slower), or for transposed ones a
    grouped transposed convolution."""

    def __init__(self, convs: list[nn.Module]):
        c = convs[0]
        self.m, self.transpose = len(convs), isinstance(c, nn.ConvTranspose1d)
        w = torch.stack([m.weight.detach() for m in convs])  # (M, out, in, k); transposed: (M, in, out, k)
        if self.transpose:
            self.weight = w.reshape(-1, *w.shape[2:])
            self.bias = torch.cat([m.bias.detach() for m in convs])
        else:
            self.weight = w.flatten(2).transpose(1, 2).contiguous()  # (M, in * k, out)
            self.bias = torch.stack([m.bias.detach() for m in convs])[:, None]  # (M, 1, out)
        self.k, self.stride, self.padding = c.kernel_size[0], c.stride[0], c.padding[0]

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        if self.transpose:
            return F.conv_transpose1d(x, self.weight, self.bias, self.stride, self.padding, groups=self.m)
        b, mc, _ = x.shape
        x = F.pad(x, (self.padding, self.padding)) if self.padding else x
        windows = x.unfold(-1, self.k, self.stride)  # (B, M * in, T_out, k)
        t_out = windows.shape[2]
        cols = windows.reshape(b, self.m, mc // self.m, t_out, self.k).permute(1, 0, 3, 2, 4)
        out = torch.baddbmm(self.bias, cols.reshape(self.m, b * t_out, -1), self.weight)  # (M, B * T_out, out)
        return out.reshape(self.m, b, t_out, -1).permute(1, 0, 3, 2).reshape(b, -1, t_out)


class _Linear:
    """M linear layers as one batched matmul: (M, B, in) -> (M, B, out)."""

    def __init__(self, layers: list[nn.Linear]):
        self.weight = torch.stack([m.weight.detach().T for m in layers])
        self.bias = torch.stack([m.bias.detach() for m in layers])[:, None]

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        return torch.baddbmm(self.bias, x, self.weight)


class _ConvBlock:
    """Conv -> GroupNorm -> Mish of M members (``conv_block``)."""

    def __init__(self, blocks: list[nn.Sequential]):
        self.conv = _Conv([b[0] for b in blocks])
        gn = blocks[0][1]
        self.groups, self.eps = gn.num_groups * len(blocks), gn.eps
        self.weight = torch.cat([b[1].weight.detach() for b in blocks])
        self.bias = torch.cat([b[1].bias.detach() for b in blocks])

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        return F.mish(F.group_norm(self.conv(x), self.groups, self.weight, self.bias, self.eps))


class _ResBlock:
    def __init__(self, blocks: list[nn.Module]):
        self.conv1 = _ConvBlock([b.conv1 for b in blocks])
        self.conv2 = _ConvBlock([b.conv2 for b in blocks])
        self.film = _Linear([b.film for b in blocks])
        self.residual = None if isinstance(blocks[0].residual, nn.Identity) else _Conv([b.residual for b in blocks])

    def __call__(self, x: torch.Tensor, mish_cond: torch.Tensor) -> torch.Tensor:
        scale, bias = (_wide(v[..., None]) for v in self.film(mish_cond).chunk(2, dim=-1))
        h = self.conv2(torch.addcmul(bias, scale, self.conv1(x)))
        return h + (x if self.residual is None else self.residual(x))


def _wide(x: torch.Tensor) -> torch.Tensor:
    """(M, B, C, T) -> (B, M * C, T): the members' channels side by side."""
    m, b, c, t = x.shape
    return x.transpose(0, 1).reshape(b, m * c, t)


def _narrow(x: torch.Tensor, m: int) -> torch.Tensor:
    """(B, M * C, T) -> (M, B, C, T)."""
    b, mc, t = x.shape
    return x.reshape(b, m, mc // m, t).transpose(0, 1)


def _cat_channels(a: torch.Tensor, b: torch.Tensor, m: int) -> torch.Tensor:
    """Each member's channels of a, then its channels of b (a skip connection), still side by side."""
    return _wide(torch.cat([_narrow(a, m), _narrow(b, m)], dim=2))


class _WideUnet:
    """M ``ConditionalUnet1D`` of one shape as one network."""

    def __init__(self, unets: list[nn.Module]):
        self.m = len(unets)
        self.embed = unets[0].step_encoder[0]  # sinusoidal: no weights
        self.step1 = _Linear([u.step_encoder[1] for u in unets])
        self.step2 = _Linear([u.step_encoder[3] for u in unets])
        self.down = [(_ResBlock([u.down[k][0] for u in unets]), _ResBlock([u.down[k][1] for u in unets]),
                      None if isinstance(unets[0].down[k][2], nn.Identity) else _Conv([u.down[k][2] for u in unets]))
                     for k in range(len(unets[0].down))]
        self.mid = [_ResBlock([u.mid[k] for u in unets]) for k in range(len(unets[0].mid))]
        self.up = [(_ResBlock([u.up[k][0] for u in unets]), _ResBlock([u.up[k][1] for u in unets]),
                    _Conv([u.up[k][2] for u in unets])) for k in range(len(unets[0].up))]
        self.final_block = _ConvBlock([u.final[0] for u in unets])
        self.final_conv = _Conv([u.final[1] for u in unets])

    def __call__(self, sample: torch.Tensor, t: torch.Tensor, global_cond: torch.Tensor) -> torch.Tensor:
        """(M, B, T, A) noisy actions, one step, (M, B, C) conditions -> (M, B, T, A) predictions."""
        m, b = sample.shape[:2]
        step = self.embed(torch.as_tensor(t).reshape(1)).expand(m, b, -1)
        step = self.step2(F.mish(self.step1(step)))
        cond = F.mish(torch.cat([step, global_cond], dim=-1))
        x = _wide(sample.transpose(2, 3))
        skips = []
        for res1, res2, downsample in self.down:
            x = res2(res1(x, cond), cond)
            skips.append(x)
            x = x if downsample is None else downsample(x)
        for res in self.mid:
            x = res(x, cond)
        for res1, res2, upsample in self.up:
            x = upsample(res2(res1(_cat_channels(x, skips.pop(), m), cond), cond))
        return _narrow(self.final_conv(self.final_block(x)), m).transpose(2, 3)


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
        self.members = [p.eval() for p in policies]
        self.unet = _WideUnet([p.unet for p in policies])
        self.config, self.size = first.config, len(policies)

    @torch.no_grad()
    def predict_action(self, points: torch.Tensor, state: torch.Tensor, generator: torch.Generator | None = None,
                       noise: torch.Tensor | None = None) -> torch.Tensor:
        """(M, B, horizon, action_dim) raw actions.  ``points`` (M, B, To, N, 3) or (B, To, N, 3), shared by
        all members; ``state`` likewise; ``noise`` (M, B, horizon, action_dim), default drawn with ``generator``.
        The members step through the same deterministic DDIM schedule together."""
        m, c = self.size, self.config
        points, state = points.expand(m, *points.shape[-4:]), state.expand(m, *state.shape[-3:])
        if noise is None:
            noise = torch.randn((m, state.shape[1], c.horizon, c.action_dim), generator=generator,
                                device=state.device, dtype=state.dtype)
        cond = torch.stack([p.encode_observation(points[i], state[i]) for i, p in enumerate(self.members)])
        scheduler, x = self.members[0].inference_scheduler, noise
        scheduler.set_timesteps(c.num_inference_steps)
        for t in scheduler.timesteps:
            x = scheduler.step(self.unet(x, t, cond), t, x).prev_sample
        return torch.stack([p.action_normalizer.unnormalize(x[i]) for i, p in enumerate(self.members)])
