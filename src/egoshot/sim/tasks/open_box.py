"""open-box: open a hinged case by its lid tab, then put an object into the open case.

Scene: a case (body ``box``: floor, a foam insert and four walls; fixed to the table) whose lid
(``box_lid``) turns on a hinge joint (``box_hinge``, range 0..120 deg, damped, with friction loss so
it stays where it is left once past ~60 deg) along the top of its back wall, the side away from the
robot.  At the lid's front edge sits a small swivel tab (``box_tab``): a fin on a spring-centred pin
(``box_tab_pin``, +-63 deg) parallel to the hinge.  The expert pinches the fin from the front-top with
the fingers closing across it, then follows the lid's arc about the hinge while rotating the hand
from 15 deg tilted forward to 25 deg tilted back (the swivel pin takes up the rest of the ~97 deg:
this Panda's wrist cannot turn through the whole arc at these positions), opens the lid past
vertical, lets go and backs off.  Then it picks up the object from the table beside the case, carries
it high over the case (the 19 cm palm must clear the open lid) and lays it on the foam insert, the
object's long axis along the case's depth.

Variants (the object to put away):
- ``controller``: a flat game-controller-like body (box, 8 x 4.4 x 2.4 cm) with two capsule grips.
- ``part``: a small 3D-printed-part-like upright cylinder (4 cm across, 5 cm tall).

Randomisation per reset: case position (x 0.45..0.53, |y| 0.03..0.10) and yaw (+-20 deg about the
table normal); object position on the other side of the case (0.25..0.29 m away in y) and yaw.

Subtask detectors (real simulation state):
- Reach: the tool centre point is within 2.5 cm of the tab's centre, or a finger touches lid or tab.
- Open: hinge angle > 80 deg.
- Release: hinge angle still > 80 deg, no finger touches lid or tab and the ee is > 6 cm from the tab.
- Grab: both fingers touch the object and it is lifted > 3 cm above its resting height.
- Place: the object's centre lies inside the case's inner footprint and below the rim, it touches the
  case, no finger touches it and it is (nearly) at rest (speed < 5 cm/s).
"""

from __future__ import annotations

import mujoco
import numpy as np

from egoshot import geometry as geo
from egoshot.sim.env import Task, TaskEnv
from egoshot.sim.expert import Waypoint, WaypointExpert, top_down, wrap_grasp_yaw

BOX = mujoco.mjtGeom.mjGEOM_BOX
CAPSULE = mujoco.mjtGeom.mjGEOM_CAPSULE
CYLINDER = mujoco.mjtGeom.mjGEOM_CYLINDER

# Case (box local frame: x away from the robot (front -> back), y across, z up; origin at the
# centre of its footprint on the table).
CASE_D, CASE_W, CASE_H = 0.16, 0.20, 0.075  # outer depth (x), width (y), wall height (z)
WALL = 0.01
STIFF = [0.01, 1.0]  # contact solref for the case and the objects: stiffer than the default, little sinking
INSERT_TOP = 0.035  # top of the foam insert inside the case
LID_T = 0.01  # lid plate thickness
TAB_HALF = (0.02, 0.008, 0.012)  # protrudes 4 cm forward, 1.6 cm thick (pinched), 2.4 cm tall
TAB_SWIVEL = 1.1  # the tab turns +-1.1 rad on its pin (spring-centred) relative to the lid
LID_MASS, TAB_MASS = 0.15, 0.02
HINGE_MAX = np.deg2rad(120.0)  # stop: past vertical, the lid leans back on it
OPEN_THRESHOLD = np.deg2rad(80.0)
OPEN_GOAL = np.deg2rad(97.0)
GRASP_PITCH = np.deg2rad(15.0)  # the expert's tab grasp: hand tilted forward from vertical ...
TOP_PITCH = np.deg2rad(-25.0)  # ... and tilted back at the top of the arc (the swivel takes the rest)
# Hinge axis in the box frame: along y at the top of the back wall.
HINGE_POS = np.array([CASE_D / 2, 0.0, CASE_H + 0.001])
# Tab pin (along y, at the lid's front edge) in the lid frame (= hinge frame at angle 0), and the tab's
# centre in the pin frame: its bottom flush with the lid's.
PIN_POS = np.array([-CASE_D, 0.0, TAB_HALF[2]])
TAB_POS = np.array([-TAB_HALF[0] + 0.004, 0.0, 0.0])

