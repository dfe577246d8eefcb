"""Scripted experts: a sequence of end-effector waypoints followed with a proportional controller.

Experts act through the same 7-D twist action as learned policies; they read the privileged state
only to place their waypoints.  A waypoint's pose may be a callable of the env, re-evaluated every
step, so it can follow a moving handle or lid.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Union

import numpy as np

from egoshot import geometry as geo

PoseSource = Union[np.ndarray, Callable[["object"], np.ndarray]]


@dataclass
class Waypoint:
    pose: PoseSource  # T_world_ee target, or env -> T_world_ee
    gripper: float  # 0 open .. 1 closed, commanded while moving to this waypoint
    speed: float = 0.25  # m/s cap
    angular_speed: float = 1.5  # rad/s cap
    pos_tol: float = 0.004
    rot_tol: float = 0.05
    hold: int = 0  # control steps to stay once reached (e.g. to let the gripper close)
    timeout: int = 150  # steps before moving on regardless
    name: str = ""


class WaypointExpert:
    """``expert(env) -> action``: drives the ee through the waypoints in order, then holds still."""

    def __init__(self, waypoints: list[Waypoint], gain: float = 6.0, rot_gain: float = 5.0):
        self.waypoints = waypoints
        self.gain, self.rot_gain = gain, rot_gain
        self.index, self.steps_here, self.held = 0, 0, 0

    @property
    def done(self) -> bool:
        return self.index >= len(self.waypoints)

    def __call__(self, env) -> np.ndarray:
        if self.done:
            last = self.waypoints[-1] if self.waypoints else None
            return np.array([0, 0, 0, 0, 0, 0, last.gripper if last else 0.0])
        wp = self.waypoints[self.index]
        target = wp.pose(env) if callable(wp.pose) else wp.pose
        T = env.ee_T()
        dp = target[:3, 3] - T[:3, 3]
        dr = geo.matrix_to_axis_angle(target[:3, :3] @ T[:3, :3].T)
        reached = np.linalg.norm(dp) < wp.pos_tol and np.linalg.norm(dr) < wp.rot_tol
        self.steps_here += 1
        if reached:
            self.held += 1
        if (reached and self.held > wp.hold) or self.steps_here > wp.timeout:
            self.index += 1
            self.steps_here, self.held = 0, 0
        v = geo.clip_norm(self.gain * dp, wp.speed)
        w = geo.clip_norm(self.rot_gain * dr, wp.angular_speed)
        return np.concatenate([v, w, [wp.gripper]])



def top_down(p, yaw: float = 0.0) -> np.ndarray:
    """T_world_ee pointing straight down at p, its x axis at ``yaw`` about world z.

    yaw = 0 is the home orientation (ee x along world +x, fingers opening along world -y). A
    parallel gripper is symmetric, so keep yaw in [-pi/2, pi/2] (see ``wrap_grasp_yaw``).
    """
    x = np.array([np.cos(yaw), np.sin(yaw), 0.0])
    z = np.array([0.0, 0.0, -1.0])
    y = np.cross(z, x)
    return geo.make_T(np.stack([x, y, z], axis=1), p)


def wrap_grasp_yaw(yaw: float) -> float:
    """The equivalent grasp yaw (mod pi) in [-pi/2, pi/2)."""
    return (yaw + np.pi / 2) % np.pi - np.pi / 2


class ScriptedExpert:
    """The task's scripted expert behind the policy interface (``reset(env)``, ``act(obs)``)."""

    name = "scripted-expert"

    def reset(self, env) -> None:
        self.env = env
        self.expert = env.task.expert(env)

    def act(self, obs) -> np.ndarray:
        return self.expert(self.env)
