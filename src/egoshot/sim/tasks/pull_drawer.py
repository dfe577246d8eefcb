"""pull-drawer: pull out the drawer under a cabinet shelf, then put an object from the table into it.

Scene: a cabinet (a fixed body built from boxes: plinth, side walls, back wall, a shelf over the drawer
and a top board, 26 x 28 x 22 cm) stands on the table facing the robot (its front looks along its
local -x).  Its lower compartment holds a drawer (a box with a front panel, its own body) on a slide
joint ``drawer_slide`` (0 closed .. 0.2 m open along the cabinet's -x) with viscous damping, dry
friction (frictionloss) and armature, like a wooden drawer on runners; drawer-cabinet contacts are
excluded (the joint is the runner).  The drawer front carries a pull tab (``drawer_handle``: a 1.2 cm
thick fin standing 7 cm out of the panel), grasped top-down with the fingers closing across it so the
hand stays clear in front of the cabinet.  Each reset the cabinet is placed at x 0.72..0.78,
|y| < 0.1 with a yaw of +-20 deg about facing the robot base, and the object (``part``) lies on the
table beside the cabinet (never in front of the drawer; room left for the 19 cm palm) at a random
rotation about the table normal.

Variants (the object, a free body, friction 1.0, held by friction only):
  wheel        a short cylinder lying flat, 6 cm across, 2.5 cm thick, 60 g
  block        a box-shaped part, 6 x 4 x 4 cm, 80 g
  small-wheel  a cylinder 4.6 cm across, 2.4 cm thick, 40 g
  bracket      an L-shaped part: a 6.4 x 3.2 x 1.2 cm base plate with a 4.4 cm upright flange, 60 g

Subtasks (judged on the simulation state):
  Reach  the tool centre point is within 3 cm of the tab's grasp point, or a finger touches the tab.
  Pull   the drawer slide is open by at least 0.12 m.
  Leave  no finger touches the tab, the tool centre point is more than 5 cm from its grasp point, and
         the drawer is still open by at least 0.12 m.
  Grab   the object is held between both fingers and lifted at least 2 cm above its resting height.
  Place  the object's centre lies inside the drawer box (within its inner walls, in the drawer frame),
         the object touches the drawer's bottom plate, and neither finger touches it.

Expert: top-down grasp of the tab (ee x along the cabinet's x), a straight pull of 0.17 m along the
slide, release and lift, then a top-down grasp of the object (across the block's and bracket's short
side; the wheels with the palm parallel to the cabinet's side), a carry above the cabinet top with the
palm turned parallel to the drawer front, and a release just above the drawer bottom.  Its yaws are
fixed when first needed, from the Panda's actual joint 7, so that no turn runs into a joint limit.

Physics notes: multi-contact CCD is enabled (a flat cylinder on a box otherwise gets one contact and
sinks ~9 mm), and the object and drawer geoms use a 6 ms contact time constant (stiffer than the
default) so a part dropped into the drawer does not sink into its bottom.
"""

from __future__ import annotations

import mujoco
import numpy as np

from egoshot import geometry as geo
from egoshot.sim.env import Task, TaskEnv
from egoshot.sim.expert import Waypoint, WaypointExpert, top_down, wrap_grasp_yaw

BOX = mujoco.mjtGeom.mjGEOM_BOX
CYL = mujoco.mjtGeom.mjGEOM_CYLINDER

# Cabinet (local frame: origin at the centre of its footprint on the table, -x = front).
CAB_DEPTH, CAB_WIDTH, CAB_HEIGHT = 0.26, 0.28, 0.22
WALL = 0.015
PLINTH_H = 0.04  # the drawer compartment starts above the plinth
SHELF_Z = 0.145  # underside of the shelf above the drawer
CAB_COLOR = [0.55, 0.38, 0.24, 1]