OBJECTS = ("controller", "part")
FOOTPRINT_Y = {"controller": -0.01, "part": 0.0}  # footprint centre along the object's y axis
CARRY_Z = 0.25  # TCP height while carrying the object over to the case
PLACE_OFFSET = -0.01  # where the footprint centre goes along the case's depth (box x), from its centre
OBJ_REST_Z = {"controller": 0.013, "part": 0.025}  # body origin height when resting on the table


def _hinge_rot(theta: float) -> np.ndarray:
    """Rotation of the lid about the hinge axis (box-frame y) by theta (front edge up)."""
    return geo.axis_angle_to_matrix([0.0, theta, 0.0])


class OpenBox(Task):
    name = "open-box"
    subtasks = ("Reach", "Open", "Release", "Grab", "Place")
    variants = OBJECTS
    objects = ("box", "box_lid", "object")
    max_steps = 800
    human_steps = 600
    description = "Open a hinged case by its lid tab, then pick up an object and put it in the case."

    # -- scene ---------------------------------------------------------------------------------
    def build(self, spec: mujoco.MjSpec, variant: str) -> None:
        case_rgba = [0.2, 0.35, 0.55, 1]
        box = spec.worldbody.add_body(name="box", pos=[0.52, 0.08, 0.0])
        fr = [1.0, 0.01, 0.001]
        hd, hw = CASE_D / 2, CASE_W / 2
        box.add_geom(name="box_floor", type=BOX, size=[hd, hw, WALL / 2], pos=[0, 0, WALL / 2], rgba=case_rgba,
                     friction=fr, solref=STIFF)
        # A foam insert fills the bottom of the case: objects are laid on it, not dropped deep.
        box.add_geom(name="box_insert", type=BOX, size=[hd - WALL, hw - WALL, (INSERT_TOP - WALL) / 2],
                     pos=[0, 0, (INSERT_TOP + WALL) / 2], rgba=[0.15, 0.15, 0.17, 1], friction=[1.0, 0.02, 0.002],
                     solref=STIFF)
        wz = CASE_H / 2
        for name, size, pos in (
                ("box_wall_front", [WALL / 2, hw, wz], [-hd + WALL / 2, 0, wz]),
                ("box_wall_back", [WALL / 2, hw, wz], [hd - WALL / 2, 0, wz]),
                ("box_wall_left", [hd - WALL, WALL / 2, wz], [0, hw - WALL / 2, wz]),
                ("box_wall_right", [hd - WALL, WALL / 2, wz], [0, -hw + WALL / 2, wz])):
            box.add_geom(name=name, type=BOX, size=size, pos=pos, rgba=case_rgba, friction=fr, solref=STIFF)
        # Lid: its body frame sits on the hinge axis; the plate extends forward (-x) from it.
        lid = box.add_body(name="box_lid", pos=HINGE_POS.tolist())
        lid.add_joint(name="box_hinge", type=mujoco.mjtJoint.mjJNT_HINGE, axis=[0, 1, 0], range=[0.0, HINGE_MAX],
                      damping=0.05, frictionloss=0.04, armature=0.002)
        lid_len = CASE_D
        lid.add_geom(name="box_lid_plate", type=BOX, size=[lid_len / 2, hw, LID_T / 2],
                     pos=[-lid_len / 2, 0, LID_T / 2], rgba=[0.25, 0.42, 0.65, 1], mass=LID_MASS, friction=fr)
        # A swivel tab: a short fin on a spring-centred pin parallel to the hinge, so that a hand
        # pinching it need not turn by the full lid angle (the Panda's wrist cannot).
        tab = lid.add_body(name="box_tab", pos=PIN_POS.tolist())
        tab.add_joint(name="box_tab_pin", type=mujoco.mjtJoint.mjJNT_HINGE, axis=[0, 1, 0],
                      range=[-TAB_SWIVEL, TAB_SWIVEL], stiffness=0.15, damping=0.01, armature=0.0005)
        tab.add_geom(name="box_tab_fin", type=BOX, size=list(TAB_HALF), pos=TAB_POS.tolist(),
                     rgba=[0.9, 0.55, 0.1, 1], mass=TAB_MASS, friction=[1.0, 0.02, 0.001])
        tab.add_geom(type=CYLINDER, size=[0.004, TAB_HALF[1] + 0.002, 0], quat=[np.sqrt(0.5), np.sqrt(0.5), 0, 0],
                     rgba=[0.3, 0.3, 0.3, 1], contype=0, conaffinity=0, mass=0.0)  # pin (display)
        lid.add_geom(type=CYLINDER, size=[0.006, hw * 0.9, 0], quat=[np.sqrt(0.5), np.sqrt(0.5), 0, 0],
                     rgba=[0.15, 0.15, 0.18, 1], contype=0, conaffinity=0, mass=0.0)  # hinge barrel (display)
        tab.add_site(name="box_tab_centre", pos=TAB_POS.tolist(), size=[0.004] * 3, rgba=[1, 0, 0, 0])

        obj = spec.worldbody.add_body(name="object", pos=[0.45, -0.2, OBJ_REST_Z[variant]])
        obj.add_freejoint(name="object_free")
        ofr = [1.0, 0.01, 0.001]
        if variant == "controller":
            rgba = [0.12, 0.12, 0.14, 1]
            obj.add_geom(name="object_body", type=BOX, size=[0.04, 0.022, 0.012], mass=0.12, rgba=rgba,
                         friction=ofr, condim=4, solref=STIFF)
            for sx in (-1, 1):
                obj.add_geom(name=f"object_grip_{'l' if sx > 0 else 'r'}", type=CAPSULE, size=[0.011, 0, 0],
                             fromto=[sx * 0.035, -0.005, 0.0, sx * 0.042, -0.028, 0.0], mass=0.03, rgba=rgba,
                             friction=ofr, condim=4, solref=STIFF)
            obj.add_geom(type=CYLINDER, size=[0.006, 0.0125, 0], pos=[0.022, 0.0, 0.0005],
                         rgba=[0.7, 0.1, 0.1, 1], contype=0, conaffinity=0, mass=0.0)  # buttons (display)
        else:
            obj.add_geom(name="object_body", type=CYLINDER, size=[0.02, 0.025, 0], mass=0.05,
                         rgba=[0.95, 0.85, 0.2, 1], friction=ofr, condim=4, solref=STIFF)
            obj.add_geom(type=BOX, size=[0.008, 0.021, 0.006], pos=[0, 0, 0.02], rgba=[0.8, 0.7, 0.15, 1],
                         contype=0, conaffinity=0, mass=0.0)  # printed rib (display)

    def reset(self, env: TaskEnv, rng: np.random.Generator) -> None:
        side = rng.choice([-1.0, 1.0])
        box_xy = np.array([rng.uniform(0.45, 0.53), side * rng.uniform(0.03, 0.10)])
        yaw = rng.uniform(-np.deg2rad(20), np.deg2rad(20))
        env.model.body("box").pos[:] = [*box_xy, 0.0]
        env.model.body("box").quat[:] = geo.matrix_to_quat(geo.axis_angle_to_matrix([0, 0, yaw]))
        obj_xy = np.array([rng.uniform(0.40, 0.52), box_xy[1] - side * rng.uniform(0.25, 0.29)])
        obj_yaw = rng.uniform(-np.pi, np.pi)
        T = geo.make_T(geo.axis_angle_to_matrix([0, 0, obj_yaw]), [*obj_xy, OBJ_REST_Z[env.variant] + 0.001])
        env.set_free_pose("object_free", T)

    # -- state ---------------------------------------------------------------------------------
    def lid_angle(self, env: TaskEnv) -> float:
        return env.joint_q("box_hinge")

    def tab_pos(self, env: TaskEnv) -> np.ndarray:
        return env.data.site("box_tab_centre").xpos.copy()

    def _fingers_touch(self, env: TaskEnv, *bodies: str) -> bool:
        return any(env.finger_contact(b) for b in bodies)

    def subtask_done(self, env: TaskEnv, index: int) -> bool:
        ee = env.ee_T()[:3, 3]
        theta = self.lid_angle(env)
        if index == 0:  # Reach
            return np.linalg.norm(ee - self.tab_pos(env)) < 0.025 or self._fingers_touch(env, "box_lid", "box_tab")
        if index == 1:  # Open
            return theta > OPEN_THRESHOLD
        if index == 2:  # Release
            return (theta > OPEN_THRESHOLD and not self._fingers_touch(env, "box_lid", "box_tab")
                    and np.linalg.norm(ee - self.tab_pos(env)) > 0.06)
        obj_z = env.body_T("object")[2, 3]
        if index == 3:  # Grab
            return env.grasped("object") and obj_z > OBJ_REST_Z[env.variant] + 0.03
        # Place
        T_box = env.body_T("box")
        p = geo.invert(T_box)[:3, :3] @ (env.body_T("object")[:3, 3] - T_box[:3, 3])
        inside = (abs(p[0]) < CASE_D / 2 - WALL and abs(p[1]) < CASE_W / 2 - WALL and p[2] < CASE_H)
        adr = env.model.joint("object_free").dofadr[0]
        still = np.linalg.norm(env.data.qvel[adr:adr + 3]) < 0.05
        return inside and still and env.touching("object", "box") and not self._fingers_touch(env, "object")

    # -- expert --------------------------------------------------------------------------------
    def expert(self, env: TaskEnv) -> WaypointExpert:
        T_box = env.body_T("box")
        R_box = T_box[:3, :3]
        yaw = float(np.arctan2(R_box[1, 0], R_box[0, 0]))
        xl = R_box[:, 0]
        # Hinge frame in the world (axis = its y) and the tab pin.
        T_hinge = T_box @ geo.make_T(np.eye(3), HINGE_POS)
        pin0 = (T_hinge @ np.append(PIN_POS, 1.0))[:3]
        tab0 = pin0 + R_box @ TAB_POS
        R_td = np.diag([1.0, -1.0, -1.0])  # top-down in the box frame: ee x = box x, ee y = -box y

        def hand_R(pitch: float) -> np.ndarray:
            """Fingers across the tab (ee y = -box y), the hand tilted forward by pitch from vertical."""
            return R_box @ _hinge_rot(-pitch) @ R_td

        R_grasp = hand_R(GRASP_PITCH)
        grasp_p = tab0 + xl * (TAB_HALF[0] - 0.014)  # fingertips ~1 cm short of the lid's front edge
        T_grasp = geo.make_T(R_grasp, grasp_p)
        tcp_in_hand = R_grasp.T @ (grasp_p - pin0)  # the pinch holds the TCP rigidly to the tab

        def arc(theta: float) -> np.ndarray:
            """The hand pose with the lid at theta: the pin on the lid's arc, the hand tilting back."""
            R = T_hinge[:3, :3] @ _hinge_rot(theta) @ T_hinge[:3, :3].T
            pin = T_hinge[:3, 3] + R @ (pin0 - T_hinge[:3, 3])
            Rh = hand_R(GRASP_PITCH + (TOP_PITCH - GRASP_PITCH) * min(theta / OPEN_GOAL, 1.0))
            return geo.make_T(Rh, pin + Rh @ tcp_in_hand)

        def follow(env: TaskEnv) -> np.ndarray:
            return arc(min(self.lid_angle(env) + 0.3, OPEN_GOAL))

        T_open = arc(OPEN_GOAL)
        T_back = T_open.copy()
        T_back[:3, 3] += -T_open[:3, 2] * 0.08 + np.array([0, 0, 0.03])

        # Object grasp.
        T_obj = env.body_T("object")
        obj = T_obj[:3, 3]
        ax = T_obj[:3, 0]
        # The controller is grasped across its width; the part (a cylinder) at the place yaw.
        g_yaw = wrap_grasp_yaw(np.arctan2(ax[1], ax[0])) if env.variant == "controller" else yaw
        if env.variant == "controller":
            grasp_z = 0.006  # TCP height above the object's bottom when grasping
        else:
            grasp_z = 0.02
        # Place: the object's long axis along the case's depth (box x) and the palm (along ee y, 19 cm)
        # along its width: across the depth it would hit the open lid.  The object's footprint centre
        # goes a little forward of the case's centre.
        place_yaw = yaw  # within +-20 deg: comfortable for the wrist whatever the grasp yaw
        R_place = geo.axis_angle_to_matrix([0, 0, place_yaw - g_yaw])
        foot = T_obj[:3, :3] @ np.array([0.0, FOOTPRINT_Y[env.variant], 0.0])  # footprint centre offset
        centre = T_box[:3, 3] + xl * PLACE_OFFSET - R_place @ foot
        drop_z = INSERT_TOP + grasp_z + 0.006  # the object's bottom 6 mm above the insert
        pre = grasp_p - R_grasp[:, 2] * 0.08

        return WaypointExpert([
            Waypoint(geo.make_T(R_grasp, pre + np.array([0, 0, 0.05])), 0.0, speed=0.35, pos_tol=0.015,
                     rot_tol=0.1, timeout=120, name="above pre-grasp"),
            Waypoint(geo.make_T(R_grasp, pre), 0.0, speed=0.2, pos_tol=0.006, name="pre-grasp"),
            Waypoint(T_grasp, 0.0, speed=0.1, pos_tol=0.003, name="approach tab"),
            Waypoint(T_grasp, 1.0, hold=8, name="pinch tab"),
            Waypoint(follow, 1.0, speed=0.15, angular_speed=1.0, pos_tol=0.012, rot_tol=0.1, timeout=150,
                     name="open arc"),
            Waypoint(T_open, 0.0, hold=8, pos_tol=0.01, rot_tol=0.1, name="release tab"),
            Waypoint(T_back, 0.0, speed=0.15, pos_tol=0.01, rot_tol=0.1, name="back off"),
            # Over to the object high up, clear of the open lid's top edge, then straight down.
            Waypoint(top_down([obj[0], obj[1], CARRY_Z + 0.05], g_yaw), 0.0, speed=0.35, pos_tol=0.02,
                     rot_tol=0.1, name="over to object"),
            Waypoint(top_down(obj + [0, 0, 0.12], g_yaw), 0.0, speed=0.35, pos_tol=0.01, name="above object"),
            Waypoint(top_down([obj[0], obj[1], grasp_z], g_yaw), 0.0, speed=0.12, name="descend"),
            Waypoint(top_down([obj[0], obj[1], grasp_z], g_yaw), 1.0, hold=8, name="close"),
            # Carried high: the palm (19 cm wide) must pass over the open lid's top edge.
            Waypoint(top_down([obj[0], obj[1], CARRY_Z], g_yaw), 1.0, speed=0.25, pos_tol=0.015, name="lift"),
            Waypoint(top_down([obj[0], obj[1], CARRY_Z], place_yaw), 1.0, speed=0.2, pos_tol=0.015,
                     name="turn"),
            Waypoint(top_down([centre[0], centre[1], CARRY_Z], place_yaw), 1.0, speed=0.25, pos_tol=0.008,
                     name="carry"),
            Waypoint(top_down([centre[0], centre[1], drop_z], place_yaw), 1.0, speed=0.15, name="lower"),
            Waypoint(top_down([centre[0], centre[1], drop_z], place_yaw), 0.0, hold=8, name="release"),
            Waypoint(top_down([centre[0], centre[1], 0.2], place_yaw), 0.0, speed=0.2, pos_tol=0.01,
                     name="retreat"),
        ])


TASK = OpenBox
