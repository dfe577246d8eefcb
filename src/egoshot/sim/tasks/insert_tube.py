"""insert-tube: pick a tube lying on the table and insert it upright into a mug.

Scene: a tube lying on its side on the table and a heavy mug (a free body: a thick bottom disc, a
ring of wall boxes around a 16-gon and a handle).  The tube's axis is its body's local x axis.
Variants (the tube differs in shape and size):

- ``toothpaste``: a flattened tube -- a 14 x 4 x 2.4 cm box with a round cap (cylinder) on one end.
- ``marker``: a thin round marker -- a capsule 1.8 cm thick and 14.8 cm long.

Every reset randomises the tube's position and yaw and the mug's position and yaw (handle direction).

Subtask detectors (on the simulation state):

- ``Pick``: both fingers touch the tube, it does not touch the table and its centre is lifted at
  least 2 cm above its resting height.
- ``Place``: the tube's lower end (the lower of its two axis end points) is below the mug's rim and
  horizontally within the mug's inner radius of the mug axis, the tube's axis is within 30 degrees of
  vertical, and neither finger touches the tube.

Expert: a top-down grasp across the tube near one end, a lift, a turn about the vertical, a 90
degree turn of the wrist about the finger-opening axis so the tube hangs vertically below the fingers
(the gripper then points horizontally, towards the held end), a carry over the mug, a slow descent
into the mug, a release and a retreat straight up.  The Panda reaches horizontal-gripper poses well
when the gripper points about 55 degrees off the radial direction from its base, so the expert
chooses which end to hold, which side (+-55 deg) and which wrist roll (gripper x up or down) by
running the arm's IK along the planned waypoints and keeping the plan with the largest joint-limit
margin (joint 7 would otherwise hit its limit for some tube yaws).  While the tube is held the
expert reads the tube's pose in the hand and corrects the hand's target every step so that the
tube's axis is vertical and its lower end goes where it should (over the mug's axis).
"""

from __future__ import annotations

import mujoco
import numpy as np

from egoshot import geometry as geo
from egoshot.sim.env import Task, TaskEnv
from egoshot.sim.expert import Waypoint, WaypointExpert, top_down

# Tube variants.  "ends": the tube's extent along its local x axis (minus end, plus end) in metres;
# "grasp": distance of the grasp centre from the grasped end of the body part that is gripped;
# "grip_end": (minus, plus) ends of the part the fingers may hold; "rest": resting height of the body.
TUBES = {
    "toothpaste": dict(body=(0.07, 0.02, 0.012), cap=(0.011, 0.007), mass=0.07,
                       ends=(-0.07, 0.084), grip_end=(-0.07, 0.07), grasp=0.022, rest=0.012),
    "marker": dict(radius=0.009, half=0.065, mass=0.02,
                   ends=(-0.074, 0.074), grip_end=(-0.074, 0.074), grasp=0.025, rest=0.009),
}
MUG_R_IN = 0.032  # inner radius
MUG_WALL = 0.006
MUG_H = 0.10  # rim height above the table
MUG_FLOOR = 0.012  # bottom disc thickness (the inner floor height)
MUG_SIDES = 16
FOOT = 0.026  # half side of the square foot / inner floor (its corners stay inside the wall)
HEADING_OFFSET = np.deg2rad(55.0)  # held tube: the gripper points this far off the radial direction
MAX_TILT = np.deg2rad(30.0)
LIFT_Z = 0.25