# Drawer (local frame: origin at the front-bottom-centre of the drawer box, same axes as the cabinet).
DRAWER_LEN = 0.22  # box length along x
DRAWER_HALF_W = 0.12  # outer half width of the box
DRAWER_WALL = 0.008
DRAWER_FLOOR = 0.012  # top of the drawer bottom plate (drawer frame z)
DRAWER_WALL_H = 0.075  # top of the side walls (drawer frame z)
FRONT_T = 0.015  # thickness of the front panel (in front of the box, x in [-FRONT_T, 0])
FRONT_HALF_W, FRONT_H = 0.138, 0.098
DRAWER_RANGE = 0.2
DRAWER_COLOR = [0.85, 0.8, 0.68, 1]

# Handle: a pull tab (a fin standing out of the drawer front, in the cabinet's x-z plane) -- grasped
# top-down with the fingers closing across its thickness, the hand clear in front of the cabinet.
FIN_OUT, FIN_HALF_T, FIN_HALF_H = 0.07, 0.006, 0.02  # sticks out 7 cm, 1.2 cm thick, 4 cm tall
HANDLE_Z = 0.065
HANDLE_POS = np.array([-FRONT_T, 0.0, HANDLE_Z])  # handle body origin: on the panel face
GRASP_LOCAL = np.array([-0.052, 0.0, -FIN_HALF_H + 0.009])  # where the tool centre point goes (handle frame)

PULL_OPEN = 0.17  # how far the expert pulls
OPEN_THRESHOLD = 0.12  # the Pull detector

PART_FRICTION = [1.0, 0.01, 0.0005]
PARTS = {  # variant -> description
    "wheel": dict(kind="cyl", r=0.030, h=0.0125, mass=0.06),
    "block": dict(kind="box", half=(0.03, 0.02, 0.02), mass=0.08),
    "small-wheel": dict(kind="cyl", r=0.023, h=0.012, mass=0.04),
    "bracket": dict(kind="bracket", mass=0.06),
}
# Bracket geometry (part frame: origin at the middle of the base plate's bottom face).
BRACKET_PLATE = (0.032, 0.016, 0.006)  # half sizes
BRACKET_FLANGE = (0.006, 0.016, 0.022)  # half sizes, at the +x end of the plate


def part_half_height(variant: str) -> float:
    p = PARTS[variant]
    if p["kind"] == "cyl":
        return p["h"]
    if p["kind"] == "box":
        return p["half"][2]
    return BRACKET_FLANGE[2]  # the flange's top is the highest point (part origin at its bottom)


