"""pour-seasoning: grab a seasoning container, pour its grains onto a plate, put it back upright.

Scene: an open-topped container (a bottom disc and a ring of overlapping wall boxes around a
12-gon, so it is hollow; the walls start 1 mm up so that only the disc stands on the table) with a
flat vertical tab handle on its side, holding 32 small spheres ("grains", radius 3 mm, 0.2 g each);
and a fixed plate (a thin disc with a 1.2 cm rim of boxes) on the table.  Container and plate
positions, and the container's yaw (its handle faces the robot within +-23 deg), are randomised
every reset; the grains start in layers inside the container.

Grain model: each grain is a free rigid sphere (free joint: it translates, rolls and spins) with
real sliding friction (condim 3) against the container, the other grains, the table and the plate
(friction coefficients: grain 0.5, container 0.6, plate 0.9, table 0.8; a pair uses the larger).
Grain contacts are stiff and critically damped (solref 5 ms, 1.0).  The plate geoms have condim 6
with a small rolling friction (0.3 mm), so grains that land on it stop rolling as real,
not-quite-round grains do; inside the container and between grains the contacts are condim 3.
No contact priorities, no slide joints, no welds.

Per-task solver settings (set in ``build`` on ``spec.option``; the scene default is elliptic cones
with impratio 10): pyramidal friction cones, impratio 1 (the MuJoCo default), Newton
solver with MuJoCo's default iterations (100) and tolerance (1e-8), and NOSLIP_ITERATIONS of the
noslip post-process: pyramidal cones at impratio 1 let a grip creep, and the container turned in the
pads under its own weight while poured, by up to 58 deg, until it fell out (a learnt policy's trial:
11 deg with them; the expert 30 of 30 either way, 69 -> 57 control steps/s).  A pile of 32 free
frictional grains is much more expensive with elliptic cones: measured with the Panda expert on
the same seeds, 36 control steps/s (elliptic, impratio 10), 57 (elliptic, impratio 1), 105-123
(pyramidal, depending on the load of the shared 2-core machine).  The grains are added top layer
first (the sparse Newton factorisation eliminates the last bodies first) and the container walls
do not touch the table (48 fewer contacts) -- both only for speed.

Variants: ``shaker`` (tall narrow: outer radius 2.2 cm, 12 cm tall) and ``jar`` (short wide: outer
radius 3.0 cm, 8 cm tall).

Subtask detectors (real simulation state):
- Grab:  the container is touched by both fingers and its bottom is more than 2 cm above the table.
- Move:  still grasped, the container's centre is horizontally within the plate radius of the
         plate centre and its bottom is more than 3 cm above the plate.
- Pour:  the container is tilted by more than 60 deg from upright and at least half of the grains
         rest on the plate (inside its rim radius, within 3 cm above its top, slower than 0.15 m/s)
         -- the task's success criterion.
- Place: the container is released (no finger touches it), upright (tilt < 15 deg), touching the
         table, and at least half of the grains are still on the plate.

The expert grasps the handle from above (fingers closing across the tab, so the palm stays clear of
the opening), lifts the container, carries it over the plate, pours by pitching the hand back by
110 deg about the finger axis (the mouth tips forward and down, the lip ~9 cm above the plate),
turns it upright again, sets it down where it was and releases.
``particles_on_plate(env)`` reports (grains on the plate, grains in total).
"""

from __future__ import annotations

import mujoco
import numpy as np

from egoshot import geometry as geo
from egoshot.sim.env import Task, TaskEnv
from egoshot.sim.expert import Waypoint, WaypointExpert, top_down

CONTAINERS = {  # variant -> (outer radius, height, mass) in m, m, kg
    "shaker": (0.022, 0.12, 0.07),
    "jar": (0.030, 0.08, 0.08),
}
WALL_HALF_T = 0.002  # wall half thickness
BOTTOM_HALF_T = 0.003
WALL_LIFT = 0.001  # the walls start 1 mm up, on the bottom disc's rim: only the disc touches the table
N_SIDES = 12
HANDLE_LEN = 0.03  # radial length of the tab handle (from the wall outward)
HANDLE_HALF_T = 0.004  # half thickness (what the fingers close across)
HANDLE_ABOVE = 0.01  # the tab rises this far above the rim
N_GRAINS = 32
GRAIN_R = 0.003
GRAIN_MASS = 0.0002  # 1.8 g/cm^3, like salt crystals
GRAIN_FRICTION = [0.5, 0.005, 0.0001]  # sliding, torsional, rolling (rolling unused: condim 3)
GRAIN_SOLREF = [0.005, 1.0]  # stiff, critically damped contacts (2.5 physics steps)
CONTAINER_FRICTION = [0.6, 0.005, 0.0001]
PLATE_FRICTION = [0.9, 0.005, 0.0003]  # with condim 6: rolling resistance stops poured grains
PLATE_R = 0.09  # inner (usable) radius
PLATE_HALF_T = 0.004
RIM_H = 0.012
POUR_TILT = np.deg2rad(110.0)
LIP_ABOVE_PLATE = 0.09  # height of the pouring lip above the plate
CONTAINER_COLOR = [0.85, 0.35, 0.15, 1]
PLATE_COLOR = [0.93, 0.93, 0.9, 1]
GRAIN_COLOR = [0.25, 0.2, 0.15, 1]
NOSLIP_ITERATIONS = 3