def _tube_geoms(body: mujoco.MjsBody, variant: str) -> None:
    t = TUBES[variant]
    fr = [1.0, 0.01, 0.0005]
    if variant == "toothpaste":
        bx, by, bz = t["body"]
        body.add_geom(name="tube_body", type=mujoco.mjtGeom.mjGEOM_BOX, size=[bx, by, bz], mass=t["mass"] * 0.9,
                      rgba=[0.95, 0.95, 0.97, 1], friction=fr, condim=4)
        body.add_geom(type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.02, by + 0.0005, bz + 0.0005], pos=[-0.03, 0, 0],
                      rgba=[0.1, 0.35, 0.8, 1], contype=0, conaffinity=0, mass=0)  # label band (display)
        r, h = t["cap"]
        body.add_geom(name="tube_cap", type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[r, h, 0], pos=[bx + h, 0, 0],
                      quat=[np.cos(np.pi / 4), 0, np.sin(np.pi / 4), 0], mass=t["mass"] * 0.1,
                      rgba=[0.85, 0.1, 0.1, 1], friction=fr, condim=4)
    else:
        body.add_geom(name="tube_body", type=mujoco.mjtGeom.mjGEOM_CAPSULE, size=[t["radius"], t["half"], 0],
                      quat=[np.cos(np.pi / 4), 0, np.sin(np.pi / 4), 0], mass=t["mass"],
                      rgba=[0.1, 0.1, 0.12, 1], friction=fr, condim=4)
        body.add_geom(type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[t["radius"] + 0.0005, 0.02, 0],
                      pos=[t["half"] - 0.02, 0, 0], quat=[np.cos(np.pi / 4), 0, np.sin(np.pi / 4), 0],
                      rgba=[0.8, 0.1, 0.1, 1], contype=0, conaffinity=0, mass=0)  # cap colour (display)


def _build_mug(spec: mujoco.MjSpec) -> None:
    mug = spec.worldbody.add_body(name="mug", pos=[0.5, 0.15, 0.0])
    mug.add_freejoint(name="mug_free")
    color = [0.93, 0.9, 0.82, 1]
    fr = [0.8, 0.01, 0.0005]
    r_out = MUG_R_IN + MUG_WALL
    # The disc stands on a square foot (box-box contacts rest stably; a cylinder's flat face on the
    # table gets a single contact point and creeps), and the tube stands on a square inner floor.
    mug.add_geom(name="mug_foot", type=mujoco.mjtGeom.mjGEOM_BOX, size=[FOOT, FOOT, 0.0015],
                 pos=[0, 0, 0.0015], mass=0.2, rgba=color, friction=fr)
    mug.add_geom(name="mug_bottom", type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[r_out, (MUG_FLOOR - 0.004) / 2, 0],
                 pos=[0, 0, 0.003 + (MUG_FLOOR - 0.004) / 2], mass=0.25, rgba=color, friction=fr)
    mug.add_geom(name="mug_floor", type=mujoco.mjtGeom.mjGEOM_BOX, size=[FOOT, FOOT, 0.001],
                 pos=[0, 0, MUG_FLOOR - 0.001], mass=0.005, rgba=color, friction=fr)
    wall_h = (MUG_H - MUG_FLOOR) / 2
    r_mid = MUG_R_IN + MUG_WALL / 2
    half_t = r_mid * np.tan(np.pi / MUG_SIDES) + 0.0015  # tangential half length, overlapping neighbours
    for k in range(MUG_SIDES):
        a = 2 * np.pi * k / MUG_SIDES
        mug.add_geom(name=f"mug_wall{k}", type=mujoco.mjtGeom.mjGEOM_BOX, size=[MUG_WALL / 2, half_t, wall_h],
                     pos=[r_mid * np.cos(a), r_mid * np.sin(a), MUG_FLOOR + wall_h],
                     quat=[np.cos(a / 2), 0, 0, np.sin(a / 2)], mass=0.01, rgba=color, friction=fr)
    # Handle on the local +x side: two arms and a grip.
    for z in (0.03, 0.08):
        mug.add_geom(type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.014, 0.005, 0.005], pos=[r_out + 0.012, 0, z],
                     mass=0.01, rgba=color, friction=fr)
    mug.add_geom(name="mug_handle", type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.005, 0.005, 0.03],
                 pos=[r_out + 0.022, 0, 0.055], mass=0.01, rgba=color, friction=fr)


def _heading(angle: float) -> np.ndarray:
    return np.array([np.cos(angle), np.sin(angle)])


