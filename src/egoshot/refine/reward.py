"""The fine controller's reward and action space (the core paper's appendix "RL Details", section 4.3).

    r_t = -alpha ||p_t - p_target|| + k 1(dtheta_t <= theta_max)
          + beta 1(d_m <= d_c and dtheta_t <= theta_max) - delta 1(dtheta_t > theta_max)

p_t is the end effector's next position, the one the fine step commands (the coarse target moved by
the fine action), p_target the target keypose's position; dtheta_t is the angle between the move to
that next position and the coarse action's direction, d_m its length.  The robot is paid for nearing
the target, for moving along the coarse direction, more for doing so in short steps, and fined for
moving against it.  (Paid at the position the arm reached instead, which follows the command at the
arm's pace, the fine action's effect drowned in the coarse motion's: SAC, 20 000 steps on
pull-drawer, learnt one 4-5 cm offset for every state, and the full system lost its reaches.)
A move (or a coarse direction) shorter than ``STILL`` has no direction: it counts as aligned
(holding still never contradicts the coarse plan).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from egoshot import geometry as geo

SPHERE = 0.05  # m: the fine action's reach around the coarse action
STILL = 1e-4  # m: a motion shorter than this has no direction


@dataclass(frozen=True)
class RewardConfig:
    alpha: float = 10.0  # per metre from the target
    k: float = 0.05  # moving along the coarse direction
    beta: float = 0.05  # ... in a step no longer than d_c
    delta: float = 0.1  # moving against it
    theta_max: float = np.radians(45)
    d_c: float = 0.0125  # m per fine step: the robot's speed limit (0.25 m/s) over one 20 Hz step


def direction_angle(step: np.ndarray, coarse: np.ndarray) -> float:
    """Angle (rad) between a fine step's motion and the coarse direction; 0 if either has none."""
    a, b = np.linalg.norm(step), np.linalg.norm(coarse)
    if a < STILL or b < STILL:
        return 0.0
    return float(np.arccos(np.clip(np.dot(step, coarse) / (a * b), -1.0, 1.0)))


def fine_reward(p: np.ndarray, p_target: np.ndarray, step: np.ndarray, coarse: np.ndarray,
                config: RewardConfig = RewardConfig()) -> float:
    """r_t for the end effector at ``p`` after moving by ``step`` while the coarse action pointed along
    ``coarse`` (all in one frame, metres)."""
    aligned = direction_angle(step, coarse) <= config.theta_max
    short = np.linalg.norm(step) <= config.d_c
    return float(-config.alpha * np.linalg.norm(np.asarray(p) - p_target) + config.k * aligned
                 + config.beta * (short and aligned) - config.delta * (not aligned))


def into_sphere(action: np.ndarray, radius: float = SPHERE) -> np.ndarray:
    """A policy's raw action in [-1, 1]^3 as an offset inside the ball of ``radius``: scaled by the
    radius, then pulled back onto the sphere where it pokes out (the cube's corners)."""
    return geo.clip_norm(radius * np.clip(np.asarray(action, dtype=float), -1.0, 1.0), radius)