def _grain_layout(inner_r: float) -> np.ndarray:
    """Grain centres (container frame): hexagonal layers inside the container's inner radius."""
    spacing = 2 * GRAIN_R + 0.0008
    rmax = inner_r - GRAIN_R - 0.001
    pts = []
    n = int(np.ceil(rmax / spacing)) + 1
    for layer in range(40):
        off = (spacing / 2, spacing / (2 * np.sqrt(3))) if layer % 2 else (0.0, 0.0)
        z = BOTTOM_HALF_T * 2 + GRAIN_R + 0.0005 + layer * (spacing + 0.0005)
        for i in range(-n, n + 1):
            for j in range(-n, n + 1):
                x = spacing * (i + 0.5 * j) + off[0]
                y = spacing * (np.sqrt(3) / 2 * j) + off[1]
                if np.hypot(x, y) <= rmax:
                    pts.append((x, y, z))
                    if len(pts) == N_GRAINS:
                        # Top layer first: the sparse Newton solver eliminates the last bodies
                        # first, and the top grains touch the fewest others (less fill-in).
                        return np.array(pts)[::-1]
    raise ValueError("container too small for the grains")


def _grip_point(variant: str) -> np.ndarray:
    """Where the TCP holds the handle, in the container frame (handle on the -x side)."""
    R, H, _ = CONTAINERS[variant]
    return np.array([-(R + HANDLE_LEN / 2), 0.0, H + HANDLE_ABOVE - 0.035])