def _nominal_R(heading: np.ndarray, roll: float) -> np.ndarray:
    """Gripper pointing horizontally along ``heading``, its x axis down (roll = -1) or up (+1)."""
    z = np.array([heading[0], heading[1], 0.0])
    z /= np.linalg.norm(z)
    x = np.array([0.0, 0.0, roll])
    return np.stack([x, np.cross(z, x), z], axis=1)


def _rotate_onto(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation taking unit vector a onto unit vector b."""
    axis = np.cross(a, b)
    s, c = np.linalg.norm(axis), float(np.dot(a, b))
    if s < 1e-9:
        return np.eye(3)  # (anti-parallel never happens here)
    return geo.axis_angle_to_matrix(axis / s * np.arctan2(s, c))


class InsertTube(Task):
    name = "insert-tube"
    subtasks = ("Pick", "Place")
    variants = tuple(TUBES)
    objects = ("tube", "mug")
    max_steps = 600
    human_steps = 450
    description = "Pick a tube lying on the table and insert it upright into a mug."

    def build(self, spec: mujoco.MjSpec, variant: str) -> None:
        tube = spec.worldbody.add_body(name="tube", pos=[0.5, -0.15, TUBES[variant]["rest"]])
        tube.add_freejoint(name="tube_free")
        _tube_geoms(tube, variant)
        _build_mug(spec)

    def reset(self, env: TaskEnv, rng: np.random.Generator) -> None:
        while True:
            tube_xy = rng.uniform([0.42, -0.24], [0.60, -0.02])
            mug_xy = rng.uniform([0.44, 0.08], [0.60, 0.24])
            if np.linalg.norm(tube_xy - mug_xy) > 0.2:
                break
        t = TUBES[env.variant]
        yaw = rng.uniform(-np.pi, np.pi)
        env.set_free_pose("tube_free", geo.make_T(geo.axis_angle_to_matrix([0, 0, yaw]), [*tube_xy, t["rest"] + 0.001]))
        mug_yaw = rng.uniform(-np.pi, np.pi)
        env.set_free_pose("mug_free", geo.make_T(geo.axis_angle_to_matrix([0, 0, mug_yaw]), [*mug_xy, 0.0005]))

    # -- state ---------------------------------------------------------------------------------
    def tube_ends(self, env: TaskEnv) -> tuple[np.ndarray, np.ndarray]:
        T = env.body_T("tube")
        lo, hi = TUBES[env.variant]["ends"]
        return T[:3, 3] + lo * T[:3, 0], T[:3, 3] + hi * T[:3, 0]

    def subtask_done(self, env: TaskEnv, index: int) -> bool:
        T = env.body_T("tube")
        if index == 0:  # Pick: held between both fingers and lifted clear of the table
            return (env.grasped("tube") and not env.touching("tube", "table")
                    and T[2, 3] > TUBES[env.variant]["rest"] + 0.02)
        # Place: lower end inside the mug, upright, released
        released = not env.finger_contact("tube")
        a, b = self.tube_ends(env)
        low = a if a[2] < b[2] else b
        T_mug = env.body_T("mug")
        rim = T_mug[:3, 3] + MUG_H * T_mug[:3, 2]
        inside = low[2] < rim[2] and np.linalg.norm(low[:2] - T_mug[:2, 3]) < MUG_R_IN
        upright = abs(T[2, 0]) > np.cos(MAX_TILT)
        return released and inside and upright

    # -- expert --------------------------------------------------------------------------------
    def expert(self, env: TaskEnv) -> WaypointExpert:
        t = TUBES[env.variant]
        T_tube = env.body_T("tube")
        c, ax = T_tube[:3, 3], T_tube[:3, 0]
        # Once the tube hangs below the fingers the gripper points horizontally towards the end it
        # holds.  The Panda reaches such poses well with the gripper pointing about 55 degrees off the
        # radial direction from its base (not straight out).  Candidate plans: which end to hold, which
        # side (+-55 deg) and which wrist roll; the Panda keeps the one whose IK path has the largest
        # joint-limit margin (less a small cost for turning), the floating gripper the least turn.
        rad = float(np.arctan2(c[1], c[0]))
        a_ax = float(np.arctan2(ax[1], ax[0]))
        grasp_z = 0.006
        mug = env.body_T("mug")[:3, 3]
        mug_rad = float(np.arctan2(mug[1], mug[0]))
        cands = []
        for sgn in (1.0, -1.0):
            a_out = a_ax if sgn > 0 else a_ax + np.pi
            for side in (1.0, -1.0):
                for roll in (-1.0, 1.0):
                    turn = _wrap(rad + side * HEADING_OFFSET - a_out)
                    cands.append(dict(sgn=sgn, side=side, roll=roll, a_out=a_out, turn=turn))
        for cd in cands:
            sgn, roll = cd["sgn"], cd["roll"]
            grip_end = t["grip_end"][1] if sgn > 0 else t["grip_end"][0]
            cd["far_end"] = t["ends"][0] if sgn > 0 else t["ends"][1]
            cd["grasp"] = c + (grip_end - sgn * t["grasp"]) * ax
            # top-down grasp, ee x along the tube: towards its far end when the final roll is "x down"
            cd["yaw"] = cd["a_out"] + (np.pi if roll < 0 else 0.0)
            cd["h_lift"] = cd["a_out"] + cd["turn"]
            hang = abs(cd["far_end"] - (grip_end - sgn * t["grasp"]))
            cd["hang"] = hang
        if env.robot_kind == "panda":
            for cd in cands:
                g, yaw = cd["grasp"], cd["yaw"]
                p_lift = np.array([g[0], g[1], LIFT_Z])
                h_mug = _heading(mug_rad + cd["side"] * HEADING_OFFSET)
                R_mug = _nominal_R(h_mug, cd["roll"])
                poses = [top_down(g + [0, 0, 0.10], yaw), top_down([g[0], g[1], grasp_z], yaw),
                         top_down(p_lift, yaw), top_down(p_lift, cd["h_lift"] + yaw - cd["a_out"]),
                         geo.make_T(_nominal_R(_heading(cd["h_lift"]), cd["roll"]), p_lift),
                         geo.make_T(R_mug, [mug[0], mug[1], MUG_H + 0.04 + cd["hang"]]),
                         geo.make_T(R_mug, [mug[0], mug[1], MUG_FLOOR + 0.006 + cd["hang"]])]
                cd["score"] = _panda_path_score(env, poses) - 0.05 * abs(cd["turn"])
        else:
            for cd in cands:
                cd["score"] = -abs(cd["turn"]) - 0.01 * cd["roll"]
        best = max(cands, key=lambda cd: cd["score"])
        self.last_plan = best  # the chosen grasp end, side and roll (for debugging)
        sgn, side, roll, turn = best["sgn"], best["side"], best["roll"], best["turn"]
        far_end, grasp, yaw, h_lift = best["far_end"], best["grasp"], best["yaw"], best["h_lift"]
        p_lift = np.array([grasp[0], grasp[1], LIFT_Z])

        def held(env):
            """Tube axis (grasp -> far end) and far end point, in the ee frame."""
            T_ee, T_t = env.ee_T(), env.body_T("tube")
            u = -sgn * T_t[:3, 0]
            bottom = T_t[:3, 3] + far_end * T_t[:3, 0]
            R = T_ee[:3, :3]
            return R.T @ u, R.T @ (bottom - T_ee[:3, 3])

        def upright_R(env, heading):
            """Gripper pointing along ``heading``, corrected so that the held tube's axis is vertical."""
            u_e, b_e = held(env)
            R_nom = _nominal_R(heading, roll)
            return _rotate_onto(R_nom @ u_e, np.array([0.0, 0.0, -1.0])) @ R_nom, b_e

        def reorient(env):
            R, _ = upright_R(env, _heading(h_lift))
            return geo.make_T(R, p_lift)

        def over_mug(height):
            def pose(env):
                mug = env.body_T("mug")[:3, 3]
                heading = _heading(float(np.arctan2(mug[1], mug[0])) + side * HEADING_OFFSET)
                R, b_e = upright_R(env, heading)
                bottom_des = np.array([mug[0], mug[1], height])
                return geo.make_T(R, bottom_des - R @ b_e)
            return pose

        cache = {}

        def stay(env):
            """Hold the pose the hand had when the release began (the tube no longer moves with it)."""
            if "stay" not in cache:
                cache["stay"] = env.ee_T().copy()
            return cache["stay"]

        def retreat(env):
            T = stay(env).copy()
            T[:3, 3] += np.array([0, 0, 0.08])  # straight up: the open fingers slide off the tube top
            return T

        return WaypointExpert([
            Waypoint(top_down(grasp + [0, 0, 0.10], yaw), 0.0, speed=0.3, pos_tol=0.01, name="above tube"),
            Waypoint(top_down([grasp[0], grasp[1], grasp_z], yaw), 0.0, speed=0.12, name="descend"),
            Waypoint(top_down([grasp[0], grasp[1], grasp_z], yaw), 1.0, hold=8, name="close"),
            Waypoint(top_down(p_lift, yaw), 1.0, speed=0.2, pos_tol=0.01, name="lift"),
            Waypoint(top_down(p_lift, yaw + turn), 1.0, speed=0.1, angular_speed=1.0, pos_tol=0.01,
                     rot_tol=0.06, name="turn"),
            Waypoint(reorient, 1.0, speed=0.1, angular_speed=1.0, pos_tol=0.01, rot_tol=0.05, name="reorient"),
            Waypoint(over_mug(MUG_H + 0.04), 1.0, speed=0.2, angular_speed=1.0, pos_tol=0.01, rot_tol=0.06,
                     name="carry"),
            Waypoint(over_mug(MUG_H + 0.03), 1.0, speed=0.05, pos_tol=0.003, rot_tol=0.03, hold=5, name="align"),
            Waypoint(over_mug(MUG_FLOOR + 0.006), 1.0, speed=0.06, pos_tol=0.004, rot_tol=0.04, name="lower"),
            Waypoint(stay, 0.0, pos_tol=0.01, rot_tol=0.1, hold=10, name="release"),
            Waypoint(retreat, 0.0, speed=0.15, pos_tol=0.01, name="retreat"),
        ])


def _slerp_T(T0: np.ndarray, T1: np.ndarray, s: float) -> np.ndarray:
    dr = geo.matrix_to_axis_angle(T1[:3, :3] @ T0[:3, :3].T)
    return geo.make_T(geo.axis_angle_to_matrix(s * dr) @ T0[:3, :3], (1 - s) * T0[:3, 3] + s * T1[:3, 3])


def _panda_path_score(env: TaskEnv, poses: list[np.ndarray]) -> float:
    """Follow ``poses`` (straight segments) with the Panda's incremental IK from its current joints.

    Returns the smallest joint-limit margin along the way, or -1 when a pose is not reached (a
    joint limit or the workspace blocks the way)."""
    ik = env.controller.ik
    q = env.controller.joint_positions(env.data)
    T_prev = env.ee_T()
    margin = np.inf
    for T in poses:
        for k in range(1, 7):
            for _ in range(3):
                q, _ = ik.step(q, _slerp_T(T_prev, T, k / 6), max_dq=0.1)
            margin = min(margin, float(np.min(np.minimum(q - ik.q_min, ik.q_max - q))))
        for _ in range(10):
            q, err = ik.step(q, T, max_dq=0.1)
        if np.linalg.norm(err[:3]) > 0.01 or np.linalg.norm(err[3:]) > 0.05:
            return -1.0
        T_prev = T
    return margin


def _wrap(a: float) -> float:
    return float((a + np.pi) % (2 * np.pi) - np.pi)


TASK = InsertTube
