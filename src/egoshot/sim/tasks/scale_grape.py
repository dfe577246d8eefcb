"""scale-grape: pick a small grape-like object and place it on a kitchen scale.

The scale is a platform on a stiff vertical spring; its reading is the normal force measured by a
touch sensor on the platform, converted to grams.  Variants: a round grape and an oval one.
"""

from __future__ import annotations

import mujoco
import numpy as np

from egoshot import geometry as geo
from egoshot.sim.env import Task, TaskEnv
from egoshot.sim.expert import Waypoint, WaypointExpert, top_down, wrap_grasp_yaw

GRAPE_MASS = 0.006  # kg
GRAPES = {  # variant -> ellipsoid half-axes (m)
    "round-grape": (0.012, 0.012, 0.012),
    "oval-grape": (0.015, 0.012, 0.0095),  # three distinct axes: it rests on its flat side
}
PLATFORM_HALF = (0.06, 0.06, 0.006)
SCALE_BASE_H = 0.02  # half height of the scale housing
GRAVITY = 9.81


class ScaleGrape(Task):
    name = "scale-grape"
    subtasks = ("Pick", "Place")
    variants = tuple(GRAPES)
    objects = ("grape", "scale")
    max_steps = 400
    human_steps = 300
    description = "Pick a small grape and place it on a scale (reading from a touch sensor)."

    def build(self, spec: mujoco.MjSpec, variant: str) -> None:
        size = GRAPES[variant]
        grape = spec.worldbody.add_body(name="grape", pos=[0.5, -0.1, size[2]])
        grape.add_freejoint(name="grape_free")
        geom_type = mujoco.mjtGeom.mjGEOM_SPHERE if len(set(size)) == 1 else mujoco.mjtGeom.mjGEOM_ELLIPSOID
        grape.add_geom(name="grape_geom", type=geom_type, size=list(size), mass=GRAPE_MASS,
                       rgba=[0.45, 0.12, 0.45, 1], friction=[1.2, 0.01, 0.0005], condim=6)  # soft: rolls little
        scale = spec.worldbody.add_body(name="scale", pos=[0.5, 0.15, SCALE_BASE_H])
        scale.add_geom(name="scale_housing", type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.075, 0.075, SCALE_BASE_H],
                       rgba=[0.85, 0.85, 0.88, 1])
        scale.add_geom(type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.02, 0.006, 0.004], pos=[0.075, 0, 0],
                       rgba=[0.1, 0.4, 0.1, 1], contype=0, conaffinity=0)  # display
        platform = scale.add_body(name="scale_platform", pos=[0, 0, SCALE_BASE_H + PLATFORM_HALF[2] + 0.001])
        # A stiff spring: 5 g moves the platform by well under a millimetre.
        platform.add_joint(name="scale_spring", type=mujoco.mjtJoint.mjJNT_SLIDE, axis=[0, 0, 1],
                           range=[-0.003, 0.003], stiffness=3000.0, damping=30.0)
        platform.add_geom(name="scale_plate", type=mujoco.mjtGeom.mjGEOM_BOX, size=list(PLATFORM_HALF),
                          mass=0.05, rgba=[0.7, 0.72, 0.75, 1], friction=[1.0, 0.02, 0.001])
        platform.add_site(name="scale_pad", type=mujoco.mjtGeom.mjGEOM_BOX,
                          size=[PLATFORM_HALF[0], PLATFORM_HALF[1], PLATFORM_HALF[2] + 0.004],
                          rgba=[0, 0, 0, 0])
        spec.add_sensor(name="scale_touch", type=mujoco.mjtSensor.mjSENS_TOUCH,
                        objtype=mujoco.mjtObj.mjOBJ_SITE, objname="scale_pad")

    def reset(self, env: TaskEnv, rng: np.random.Generator) -> None:
        while True:
            grape_xy = rng.uniform([0.40, -0.22], [0.62, 0.0])
            scale_xy = rng.uniform([0.40, 0.08], [0.62, 0.25])
            if np.linalg.norm(grape_xy - scale_xy) > 0.16:
                break
        size = GRAPES[env.variant]
        yaw = rng.uniform(-np.pi, np.pi)
        T = geo.make_T(geo.axis_angle_to_matrix([0, 0, yaw]), [*grape_xy, size[2] + 0.001])
        env.set_free_pose("grape_free", T)
        env.model.body("scale").pos[:2] = scale_xy

    def reading_grams(self, env: TaskEnv) -> float:
        """What the scale shows: touch-sensor normal force over g, in grams."""
        return float(env.data.sensor("scale_touch").data[0]) / GRAVITY * 1000.0

    def subtask_done(self, env: TaskEnv, index: int) -> bool:
        grape_z = env.body_T("grape")[2, 3]
        if index == 0:  # Pick: held between the fingers and lifted clear of the table
            return env.grasped("grape") and grape_z > 0.03
        # Place: resting on the scale, released, and the scale reads its weight
        released = not env.finger_contact("grape")
        return (released and self.reading_grams(env) > 0.5 * GRAPE_MASS * 1000.0
                and env.touching("grape", "scale_platform"))

    def expert(self, env: TaskEnv) -> WaypointExpert:
        T_grape = env.body_T("grape")
        grape = T_grape[:3, 3]
        # Close the fingers across the grape's short horizontal axis: ee x along its long axis.
        long_axis = T_grape[:3, 0]
        yaw = wrap_grasp_yaw(np.arctan2(long_axis[1], long_axis[0])) if env.variant == "oval-grape" else 0.0
        plate = env.body_T("scale_platform")[:3, 3]
        drop_z = plate[2] + PLATFORM_HALF[2] + GRAPES[env.variant][2] + 0.012
        return WaypointExpert([
            Waypoint(top_down(grape + [0, 0, 0.10], yaw), 0.0, speed=0.3, pos_tol=0.01, name="above grape"),
            Waypoint(top_down(grape + [0, 0, -0.002], yaw), 0.0, speed=0.12, name="descend"),
            Waypoint(top_down(grape + [0, 0, -0.002], yaw), 1.0, hold=8, name="close"),
            Waypoint(top_down(grape + [0, 0, 0.12], yaw), 1.0, speed=0.2, pos_tol=0.01, name="lift"),
            Waypoint(top_down([plate[0], plate[1], 0.14], yaw), 1.0, speed=0.25, pos_tol=0.008, name="carry"),
            Waypoint(top_down([plate[0], plate[1], drop_z], yaw), 1.0, speed=0.1, name="lower"),
            Waypoint(top_down([plate[0], plate[1], drop_z], yaw), 0.0, hold=8, name="release"),
            Waypoint(top_down([plate[0], plate[1], 0.15], yaw), 0.0, speed=0.2, pos_tol=0.01, name="retreat"),
        ])


TASK = ScaleGrape