class PullDrawer(Task):
    name = "pull-drawer"
    subtasks = ("Reach", "Pull", "Leave", "Grab", "Place")
    variants = tuple(PARTS)
    objects = ("part", "cabinet", "drawer")
    max_steps = 800
    human_steps = 450
    description = "Pull out the drawer under a cabinet shelf, pick the object on the table, put it in the drawer."

    # -- scene ---------------------------------------------------------------------------------
    def build(self, spec: mujoco.MjSpec, variant: str) -> None:
        world = spec.worldbody
        cab = world.add_body(name="cabinet", pos=[0.75, 0.0, 0.0])
        hx, hy = CAB_DEPTH / 2, CAB_WIDTH / 2
        fr = [0.7, 0.005, 0.0001]

        def board(name, x0, x1, y0, y1, z0, z1, **kw):
            cab.add_geom(name=name, type=BOX, size=[(x1 - x0) / 2, (y1 - y0) / 2, (z1 - z0) / 2],
                         pos=[(x0 + x1) / 2, (y0 + y1) / 2, (z0 + z1) / 2], rgba=CAB_COLOR, friction=fr, **kw)

        board("cabinet_plinth", -hx, hx, -hy, hy, 0.0, PLINTH_H)
        board("cabinet_side_l", -hx, hx, hy - WALL, hy, PLINTH_H, CAB_HEIGHT)
        board("cabinet_side_r", -hx, hx, -hy, -hy + WALL, PLINTH_H, CAB_HEIGHT)
        board("cabinet_back", hx - WALL, hx, -hy + WALL, hy - WALL, PLINTH_H, CAB_HEIGHT)
        board("cabinet_shelf", -hx, hx - WALL, -hy + WALL, hy - WALL, SHELF_Z, SHELF_Z + WALL)
        board("cabinet_top", -hx, hx, -hy, hy, CAB_HEIGHT - WALL, CAB_HEIGHT)

        # The drawer is a separate world child (so its point cloud is its own); reset moves it with the
        # cabinet.  The slide is damped and has dry friction, like a wooden drawer on runners.
        drawer = world.add_body(name="drawer", pos=[0.75 - hx, 0.0, PLINTH_H + 0.003])
        drawer.add_joint(name="drawer_slide", type=mujoco.mjtJoint.mjJNT_SLIDE, axis=[-1, 0, 0],
                         range=[0.0, DRAWER_RANGE], damping=6.0, frictionloss=1.5, armature=0.2)
        dfr = [0.8, 0.005, 0.0001]

        def dboard(name, x0, x1, y0, y1, z0, z1, mass):
            drawer.add_geom(name=name, type=BOX, size=[(x1 - x0) / 2, (y1 - y0) / 2, (z1 - z0) / 2],
                            pos=[(x0 + x1) / 2, (y0 + y1) / 2, (z0 + z1) / 2], rgba=DRAWER_COLOR,
                            friction=dfr, mass=mass, solref=[0.006, 1.0])

        w, L = DRAWER_HALF_W, DRAWER_LEN
        dboard("drawer_front", -FRONT_T, 0.0, -FRONT_HALF_W, FRONT_HALF_W, 0.0, FRONT_H, 0.25)
        dboard("drawer_bottom", 0.0, L, -w, w, 0.0, DRAWER_FLOOR, 0.2)
        dboard("drawer_side_l", 0.0, L, w - DRAWER_WALL, w, DRAWER_FLOOR, DRAWER_WALL_H, 0.08)
        dboard("drawer_side_r", 0.0, L, -w, -w + DRAWER_WALL, DRAWER_FLOOR, DRAWER_WALL_H, 0.08)
        dboard("drawer_back", L - DRAWER_WALL, L, -w + DRAWER_WALL, w - DRAWER_WALL, DRAWER_FLOOR,
               DRAWER_WALL_H, 0.06)
        handle = drawer.add_body(name="drawer_handle", pos=HANDLE_POS.tolist())
        handle.add_geom(name="handle_fin", type=BOX, size=[FIN_OUT / 2, FIN_HALF_T, FIN_HALF_H],
                        pos=[-FIN_OUT / 2, 0, 0], rgba=[0.25, 0.25, 0.28, 1], mass=0.03,
                        friction=[1.0, 0.01, 0.0001])
        spec.add_exclude(bodyname1="cabinet", bodyname2="drawer")
        spec.add_exclude(bodyname1="cabinet", bodyname2="drawer_handle")

        # The object.
        p = PARTS[variant]
        part = world.add_body(name="part", pos=[0.45, -0.25, 0.03])
        part.add_freejoint(name="part_free")
        col = [0.2, 0.45, 0.75, 1]
        # Stiffer contacts than MuJoCo's default (20 ms time constant): a dropped part does not sink
        # millimetres into the drawer bottom.
        common = dict(friction=PART_FRICTION, condim=4, rgba=col, solref=[0.006, 1.0])
        if p["kind"] == "cyl":
            part.add_geom(name="part_geom", type=CYL, size=[p["r"], p["h"], 0], mass=p["mass"], **common)
        elif p["kind"] == "box":
            part.add_geom(name="part_geom", type=BOX, size=list(p["half"]), mass=p["mass"], **common)
        else:
            vp = np.prod(BRACKET_PLATE)
            vf = np.prod(BRACKET_FLANGE)
            part.add_geom(name="part_plate", type=BOX, size=list(BRACKET_PLATE), pos=[0, 0, BRACKET_PLATE[2]],
                          mass=p["mass"] * vp / (vp + vf), **common)
            part.add_geom(name="part_flange", type=BOX, size=list(BRACKET_FLANGE),
                          pos=[BRACKET_PLATE[0] - BRACKET_FLANGE[0], 0, BRACKET_FLANGE[2]],
                          mass=p["mass"] * vf / (vp + vf), **common)

    # -- randomisation -------------------------------------------------------------------------
    def reset(self, env: TaskEnv, rng: np.random.Generator) -> None:
        cab_xy = rng.uniform([0.72, -0.10], [0.78, 0.10])
        # Facing the robot, +-20 deg about the direction from the robot base.
        yaw = np.arctan2(cab_xy[1], cab_xy[0]) + rng.uniform(-np.deg2rad(20), np.deg2rad(20))
        R = geo.axis_angle_to_matrix([0, 0, yaw])
        q = geo.matrix_to_quat(R)
        env.model.body("cabinet").pos[:] = [*cab_xy, 0.0]
        env.model.body("cabinet").quat[:] = q
        front = R @ np.array([-CAB_DEPTH / 2, 0.0, 0.0])
        env.model.body("drawer").pos[:] = [cab_xy[0] + front[0], cab_xy[1] + front[1], PLINTH_H + 0.003]
        env.model.body("drawer").quat[:] = q
        # The object: beside the cabinet and clear of the drawer's path when open.
        # Beside the cabinet, never in front of the drawer (the arm reaching there would hit the open
        # drawer), with room for the 19 cm palm.
        for _ in range(5000):
            xy = rng.uniform([0.32, -0.32], [0.62, 0.32])
            local = R[:2, :2].T @ (xy - cab_xy)
            if abs(local[1]) > CAB_WIDTH / 2 + 0.10 or local[0] > CAB_DEPTH / 2 + 0.08:
                break
        else:
            raise RuntimeError("pull-drawer: no free spot for the object")
        part_yaw = rng.uniform(-np.pi, np.pi)
        z = part_half_height(env.variant) if PARTS[env.variant]["kind"] != "bracket" else 0.0
        T = geo.make_T(geo.axis_angle_to_matrix([0, 0, part_yaw]), [*xy, z + 0.001])
        env.set_free_pose("part_free", T)

    # -- state helpers -------------------------------------------------------------------------
    @staticmethod
    def handle_grasp_point(env: TaskEnv) -> np.ndarray:
        T = env.body_T("drawer_handle")
        return T[:3, 3] + T[:3, :3] @ GRASP_LOCAL

    @staticmethod
    def drawer_open(env: TaskEnv) -> float:
        return env.joint_q("drawer_slide")

    def part_in_drawer(self, env: TaskEnv) -> bool:
        T_d = env.body_T("drawer")
        p = geo.invert(T_d)[:3, :3] @ (env.body_T("part")[:3, 3] - T_d[:3, 3])
        inner_w = DRAWER_HALF_W - DRAWER_WALL
        return (0.0 < p[0] < DRAWER_LEN - DRAWER_WALL and abs(p[1]) < inner_w
                and DRAWER_FLOOR - 0.005 < p[2] < DRAWER_WALL_H)

    def subtask_done(self, env: TaskEnv, index: int) -> bool:
        if index == 0:  # Reach
            d = np.linalg.norm(env.ee_T()[:3, 3] - self.handle_grasp_point(env))
            return d < 0.03 or env.finger_contact("drawer_handle")
        if index == 1:  # Pull
            return self.drawer_open(env) >= OPEN_THRESHOLD
        if index == 2:  # Leave
            d = np.linalg.norm(env.ee_T()[:3, 3] - self.handle_grasp_point(env))
            return (not env.finger_contact("drawer_handle") and d > 0.05
                    and self.drawer_open(env) >= OPEN_THRESHOLD)
        part_z = env.body_T("part")[2, 3]
        if index == 3:  # Grab
            rest = part_half_height(env.variant) if PARTS[env.variant]["kind"] != "bracket" else 0.0
            return env.grasped("part") and part_z > rest + 0.02
        # Place
        return (self.part_in_drawer(env) and self._on_drawer_bottom(env)
                and not env.finger_contact("part"))

    @staticmethod
    def _on_drawer_bottom(env: TaskEnv) -> bool:
        """A contact between the part and the drawer's bottom plate (not merely a side wall)."""
        m, d = env.model, env.data
        part, bottom = m.body("part").id, m.geom("drawer_bottom").id
        for c in d.contact[: d.ncon]:
            g1, g2 = c.geom1, c.geom2
            if (g1 == bottom and m.geom_bodyid[g2] == part) or (g2 == bottom and m.geom_bodyid[g1] == part):
                return True
        return False

    # -- expert --------------------------------------------------------------------------------
    def expert(self, env: TaskEnv) -> WaypointExpert:
        T_cab = env.body_T("cabinet")
        fwd = T_cab[:3, 0]  # into the cabinet
        yaw_cab = np.arctan2(fwd[1], fwd[0])
        # Handle grasp: top-down on the pull tab, ee x along the cabinet's x, the fingers closing across
        # the tab; then a straight pull along the slide.
        g0 = self.handle_grasp_point(env)
        T = lambda p: top_down(p, yaw_cab)
        pre = g0 + [0, 0, 0.10]
        pulled = g0 - fwd * PULL_OPEN
        back = pulled + [0, 0, 0.10]
        swing = [
            Waypoint(T(pre), 0.0, speed=0.3, pos_tol=0.006, name="above handle"),
        ]

        # The object grasp.
        T_part = env.body_T("part")
        part = T_part[:3, 3].copy()
        pv = PARTS[env.variant]
        if pv["kind"] == "cyl":
            yaw = wrap_grasp_yaw(yaw_cab + np.pi / 2)  # the palm's long side along the cabinet's side
            grasp_z = part[2] - 0.003
            hold_above_floor = pv["h"]
        elif pv["kind"] == "box":
            ax = T_part[:3, 0]
            yaw = wrap_grasp_yaw(np.arctan2(ax[1], ax[0]))
            grasp_z = part[2] + 0.0
            hold_above_floor = pv["half"][2]
        else:  # bracket: across its width, at the plate/flange corner
            ax = T_part[:3, 0]
            yaw = wrap_grasp_yaw(np.arctan2(ax[1], ax[0]))
            part = part + ax * (BRACKET_PLATE[0] - 0.016)
            grasp_z = part[2] + 0.008
            hold_above_floor = 0.008
        T_d = env.body_T("drawer")
        floor_z = T_d[2, 3] + DRAWER_FLOOR
        # Centre of the exposed part of the open drawer (drawer frame x in 0..PULL_OPEN).
        place = T_d[:3, 3] + T_d[:3, :3] @ np.array([0.085, 0.0, 0.0]) - fwd * PULL_OPEN
        place_z = floor_z + hold_above_floor + 0.01
        carry_z = 0.27

        # Yaw bookkeeping.  The later yaws are chosen when they are first needed,
        # from the actual joint 7: the grasp-equivalent (mod pi) turn that keeps joint 7 in its range.
        # Every turn gets a halfway waypoint so the controller never meets the 180-deg ambiguity.
        yaw_up = yaw_cab
        part_yaw = _YawPlan(yaw, part[:2])
        place_yaw = _YawPlan(yaw_cab, place[:2])
        above = np.array([*part[:2], carry_z])  # stay above the cabinet top until over the part
        over = np.array([*place[:2], carry_z])
        td = lambda p, plan: (lambda env: top_down(p, plan(env)))
        return WaypointExpert(swing + [
            Waypoint(T(g0), 0.0, speed=0.12, pos_tol=0.004, name="descend to handle"),
            Waypoint(T(g0), 1.0, hold=8, name="grip handle"),
            Waypoint(T(pulled), 1.0, speed=0.1, pos_tol=0.006, name="pull"),
            Waypoint(T(pulled), 0.0, hold=8, name="release handle"),
            Waypoint(T(back), 0.0, speed=0.15, pos_tol=0.01, name="lift off"),
            Waypoint(top_down([*back[:2], carry_z], yaw_up), 0.0, speed=0.3, pos_tol=0.02, rot_tol=0.15, name="up"),
            Waypoint(_HalfTurn(above, part_yaw), 0.0, speed=0.35, pos_tol=0.04, rot_tol=0.25, name="turn"),
            Waypoint(td(above, part_yaw), 0.0, speed=0.35, pos_tol=0.01, name="above part"),
            Waypoint(td([*part[:2], grasp_z + 0.05], part_yaw), 0.0, speed=0.3, pos_tol=0.01, name="down to part"),
            Waypoint(td([*part[:2], grasp_z], part_yaw), 0.0, speed=0.12, name="descend"),
            Waypoint(td([*part[:2], grasp_z], part_yaw), 1.0, hold=8, name="close"),
            Waypoint(td([*part[:2], carry_z], part_yaw), 1.0, speed=0.2, pos_tol=0.015, name="lift"),
            Waypoint(_HalfTurn(over, place_yaw), 1.0, speed=0.25, pos_tol=0.04, rot_tol=0.25, name="carry turn"),
            Waypoint(td(over, place_yaw), 1.0, speed=0.25, pos_tol=0.01, name="carry"),
            Waypoint(td([*place[:2], place_z], place_yaw), 1.0, speed=0.12, pos_tol=0.005, name="lower"),
            Waypoint(td([*place[:2], place_z], place_yaw), 0.0, hold=8, name="release"),
            Waypoint(td(over, place_yaw), 0.0, speed=0.2, pos_tol=0.01, name="retreat"),
        ])