class PourSeasoning(Task):
    name = "pour-seasoning"
    subtasks = ("Grab", "Move", "Pour", "Place")
    variants = tuple(CONTAINERS)
    objects = ("container", "plate")
    max_steps = 700
    human_steps = 500
    description = "Grab a seasoning container, pour its grains onto a plate, then place it back upright."

    # -- scene ---------------------------------------------------------------------------------
    def build(self, spec: mujoco.MjSpec, variant: str) -> None:
        R, H, mass = CONTAINERS[variant]
        # Per-task solver settings (the scene default is elliptic cones with impratio 10): a pile
        # of free, frictional grains is several times cheaper to solve with pyramidal cones;
        # impratio back to the MuJoCo default.  Newton solver, default iterations and tolerance.
        spec.option.cone = mujoco.mjtCone.mjCONE_PYRAMIDAL
        spec.option.impratio = 1.0
        spec.option.noslip_iterations = NOSLIP_ITERATIONS  # a grip that holds, not creeps
        box, cyl, sph = mujoco.mjtGeom.mjGEOM_BOX, mujoco.mjtGeom.mjGEOM_CYLINDER, mujoco.mjtGeom.mjGEOM_SPHERE
        c = spec.worldbody.add_body(name="container", pos=[0.5, -0.1, 0.0])
        c.add_freejoint(name="container_free")
        fr = CONTAINER_FRICTION
        c.add_geom(name="container_bottom", type=cyl, size=[R, BOTTOM_HALF_T, 0], pos=[0, 0, BOTTOM_HALF_T],
                   mass=0.25 * mass, rgba=CONTAINER_COLOR, friction=fr)
        apothem = R - WALL_HALF_T
        side_half = R * np.tan(np.pi / N_SIDES) + WALL_HALF_T  # overlap at the corners: no gaps
        for k in range(N_SIDES):
            a = 2 * np.pi * (k + 0.5) / N_SIDES  # no wall face centred on the handle (+-x)
            c.add_geom(name=f"container_wall{k}", type=box, size=[WALL_HALF_T, side_half, (H - WALL_LIFT) / 2],
                       pos=[apothem * np.cos(a), apothem * np.sin(a), (H + WALL_LIFT) / 2],
                       quat=[np.cos(a / 2), 0, 0, np.sin(a / 2)], mass=0.6 * mass / N_SIDES,
                       rgba=CONTAINER_COLOR, friction=fr)
        h_lo = 0.3 * H
        h_hi = H + HANDLE_ABOVE
        c.add_geom(name="container_handle", type=box, size=[HANDLE_LEN / 2 + 0.002, HANDLE_HALF_T, (h_hi - h_lo) / 2],
                   pos=[-(R + HANDLE_LEN / 2) + 0.002, 0, (h_hi + h_lo) / 2], mass=0.15 * mass,
                   rgba=CONTAINER_COLOR, friction=fr)
        layout = _grain_layout(R - 2 * WALL_HALF_T)
        for i, p in enumerate(layout):
            # Free rigid spheres with sliding friction against everything (condim 3).
            g = spec.worldbody.add_body(name=f"grain{i}", pos=[0.5 + p[0], -0.1 + p[1], p[2]])
            g.add_freejoint(name=f"grain{i}_free")
            g.add_geom(name=f"grain{i}_geom", type=sph, size=[GRAIN_R, 0, 0], mass=GRAIN_MASS,
                       rgba=GRAIN_COLOR, friction=GRAIN_FRICTION, condim=3, solref=GRAIN_SOLREF)
        plate = spec.worldbody.add_body(name="plate", pos=[0.45, 0.15, 0.0])
        plate.add_geom(name="plate_disc", type=cyl, size=[PLATE_R + 0.004, PLATE_HALF_T, 0],
                       pos=[0, 0, PLATE_HALF_T], rgba=PLATE_COLOR, friction=PLATE_FRICTION,
                       condim=6)  # grain-plate contacts get rolling friction (condim = max of the two)
        n_rim = 20
        rim_half = (PLATE_R + 0.006) * np.tan(np.pi / n_rim) + 0.002
        for k in range(n_rim):
            a = 2 * np.pi * k / n_rim
            plate.add_geom(name=f"plate_rim{k}", type=box, size=[0.003, rim_half, RIM_H / 2],
                           pos=[(PLATE_R + 0.003) * np.cos(a), (PLATE_R + 0.003) * np.sin(a), RIM_H / 2],
                           quat=[np.cos(a / 2), 0, 0, np.sin(a / 2)], rgba=PLATE_COLOR,
                           friction=PLATE_FRICTION, condim=6)

    def reset(self, env: TaskEnv, rng: np.random.Generator) -> None:
        while True:
            cont_xy = rng.uniform([0.45, -0.25], [0.60, -0.05])
            plate_xy = rng.uniform([0.38, 0.06], [0.50, 0.22])
            if np.linalg.norm(cont_xy - plate_xy) > 0.2:
                break
        yaw = np.arctan2(cont_xy[1], cont_xy[0]) + rng.uniform(-0.4, 0.4)  # handle toward the robot
        Rz = geo.axis_angle_to_matrix([0, 0, yaw])
        env.set_free_pose("container_free", geo.make_T(Rz, [*cont_xy, 0.0002]))
        layout = _grain_layout(CONTAINERS[env.variant][0] - 2 * WALL_HALF_T)
        for i, p in enumerate(layout):
            q = Rz @ p
            env.set_free_pose(f"grain{i}_free", geo.make_T(np.eye(3), [cont_xy[0] + q[0], cont_xy[1] + q[1],
                                                                       p[2] + 0.0002]))
        env.model.body("plate").pos[:2] = plate_xy

    # -- state ---------------------------------------------------------------------------------
    @staticmethod
    def _grain_ids(env: TaskEnv) -> np.ndarray:
        # The grains are consecutive bodies (built one after the other), each with one free joint.
        return env.model.body("grain0").id + np.arange(N_GRAINS)

    @staticmethod
    def grain_velocities(env: TaskEnv) -> np.ndarray:
        """(N, 3) linear velocities of the grains (world frame)."""
        adr = env.model.joint("grain0_free").dofadr[0]
        return env.data.qvel[adr:adr + 6 * N_GRAINS].reshape(N_GRAINS, 6)[:, :3]

    def particles_on_plate(self, env: TaskEnv) -> tuple[int, int]:
        """(grains resting on the plate, grains in total)."""
        ids = self._grain_ids(env)
        p = env.data.xpos[ids]
        plate = env.data.xpos[env.model.body("plate").id]
        top = plate[2] + 2 * PLATE_HALF_T
        inside = np.linalg.norm(p[:, :2] - plate[:2], axis=1) < PLATE_R
        on = (p[:, 2] > top) & (p[:, 2] < top + 0.03)
        speed = np.linalg.norm(self.grain_velocities(env), axis=1)
        return int(np.sum(inside & on & (speed < 0.15))), N_GRAINS

    @staticmethod
    def tilt(env: TaskEnv) -> float:
        """Angle (rad) between the container's axis and world up."""
        return float(np.arccos(np.clip(env.body_T("container")[2, 2], -1.0, 1.0)))

    def subtask_done(self, env: TaskEnv, index: int) -> bool:
        T = env.body_T("container")
        if index == 0:  # Grab
            return env.grasped("container") and T[2, 3] > 0.02
        if index == 1:  # Move
            H = CONTAINERS[env.variant][1]
            centre = T[:3, 3] + T[:3, 2] * (H / 2)
            plate = env.body_T("plate")[:3, 3]
            top = plate[2] + 2 * PLATE_HALF_T
            return (env.grasped("container") and np.linalg.norm(centre[:2] - plate[:2]) < PLATE_R
                    and T[2, 3] > top + 0.03)
        n_on, n = self.particles_on_plate(env)
        if index == 2:  # Pour
            return self.tilt(env) > np.deg2rad(60) and n_on >= 0.5 * n
        # Place
        released = not env.finger_contact("container")
        return (released and self.tilt(env) < np.deg2rad(15) and env.touching("container", "table")
                and n_on >= 0.5 * n)

    # -- expert --------------------------------------------------------------------------------
    def expert(self, env: TaskEnv) -> WaypointExpert:
        R, H, _ = CONTAINERS[env.variant]
        Tc = env.body_T("container")
        yaw = float(np.arctan2(Tc[1, 0], Tc[0, 0]))  # container x: from the handle to the centre
        grip = Tc[:3, :3] @ _grip_point(env.variant) + Tc[:3, 3]
        Rg = top_down(grip, yaw)[:3, :3]
        plate = env.body_T("plate")[:3, 3].copy()
        # Pour: pitch the hand back about the finger axis (ee y), tipping the mouth forward.
        R_pour = Rg @ geo.axis_angle_to_matrix([0, -POUR_TILT, 0])
        T_ee_c = geo.invert(geo.make_T(Rg, grip)) @ Tc  # container in the hand (nominal grasp)
        lip_ee = (T_ee_c @ np.array([R, 0, H, 1.0]))[:3]
        lip = R_pour @ lip_ee  # lip relative to the TCP while pouring
        back = np.array([np.cos(yaw), np.sin(yaw), 0.0])
        lip_target = plate + [0, 0, 2 * PLATE_HALF_T + LIP_ABOVE_PLATE] - 0.015 * back
        over = lip_target - lip
        carry_z = max(over[2], grip[2] + 0.10)
        lifted = grip + [0, 0, carry_z - grip[2]]
        over_hi = over + [0, 0, carry_z - over[2]]
        place = grip + [0, 0, 0.003]
        T = geo.make_T
        return WaypointExpert([
            Waypoint(T(Rg, grip + [0, 0, 0.08]), 0.0, speed=0.3, pos_tol=0.01, rot_tol=0.1, name="above handle"),
            Waypoint(T(Rg, grip), 0.0, speed=0.15, name="descend"),
            Waypoint(T(Rg, grip), 1.0, hold=8, name="close"),
            Waypoint(T(Rg, lifted), 1.0, speed=0.2, pos_tol=0.01, name="lift"),
            Waypoint(T(Rg, over_hi), 1.0, speed=0.25, pos_tol=0.01, name="carry"),
            Waypoint(T(Rg, over), 1.0, speed=0.15, pos_tol=0.005, name="over plate"),
            Waypoint(T(R_pour, over), 1.0, speed=0.1, angular_speed=1.2, rot_tol=0.05, hold=30, name="pour"),
            Waypoint(T(Rg, over), 1.0, speed=0.1, angular_speed=1.5, rot_tol=0.05, name="upright"),
            Waypoint(T(Rg, over_hi), 1.0, speed=0.2, pos_tol=0.01, name="raise"),
            Waypoint(T(Rg, lifted), 1.0, speed=0.25, pos_tol=0.01, name="carry back"),
            Waypoint(T(Rg, place), 1.0, speed=0.12, name="lower"),
            Waypoint(T(Rg, place), 0.0, hold=8, name="release"),
            Waypoint(T(Rg, place + [0, 0, 0.08]), 0.0, speed=0.2, pos_tol=0.01, name="retreat"),
        ])


TASK = PourSeasoning
