"""The classical baseline: feedback control toward the demo's keyposes, no learning.

It stands where a policy stands (``predict_action`` from the state in the reference frame), so the
coarse executor drives it with the same perception, keyframe supervision and safety limits as the
learnt policies.  In each phase it goes to the phase's keypose -- the gripper's pose at the event
that ends it -- first above it (``APPROACH`` higher, so that it comes down onto the object instead of
sweeping through it), then onto it, proportionally, at the robot's pace, and asks for the event;
after the last event it rises by ``APPROACH`` and stays.
"""

from __future__ import annotations

import numpy as np
import torch

from egoshot import geometry as geo

APPROACH = 0.08  # m above a keypose to come down from
ABOVE = 0.01  # m: lateral gap under which the gripper is over the keypose and may come down
GAIN = 2.0  # 1/s
SPEED, ANGULAR_SPEED = 0.2, 1.0  # m/s, rad/s: the robot's pace (as proliferation retimes demos)


class KeyposePolicy:
    def __init__(self, bundle, horizon: int = 16, n_action_steps: int = 8):
        from types import SimpleNamespace

        self.keyposes, self.dt = bundle.keyposes, bundle.coarse_dt
        self.n_events = len(bundle.keyposes)
        self.config = SimpleNamespace(horizon=horizon, n_action_steps=n_action_steps, n_obs_steps=2,
                                      n_points=bundle.policy.config.n_points, encoder="none")

    def _goal(self, T: np.ndarray, phase: int) -> np.ndarray:
        if phase >= self.n_events:  # done: above the last event's pose (the same frame: the last phase's)
            return self.keyposes[-1] + _lift(APPROACH)
        key = self.keyposes[phase]
        if np.linalg.norm(key[:2, 3] - T[:2, 3]) > ABOVE:  # not over it yet: above it first
            return key + _lift(APPROACH)
        return key

    @torch.no_grad()
    def predict_action(self, points: torch.Tensor, state: torch.Tensor, generator=None) -> torch.Tensor:
        s = state[0, -1].numpy().astype(float)
        T = geo.make_T(geo.matrix_from_rot6d(s[3:9]), s[:3])
        closed, phase = bool(s[9] > 0.5), int(round(s[10] * max(1, self.n_events)))
        out = np.zeros((self.config.horizon, 7), np.float32)
        for k in range(self.config.horizon):
            goal = self._goal(T, phase)
            v = geo.clip_norm(GAIN * (goal[:3, 3] - T[:3, 3]), SPEED)
            w = geo.clip_norm(GAIN * geo.matrix_to_axis_angle(goal[:3, :3] @ T[:3, :3].T), ANGULAR_SPEED)
            out[k, :6] = np.concatenate([v, w])
            out[k, 6] = float(not closed) if phase < self.n_events else float(closed)  # ask for the event
            T = geo.integrate_twist(T, v, w, self.dt)
        return torch.from_numpy(out)[None]


def _lift(dz: float) -> np.ndarray:
    """Added to a pose: the same pose ``dz`` higher."""
    out = np.zeros((4, 4))
    out[2, 3] = dz
    return out