def _wrap(a: float) -> float:
    return (a + np.pi) % (2 * np.pi) - np.pi


def _ee_yaw(env: TaskEnv) -> float:
    x = env.ee_T()[:3, 0]
    return float(np.arctan2(x[1], x[0]))


class _YawPlan:
    """A top-down yaw (the equivalent of ``yaw_mod_pi`` mod pi) fixed the first time it is asked for.

    It starts from the current ee yaw and picks the turn that keeps the Panda's joint 7 (which moves
    by about  d(base azimuth) - d(yaw)) well inside its +-2.9 rad range, preferring the smaller turn.
    """

    def __init__(self, yaw_mod_pi: float, xy):
        self.yaw_mod_pi, self.xy = yaw_mod_pi, np.asarray(xy, float)
        self.start = self.value = None

    def __call__(self, env: TaskEnv) -> float:
        if self.value is None:
            yaw_now = _ee_yaw(env)
            p = env.ee_T()[:3, 3]
            d_az = _wrap(np.arctan2(self.xy[1], self.xy[0]) - np.arctan2(p[1], p[0]))
            q7 = float(env.controller.joint_positions(env.data)[6]) if env.robot_kind == "panda" else 0.0
            best, best_cost = 0.0, np.inf
            for k in range(-2, 3):
                turn = _wrap(self.yaw_mod_pi + k * np.pi - yaw_now)
                q7_end = q7 + d_az - turn
                cost = abs(turn) + (0.0 if abs(q7_end) < 2.3 else 10.0 + abs(q7_end))
                if env.robot_kind == "panda":  # the branch through the middle must stay in range too
                    cost += 0.0 if abs(q7 + 0.5 * (d_az - turn)) < 2.6 else 10.0
                if cost < best_cost:
                    best, best_cost = turn, cost
            self.start, self.value = yaw_now, yaw_now + best
        return self.value


class _HalfTurn:
    """Pose callable: halfway (position and yaw) from where the ee is when first asked to ``target``."""

    def __init__(self, target, plan: _YawPlan):
        self.target, self.plan, self.T = np.asarray(target, float), plan, None

    def __call__(self, env: TaskEnv) -> np.ndarray:
        if self.T is None:
            yaw = self.plan(env)
            p = env.ee_T()[:3, 3]
            self.T = top_down(0.5 * (p + self.target), 0.5 * (self.plan.start + yaw))
        return self.T


TASK = PullDrawer
