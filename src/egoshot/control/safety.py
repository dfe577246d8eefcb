"""The last stage before the arm: every end-effector target passes through ``ArmGuard``.

It tracks the target with a proportional law and enforces the limits whatever the policies do: the
target is kept inside the workspace box, linear and angular speeds are capped, a target with a NaN
or infinity stops the arm at once, and a watchdog stops it when no target has arrived for
``WATCHDOG`` control steps (a stalled planner must not leave the arm flying on its last command).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from egoshot import geometry as geo

WATCHDOG = 4  # control steps without a target after which the arm stops


@dataclass(frozen=True)
class Limits:
    workspace: tuple[tuple[float, ...], tuple[float, ...]] = ((0.15, -0.45, 0.005), (0.8, 0.45, 0.6))  # base frame, m
    max_speed: float = 0.25  # m/s: a held object slips out of faster, jerkier moves
    max_angular_speed: float = 1.5  # rad/s
    # 1/s: proportional tracking of the target position.  Its time constant (1/3 s) is two thirds of a
    # coarse step, so the arm is still moving when the next target comes: at 6/s it stopped at every
    # target and set off again at full speed, and a pinched grape crept out of the jaws (scale-grape:
    # 25 -> 35 of 50 placed with the same policy).
    gain: float = 3.0
    rotation_gain: float = 5.0  # 1/s: and of its orientation


class ArmGuard:
    """``command(T_ee, target, gripper)`` each control step of ``step_time`` s -> the arm's action
    (v, w, gripper); ``target`` None means that no target arrived this step."""

    def __init__(self, step_time: float, limits: Limits = Limits()):
        self.step_time, self.limits = step_time, limits
        self.target: np.ndarray | None = None
        self.missed = 0  # control steps since the last target arrived
        self.stopped = ""  # why the arm was last stopped ("" while it moves)

    def command(self, T_ee: np.ndarray, target: np.ndarray | None, gripper: float) -> np.ndarray:
        lim = self.limits
        if target is None:
            self.missed += 1
        else:
            self.missed = 0
            self.target = np.array(target, dtype=float)
        if self.target is None or self.missed > WATCHDOG or not np.all(np.isfinite(self.target)):
            self.stopped = ("no target" if self.target is None else "watchdog" if self.missed > WATCHDOG
                            else "non-finite target")
            if self.stopped == "non-finite target":
                self.target = None  # never resumed: only a fresh, finite target moves the arm again
            return np.array([0.0] * 6 + [float(gripper)])
        self.stopped = ""
        goal = np.clip(self.target[:3, 3], lim.workspace[0], lim.workspace[1])
        v = geo.clip_norm(lim.gain * (goal - T_ee[:3, 3]), lim.max_speed)
        w = geo.clip_norm(lim.rotation_gain * geo.matrix_to_axis_angle(self.target[:3, :3] @ T_ee[:3, :3].T),
                  lim.max_angular_speed)
        return np.concatenate([v, w, [float(gripper)]])
