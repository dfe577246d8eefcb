"""open-drawer: grasp the handle of a small cabinet's hinged door and swing the door open.

Scene: a small, low cabinet built from boxes (a static body on the table) whose front is closed
by a hinged door (the "drawer front").  The door is a 0.5 kg plate on a hinge joint with a
vertical axis at the cabinet's left front edge (seen from the robot), range 0..110 deg, viscous
damping 0.8 N m s/rad, dry friction 0.15 N m (it stays where it is left) and armature 0.01; its
closed stop is the joint range (door-carcass contacts are excluded, the door clears the carcass
by 1 mm).  The handle sits near the door's free edge, just below its top edge, and faces the
robot (-x).  Each reset the cabinet is moved on the table (front face centre at x 0.58..0.66,
y -0.12..0.04) and turned about the vertical by +-20 deg, always facing the robot.

Variants (the interactive object's geometry differs visibly):
  * ``bar-handle``  -- a wide, low cabinet (front 30 cm wide x 20 cm high, 26 cm deep) with a
    horizontal 12 cm bar pull on two 4.5 cm standoffs;
  * ``knob-handle`` -- a narrow, taller cabinet (22 x 26 cm front, 22 cm deep) with a mushroom
    knob (3.6 cm head on a thin stem, 4.3 cm proud of the door).

Observed objects: ``cabinet`` (carcass) and ``cabinet_door`` (door plate with the ``door_handle``
body).  The door's body frame lies on the hinge axis, so its pose gives the opening angle.

Subtask detectors (on the simulation state):
  * Pick  -- both finger pads are in contact with the handle body ``door_handle`` (bar or knob):
    the handle is held between the fingers.
  * Place -- the hinge angle ``door_hinge`` is >= 60 deg AND neither finger touches the handle any
    more (the door was pulled open and let go).

Expert (``_DoorExpert``, a WaypointExpert): a top-down grasp -- the Panda cannot point its hand
horizontally at these heights (joint 6 runs into its limit below z ~ 0.55 m), so the handles sit
2.8 cm under the door's top edge where the palm clears it.  For the bar the fingers close across
the bar along the door normal (pre-opened to 3.6 cm so the back finger fits between bar and
door); for the knob they close across the knob head along the door.  After closing, the "pull"
waypoint drives the gripper as a rigid rotation about the hinge axis (feed-forward twist at
0.6 rad/s) plus a proportional pull toward the handle's current grasp pose, so the gripper stays
locked to the handle and turns with the door along the arc; at 76 deg it opens the fingers and
lifts away.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from egoshot import geometry as geo
from egoshot.sim.env import Task, TaskEnv
from egoshot.sim.expert import Waypoint, WaypointExpert

BOX = mujoco.mjtGeom.mjGEOM_BOX
CYL = mujoco.mjtGeom.mjGEOM_CYLINDER
Q_ALONG_X = [np.sqrt(0.5), 0.0, np.sqrt(0.5), 0.0]  # cylinder axis (local z) along the door normal
Q_ALONG_Y = [np.sqrt(0.5), np.sqrt(0.5), 0.0, 0.0]  # cylinder axis along the door

WALL = 0.012  # carcass wall thickness
DOOR_T = 0.014  # door thickness
DOOR_GAP = 0.004  # clearance between door and table
DOOR_CLEAR = 0.001  # clearance between the closed door and the carcass front
OPEN_ANGLE = np.deg2rad(60.0)  # Place threshold
EXPERT_ANGLE = np.deg2rad(76.0)  # where the expert lets go
PULL_RATE = 0.6  # rad/s, the expert's door opening speed


@dataclass(frozen=True)
class Cabinet:
    width: float  # outer width along the front (y) = door width
    height: float  # outer height (the door's top edge)
    depth: float  # outer depth (x)
    handle: str  # "bar" or "knob"
    handle_inset: float  # handle centre from the door's free edge
    handle_drop: float  # handle centre below the door's top edge


CABINETS = {
    "bar-handle": Cabinet(width=0.30, height=0.20, depth=0.26, handle="bar", handle_inset=0.075, handle_drop=0.028),
    "knob-handle": Cabinet(width=0.22, height=0.26, depth=0.22, handle="knob", handle_inset=0.035,
                           handle_drop=0.028),
}
# Handle geometry (handle frame = door frame shifted to the handle's foot on the door's front face;
# x points into the cabinet, so the handle sticks out along -x).
BAR_RADIUS, BAR_HALF_LEN, BAR_STANDOFF = 0.010, 0.06, 0.045  # standoff: bar axis from the door face
KNOB_HEAD_R, KNOB_HEAD_HALF, KNOB_STEM_R, KNOB_STANDOFF = 0.018, 0.011, 0.007, 0.032  # head centre
TCP_DROP = 0.008  # the fingertips reach this far below the handle's axis
# Top-down grasps, expressed in the door frame (ee z down).  Bar: ee x along the bar, the fingers
# close across it along the door normal.  Knob: ee x along the door normal, the fingers close across
# the knob head along the door.
R_DOOR_EE = {
    "bar": np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]]),
    "knob": np.diag([1.0, -1.0, -1.0]),
}
# Gripper command while approaching / after release: the bar's back finger must fit between the bar
# and the door (3.5 cm), so the fingers open to 2 x 1.8 cm only.
PRESHAPE = {"bar": 0.55, "knob": 0.0}


class OpenDrawer(Task):
    name = "open-drawer"
    subtasks = ("Pick", "Place")
    variants = tuple(CABINETS)
    objects = ("cabinet", "cabinet_door")
    max_steps = 400
    human_steps = 300
    description = "Grasp the handle of a cabinet's hinged door and pull the door open past 60 degrees."

    # -- scene -----------------------------------------------------------------------------------
    def build(self, spec: mujoco.MjSpec, variant: str) -> None:
        c = CABINETS[variant]
        wood = [0.55, 0.38, 0.24, 1]
        cab = spec.worldbody.add_body(name="cabinet", pos=[0.75, 0.0, 0.0])
        hx, hy, hz = c.depth / 2, c.width / 2, c.height / 2
        fr = [0.6, 0.005, 0.0001]
        # Back, sides, top and bottom (the front is the door).
        cab.add_geom(name="cabinet_back", type=BOX, size=[WALL / 2, hy, hz], pos=[hx - WALL / 2, 0, hz],
                     rgba=wood, friction=fr)
        for s, nm in ((1, "left"), (-1, "right")):
            cab.add_geom(name=f"cabinet_{nm}", type=BOX, size=[hx, WALL / 2, hz], pos=[0, s * (hy - WALL / 2), hz],
                         rgba=wood, friction=fr)
        cab.add_geom(name="cabinet_top", type=BOX, size=[hx, hy, WALL / 2], pos=[0, 0, c.height - WALL / 2],
                     rgba=wood, friction=fr)
        cab.add_geom(name="cabinet_bottom", type=BOX, size=[hx, hy, WALL / 2], pos=[0, 0, WALL / 2],
                     rgba=wood, friction=fr)
        cab.add_geom(name="cabinet_shelf", type=BOX, size=[hx - WALL, hy - WALL, WALL / 3], pos=[0, 0, hz],
                     rgba=[0.6, 0.45, 0.3, 1], contype=0, conaffinity=0)

        # Door: body frame on the hinge axis at the cabinet's front-left edge; it spans local -y and
        # opens toward the robot (positive angle = rotation about -z).
        door = cab.add_body(name="cabinet_door", pos=[-hx - DOOR_CLEAR, hy, 0.0])
        door.add_joint(name="door_hinge", type=mujoco.mjtJoint.mjJNT_HINGE, axis=[0, 0, -1], pos=[0, 0, 0],
                       range=[0.0, np.deg2rad(110.0)], damping=0.8, frictionloss=0.15, armature=0.01)
        # The carcass is static, so MuJoCo's parent filter does not apply: exclude door-carcass
        # contacts explicitly (the hinge range is the door stop).
        spec.add_exclude(bodyname1="cabinet", bodyname2="cabinet_door")
        door_h = c.height - DOOR_GAP
        door.add_geom(name="door_plate", type=BOX, size=[DOOR_T / 2, hy, door_h / 2],
                      pos=[-DOOR_T / 2, -hy, DOOR_GAP + door_h / 2], rgba=[0.78, 0.62, 0.42, 1], mass=0.5,
                      friction=fr)
        handle = door.add_body(name="door_handle",
                               pos=[-DOOR_T, -(c.width - c.handle_inset), c.height - c.handle_drop])
        metal = [0.75, 0.75, 0.78, 1]
        hfr = [1.0, 0.01, 0.0005]
        if c.handle == "bar":
            handle.add_geom(name="handle_bar", type=CYL, size=[BAR_RADIUS, BAR_HALF_LEN, 0],
                            pos=[-BAR_STANDOFF, 0, 0], quat=Q_ALONG_Y, rgba=metal, mass=0.05, friction=hfr)
            for s in (1, -1):
                handle.add_geom(type=CYL, size=[0.006, BAR_STANDOFF / 2, 0],
                                pos=[-BAR_STANDOFF / 2, s * (BAR_HALF_LEN - 0.008), 0], quat=Q_ALONG_X,
                                rgba=metal, mass=0.01, friction=hfr)
            grip = np.array([-BAR_STANDOFF, 0.0, 0.0])
        else:
            stem_len = KNOB_STANDOFF - KNOB_HEAD_HALF
            handle.add_geom(name="knob_stem", type=CYL, size=[KNOB_STEM_R, stem_len / 2, 0],
                            pos=[-stem_len / 2, 0, 0], quat=Q_ALONG_X, rgba=metal, mass=0.01, friction=hfr)
            handle.add_geom(name="knob_head", type=CYL, size=[KNOB_HEAD_R, KNOB_HEAD_HALF, 0],
                            pos=[-KNOB_STANDOFF, 0, 0], quat=Q_ALONG_X, rgba=[0.25, 0.2, 0.18, 1], mass=0.04,
                            friction=hfr)
            grip = np.array([-KNOB_STANDOFF, 0.0, 0.0])
        # Grasp frame for the expert: the ee pose that holds the handle.
        handle.add_site(name="handle_grasp", pos=list(grip + [0, 0, -TCP_DROP]),
                        quat=list(geo.matrix_to_quat(R_DOOR_EE[c.handle])), size=[0.005] * 3, rgba=[0, 1, 0, 0])

    def reset(self, env: TaskEnv, rng: np.random.Generator) -> None:
        c = CABINETS[env.variant]
        yaw = rng.uniform(-np.deg2rad(20.0), np.deg2rad(20.0))
        front_x = rng.uniform(0.58, 0.66)
        front_y = rng.uniform(-0.12, 0.04)  # centre of the front face
        # Body origin is the carcass centre; the front face centre is at local (-depth/2, 0).
        R = geo.axis_angle_to_matrix([0, 0, yaw])
        centre = np.array([front_x, front_y, 0.0]) + R @ np.array([c.depth / 2, 0, 0])
        body = env.model.body("cabinet")
        body.pos[:] = centre
        body.quat[:] = geo.matrix_to_quat(R)

    # -- detectors -------------------------------------------------------------------------------
    def door_angle(self, env: TaskEnv) -> float:
        return env.joint_q("door_hinge")

    def subtask_done(self, env: TaskEnv, index: int) -> bool:
        if index == 0:  # Pick: the handle is between the fingers, both touching it
            return env.grasped("door_handle")
        released = not env.finger_contact("door_handle")
        return self.door_angle(env) >= OPEN_ANGLE and released

    # -- expert ----------------------------------------------------------------------------------
    def expert(self, env: TaskEnv) -> WaypointExpert:
        model, data = env.model, env.data
        site = model.site("handle_grasp").id
        jnt = model.joint("door_hinge").id
        pre = PRESHAPE[CABINETS[env.variant].handle]

        def grasp_T(env_, angle: float | None = None) -> np.ndarray:
            """The grasp pose, with the door turned to ``angle`` (default: as it is now)."""
            T = geo.make_T(data.site_xmat[site].reshape(3, 3), data.site_xpos[site])
            if angle is None:
                return T
            phi = angle - env_.joint_q("door_hinge")
            Rh = geo.axis_angle_to_matrix(data.xaxis[jnt] * phi)
            anchor = data.xanchor[jnt]
            return geo.make_T(Rh @ T[:3, :3], anchor + Rh @ (T[:3, 3] - anchor))

        def up(T: np.ndarray, dz: float) -> np.ndarray:
            out = T.copy()
            out[2, 3] += dz
            return out

        G0 = grasp_T(env)
        release_T = grasp_T(env, EXPERT_ANGLE)
        return _DoorExpert(grasp_T, [
            Waypoint(up(G0, 0.10), pre, speed=0.35, pos_tol=0.01, rot_tol=0.08, name="above handle"),
            Waypoint(G0, pre, speed=0.12, pos_tol=0.004, name="descend"),
            Waypoint(G0, 1.0, hold=10, name="close"),
            Waypoint(release_T, 1.0, timeout=200, name="pull"),  # driven by _DoorExpert.pull
            Waypoint(lambda e: grasp_T(e), pre, speed=0.05, pos_tol=0.01, rot_tol=0.1, hold=8, name="release"),
            Waypoint(up(release_T, 0.10), pre, speed=0.15, pos_tol=0.01, rot_tol=0.1, name="lift"),
        ])


class _DoorExpert(WaypointExpert):
    """A WaypointExpert whose "pull" waypoint swings the held handle about the hinge axis.

    During the pull the twist is a rigid rotation about the hinge axis (feed-forward) plus a
    proportional pull toward the handle's grasp pose at the door's current angle, so the gripper
    stays locked to the handle and turns with the door; it moves on once the door is at
    EXPERT_ANGLE.
    """

    def __init__(self, grasp_T, waypoints: list[Waypoint], omega: float = PULL_RATE):
        super().__init__(waypoints)
        self.grasp_T, self.omega = grasp_T, omega

    def __call__(self, env) -> np.ndarray:
        if self.done or self.waypoints[self.index].name != "pull":
            return super().__call__(env)
        wp = self.waypoints[self.index]
        self.steps_here += 1
        if env.joint_q("door_hinge") >= EXPERT_ANGLE or self.steps_here > wp.timeout:
            self.index += 1
            self.steps_here, self.held = 0, 0
            return super().__call__(env)
        jnt = env.model.joint("door_hinge").id
        axis, anchor = env.data.xaxis[jnt], env.data.xanchor[jnt]
        T, G = env.ee_T(), self.grasp_T(env)
        w_ff = self.omega * axis
        v_ff = np.cross(w_ff, T[:3, 3] - anchor)
        v = v_ff + self.gain * (G[:3, 3] - T[:3, 3])
        w = w_ff + self.rot_gain * geo.matrix_to_axis_angle(G[:3, :3] @ T[:3, :3].T)
        return np.concatenate([v, w, [wp.gripper]])


TASK = OpenDrawer
