"""Manipulation primitives for pretraining: the simulated data D_s of the paper's appendix ("Simulation
Data"): reaching, grasping and placing simple objects, plus pulling and turning a mechanism.

These are not evaluation tasks (they are not in ``egoshot.sim.TASKS``): their demos only bootstrap the
coarse policies.  Each primitive is a ``Task`` with a scripted expert (waypoints from the privileged
state at reset, grasps top-down) and subtask detectors, so that an expert episode's success is measured,
not assumed.  ``objects[0]`` is always the interactive object: the one the gripper first closes on
(reach: the one it reaches for).

Scenes (the variant is the shape of the free object: box, cylinder or ellipsoid; in pull and rotate it
is the shape of the distractor standing by):
  reach   move the fingertips just above a target object.
  grasp   grasp an object and lift it.
  place   grasp an object and put it down on a target pad.
  pull    grasp the handle on top of a crate that slides on a rail and pull it toward the robot.
  rotate  grasp the round knob of a dial (a vertical hinge) and turn it by a quarter turn.

Every reset draws new sizes (shrinking geoms compiled at their largest size, so the compiled bounding
volumes stay conservative), masses and inertias from one density, colours, positions and yaws.
"""

from __future__ import annotations

from typing import ClassVar

import mujoco
import numpy as np

from egoshot import geometry as geo
from egoshot.sim.env import Task, TaskEnv
from egoshot.sim.expert import Waypoint, WaypointExpert, top_down, wrap_grasp_yaw

SHAPES = ("box", "cylinder", "ellipsoid")
GEOM_TYPES = {"box": mujoco.mjtGeom.mjGEOM_BOX, "cylinder": mujoco.mjtGeom.mjGEOM_CYLINDER,
              "ellipsoid": mujoco.mjtGeom.mjGEOM_ELLIPSOID}
# Half sizes (m) drawn per reset, (low, high) per MuJoCo size slot.  No side wider than 6 cm is
# grasped (the fingers open 8 cm) and nothing is taller than 7 cm (the palm clears it while grasping).
SIZES = {
    "box": ((0.015, 0.015, 0.015), (0.035, 0.03, 0.035)),
    "cylinder": ((0.015, 0.015, 0.0), (0.03, 0.035, 0.0)),
    "ellipsoid": ((0.018, 0.018, 0.015), (0.03, 0.03, 0.03)),
}
DENSITY = 400.0  # kg/m^3: wood-like
OBJECT_FRICTION = [1.0, 0.01, 0.001]
STIFF = [0.01, 1.0]  # contact time constant: stiffer than MuJoCo's default, little sinking
REGION = np.array([[0.38, -0.2], [0.62, 0.2]])  # where free objects stand: in reach of the Panda
SPACING = 0.15  # m between object centres: the 19 cm palm clears a neighbour when grasping
FAR = 0.15  # m: fingertip distances are capped here
LOW_START_Z = (0.03, 0.12)  # m: the fingertips' height over the table at a low start (``Primitive.start_pose``)
LOW_START_CLEAR = 0.16  # m: a low start's distance from every object's centre (the crate's corners are 14 cm out)
LIFT_OFF = 0.15  # m: the height a low start lifts to, straight up, before the primitive's first waypoint


def _distractor_shape(variant: str) -> str:
    return SHAPES[(SHAPES.index(variant) + 1) % len(SHAPES)]


def add_free_shape(spec: mujoco.MjSpec, name: str, shape: str) -> None:
    """A free body ``name`` with one geom ``{name}_geom``, built at the shape's largest size."""
    body = spec.worldbody.add_body(name=name, pos=[0.5, 0.0, 0.05])
    body.add_freejoint(name=f"{name}_free")
    body.add_geom(name=f"{name}_geom", type=GEOM_TYPES[shape], size=list(SIZES[shape][1]), mass=0.05,
                  friction=OBJECT_FRICTION, condim=6 if shape == "ellipsoid" else 4, solref=STIFF)


def draw_size(shape: str, rng: np.random.Generator) -> np.ndarray:
    lo, hi = (np.array(s) for s in SIZES[shape])
    size = rng.uniform(lo, hi)
    if shape == "ellipsoid":  # it rests on its shortest axis, the vertical one: stable on the table
        size[2] = min(size[2], size[:2].min())
    return size


def half_height(shape: str, size) -> float:
    return float(size[1] if shape == "cylinder" else size[2])


def _mass_and_inertia(shape: str, size) -> tuple[float, np.ndarray]:
    a, b, c = size
    if shape == "box":
        m = DENSITY * 8 * a * b * c
        return m, m / 3 * np.array([b * b + c * c, a * a + c * c, a * a + b * b])
    if shape == "cylinder":
        r, h = a, b
        m = DENSITY * np.pi * r * r * 2 * h
        side = m * (3 * r * r + 4 * h * h) / 12
        return m, np.array([side, side, m * r * r / 2])
    m = DENSITY * 4 / 3 * np.pi * a * b * c
    return m, m / 5 * np.array([b * b + c * c, a * a + c * c, a * a + b * b])


def set_shape(env: TaskEnv, geom: str, shape: str, size, rng: np.random.Generator, mass: float | None = None) -> None:
    """Give ``geom`` (its body's only solid geom, axis-aligned with it) a new size, colour, mass and inertia.

    Only shrinks: the geom was compiled at its largest size, so the broad phase's bounding volumes still
    contain it."""
    m = env.model
    g = m.geom(geom).id
    m.geom_size[g] = size
    m.geom_rgba[g] = [*rng.uniform(0.1, 0.95, 3), 1.0]
    b = m.geom_bodyid[g]
    own_mass, inertia = _mass_and_inertia(shape, size)
    scale = 1.0 if mass is None else mass / own_mass
    m.body_mass[b] = own_mass * scale
    m.body_inertia[b] = inertia * scale
    m.body_ipos[b] = m.geom_pos[g]
    m.body_iquat[b] = [1.0, 0.0, 0.0, 0.0]


def spread(rng: np.random.Generator, n: int, lo=REGION[0], hi=REGION[1], spacing: float = SPACING) -> np.ndarray:
    """n points in the box [lo, hi], pairwise at least ``spacing`` apart (rejection sampling)."""
    for _ in range(10000):
        xy = rng.uniform(lo, hi, size=(n, 2))
        gaps = np.linalg.norm(xy[:, None] - xy[None], axis=2) + np.eye(n)
        if gaps.min() >= spacing:
            return xy
    raise RuntimeError(f"no room for {n} objects {spacing} m apart")


def _yaw_T(yaw: float, p) -> np.ndarray:
    return geo.make_T(geo.axis_angle_to_matrix([0.0, 0.0, yaw]), p)


def body_yaw(env: TaskEnv, name: str) -> float:
    x = env.body_T(name)[:3, 0]
    return float(np.arctan2(x[1], x[0]))


def lift_waypoint(p, yaw: float, grip: float, height: float, name: str) -> Waypoint:
    """Straight up from p by ``height`` (m), holding the gripper command."""
    return Waypoint(top_down(np.asarray(p) + [0, 0, height], yaw), grip, speed=0.2, pos_tol=0.01, name=name)


def grasp_waypoints(p, yaw: float, approach: float = 0.10, rot_tol: float = 0.05) -> list[Waypoint]:
    """Above p, straight down to it and close: a top-down grasp with the tool centre point at p."""
    p = np.asarray(p, float)
    return [
        Waypoint(top_down(p + [0, 0, approach], yaw), 0.0, speed=0.3, pos_tol=0.01, name="above"),
        Waypoint(top_down(p, yaw), 0.0, speed=0.12, rot_tol=rot_tol, name="descend"),
        Waypoint(top_down(p, yaw), 1.0, hold=8, rot_tol=rot_tol, name="close"),
    ]


class Primitive(Task):
    """Shared by the primitives: free shapes redrawn at every reset, and what their experts ask of them."""

    variants = SHAPES
    max_steps = 300
    # Objects whose frame stays at its reset pose: a mechanism the gripper pulls or turns is tracked as
    # a fixed object (as extraction does), so the pull or turn shows in the gripper's trajectory.
    anchored: ClassVar[tuple[str, ...]] = ()

    def __init__(self, low_starts: float = 0.0):
        self.low_starts = low_starts  # the share of episodes starting low (``start_pose``)
        self.shape: dict[str, str] = {}  # free object -> its shape this episode
        self.size: dict[str, np.ndarray] = {}  # free object -> its half sizes this episode

    def place_free(self, env: TaskEnv, name: str, shape: str, xy, rng: np.random.Generator) -> None:
        """Redraw a free shape's size and colour and stand it at xy with a random yaw."""
        size = draw_size(shape, rng)
        set_shape(env, f"{name}_geom", shape, size, rng)
        self.shape[name], self.size[name] = shape, size
        env.set_free_pose(f"{name}_free", _yaw_T(rng.uniform(-np.pi, np.pi), [*xy, half_height(shape, size) + 0.001]))

    def top(self, env: TaskEnv, name: str) -> float:
        """Height of a free object's top (it stands upright)."""
        return float(env.body_T(name)[2, 3] + half_height(self.shape[name], self.size[name]))

    def grasp_pose(self, env: TaskEnv, name: str) -> tuple[np.ndarray, float]:
        """(tool centre point, yaw) of a top-down grasp across the object's shorter horizontal side, a
        little below its centre (its widest section), the fingertips clear of the table."""
        p = env.body_T(name)[:3, 3].copy()
        p[2] = max(p[2] - 0.004, 0.008)
        yaw = body_yaw(env, name)
        if self.shape[name] != "cylinder" and self.size[name][0] < self.size[name][1]:
            yaw += np.pi / 2  # the fingers close along ee y: put it along the short side
        return p, wrap_grasp_yaw(yaw)

    def rest_z(self, name: str) -> float:
        return half_height(self.shape[name], self.size[name])

    def start_pose(self, env: TaskEnv, rng: np.random.Generator) -> np.ndarray:
        """Home (a little varied), or in ``low_starts`` of the episodes low over the table, clear of the
        scene's objects, top-down at any yaw: where the previous step of a task lets go and this
        primitive takes over (pull-drawer's reach for its part starts at the drawer's tab; a member
        that only knew starts from home slid the open fingers sideways off the tab and dragged it)."""
        home = super().start_pose(env, rng)
        if not self.low_starts or rng.uniform() >= self.low_starts:
            return home
        mujoco.mj_forward(env.model, env.data)  # the objects' poses as reset just set them
        centres = np.array([env.body_T(o)[:2, 3] for o in self.objects])
        for _ in range(100):
            p = np.array([*rng.uniform(REGION[0], REGION[1]), rng.uniform(*LOW_START_Z)])
            if np.linalg.norm(centres - p[:2], axis=1).min() > LOW_START_CLEAR:
                return top_down(p, rng.uniform(-np.pi / 2, np.pi / 2))
        return home

    def expert(self, env: TaskEnv) -> WaypointExpert:
        """The primitive's waypoints, after a lift straight up to LIFT_OFF from a low start."""
        T = env.ee_T()
        if T[2, 3] >= LIFT_OFF - 0.01:
            return WaypointExpert(self.waypoints(env))
        lift = lift_waypoint(T[:3, 3], np.arctan2(T[1, 0], T[0, 0]), 0.0, LIFT_OFF - T[2, 3], "lift off")
        return WaypointExpert([lift] + self.waypoints(env))

    def waypoints(self, env: TaskEnv) -> list[Waypoint]:
        raise NotImplementedError

    def free_spot(self, env: TaskEnv, rng: np.random.Generator, keep_out) -> np.ndarray:
        """A spot in REGION outside ``keep_out(xy) -> bool`` (a mechanism's footprint and path)."""
        for _ in range(10000):
            xy = rng.uniform(REGION[0] - [0.05, 0.05], REGION[1] + [0.05, 0.05])
            if not keep_out(xy):
                return xy
        raise RuntimeError(f"{self.name}: no free spot for the distractor")


class ObjectScene(Primitive):
    """A free object of the variant's shape (``objects[0]``) and a distractor of another shape."""

    def build(self, spec: mujoco.MjSpec, variant: str) -> None:
        add_free_shape(spec, self.objects[0], variant)
        add_free_shape(spec, "distractor", _distractor_shape(variant))

    def reset(self, env: TaskEnv, rng: np.random.Generator) -> None:
        xy = spread(rng, 2)
        self.place_free(env, self.objects[0], env.variant, xy[0], rng)
        self.place_free(env, "distractor", _distractor_shape(env.variant), xy[1], rng)


class Reach(ObjectScene):
    name = "reach"
    subtasks = ("Reach",)
    objects = ("target", "distractor")
    description = "Move the fingertips just above a target object."
    CLEARANCE = 0.02  # m: where the expert stops the fingertips, over the object's top

    def subtask_done(self, env: TaskEnv, index: int) -> bool:
        ee = env.ee_T()[:3, 3]
        above = ee[2] - self.top(env, "target")
        return bool(np.linalg.norm(ee[:2] - env.body_T("target")[:2, 3]) < 0.015 and 0.005 < above < 0.035)

    def waypoints(self, env: TaskEnv) -> list[Waypoint]:
        p = env.body_T("target")[:3, 3].copy()
        p[2] = self.top(env, "target") + self.CLEARANCE
        yaw = self.grasp_pose(env, "target")[1]
        return [
            Waypoint(top_down(p + [0, 0, 0.10], yaw), 0.0, speed=0.3, pos_tol=0.01, name="above"),
            Waypoint(top_down(p, yaw), 0.0, speed=0.12, hold=5, name="reach"),
        ]


class Grasp(ObjectScene):
    name = "grasp"
    subtasks = ("Grasp", "Lift")
    objects = ("object", "distractor")
    description = "Grasp an object from above and lift it."
    LIFT = 0.05  # m the Lift detector asks for; the expert lifts 12 cm

    def subtask_done(self, env: TaskEnv, index: int) -> bool:
        held = env.grasped("object")
        return held if index == 0 else held and env.body_T("object")[2, 3] > self.rest_z("object") + self.LIFT

    def waypoints(self, env: TaskEnv) -> list[Waypoint]:
        p, yaw = self.grasp_pose(env, "object")
        return grasp_waypoints(p, yaw) + [lift_waypoint(p, yaw, 1.0, 0.12, "lift")]


class Place(Primitive):
    name = "place"
    subtasks = ("Grasp", "Place")
    objects = ("object", "pad")
    description = "Grasp an object and put it down on a target pad."
    PAD = ((0.045, 0.045, 0.004), (0.065, 0.065, 0.015))  # half sizes of the pad (a fixed flat box)

    def build(self, spec: mujoco.MjSpec, variant: str) -> None:
        add_free_shape(spec, "object", variant)
        pad = spec.worldbody.add_body(name="pad", pos=[0.5, 0.15, self.PAD[1][2]])
        pad.add_geom(name="pad_geom", type=mujoco.mjtGeom.mjGEOM_BOX, size=list(self.PAD[1]),
                     friction=OBJECT_FRICTION, solref=STIFF)

    def reset(self, env: TaskEnv, rng: np.random.Generator) -> None:
        obj_xy, pad_xy = spread(rng, 2, spacing=0.18)
        self.place_free(env, "object", env.variant, obj_xy, rng)
        self.pad_half = rng.uniform(*self.PAD)
        set_shape(env, "pad_geom", "box", self.pad_half, rng)
        env.model.body("pad").pos[:] = [*pad_xy, self.pad_half[2]]
        env.model.body("pad").quat[:] = geo.matrix_to_quat(geo.axis_angle_to_matrix([0, 0, rng.uniform(-np.pi, np.pi)]))

    def on_pad(self, env: TaskEnv) -> bool:
        p = geo.transform_points(geo.invert(env.body_T("pad")), env.body_T("object")[None, :3, 3])[0]
        return bool(np.all(np.abs(p[:2]) < self.pad_half[:2]))

    def subtask_done(self, env: TaskEnv, index: int) -> bool:
        if index == 0:  # Grasp: held and lifted clear of the table
            return env.grasped("object") and env.body_T("object")[2, 3] > self.rest_z("object") + 0.03
        adr = env.model.joint("object_free").dofadr[0]
        still = np.linalg.norm(env.data.qvel[adr:adr + 3]) < 0.05
        return (self.on_pad(env) and env.touching("object", "pad") and still
                and not env.finger_contact("object"))

    def waypoints(self, env: TaskEnv) -> list[Waypoint]:
        p, yaw = self.grasp_pose(env, "object")
        pad = env.body_T("pad")[:3, 3]
        # The object's bottom a few mm above the pad: it stood on the table when grasped.
        drop = np.array([pad[0], pad[1], 2 * self.pad_half[2] + p[2] + 0.006])
        carry = np.array([pad[0], pad[1], drop[2] + 0.10])
        return grasp_waypoints(p, yaw) + [
            lift_waypoint(p, yaw, 1.0, 0.12, "lift"),
            Waypoint(top_down(carry, yaw), 1.0, speed=0.25, pos_tol=0.008, name="carry"),
            Waypoint(top_down(drop, yaw), 1.0, speed=0.1, name="lower"),
            Waypoint(top_down(drop, yaw), 0.0, hold=8, name="release"),
            lift_waypoint(drop, yaw, 0.0, 0.10, "retreat"),
        ]


class Pull(Primitive):
    """A crate on a rail (a slide joint along its -x, toward the robot) with an upright fin on top near
    its front edge; the fingers close across the fin and pull the crate toward the robot."""

    name = "pull"
    subtasks = ("Grasp", "Pull", "Release")
    objects = ("crate", "distractor")
    anchored = ("crate",)
    description = "Grasp the handle of a crate on a rail and pull the crate toward the robot."
    CRATE = ((0.06, 0.07, 0.035), (0.09, 0.11, 0.06))  # half sizes (m)
    CRATE_MASS = 0.5  # kg
    FIN = (0.025, 0.006, 0.015)  # half sizes of the handle fin (1.2 cm thick: pinched across)
    RANGE = 0.18  # m of rail
    PULL = 0.12  # m the expert pulls
    PULLED = 0.08  # m the Pull detector asks for

    def build(self, spec: mujoco.MjSpec, variant: str) -> None:
        hi = self.CRATE[1]
        crate = spec.worldbody.add_body(name="crate", pos=[0.6, 0.0, hi[2] + 0.002])  # 2 mm over the table
        crate.add_joint(name="crate_slide", type=mujoco.mjtJoint.mjJNT_SLIDE, axis=[-1, 0, 0],
                        range=[0.0, self.RANGE], damping=5.0, frictionloss=1.5, armature=0.1)
        crate.add_geom(name="crate_geom", type=mujoco.mjtGeom.mjGEOM_BOX, size=list(hi), friction=OBJECT_FRICTION,
                       solref=STIFF)
        handle = crate.add_body(name="crate_handle", pos=[-hi[0] + 0.035, 0.0, hi[2]])
        handle.add_geom(name="crate_fin", type=mujoco.mjtGeom.mjGEOM_BOX, size=list(self.FIN),
                        pos=[0, 0, self.FIN[2]], mass=0.02, rgba=[0.2, 0.2, 0.22, 1], friction=[1.2, 0.01, 0.001])
        add_free_shape(spec, "distractor", variant)

    def reset(self, env: TaskEnv, rng: np.random.Generator) -> None:
        half = rng.uniform(*self.CRATE)
        xy = rng.uniform([0.56, -0.12], [0.64, 0.12])
        yaw = np.arctan2(xy[1], xy[0]) + rng.uniform(-np.deg2rad(20), np.deg2rad(20))  # front faces the robot
        set_shape(env, "crate_geom", "box", half, rng, mass=self.CRATE_MASS)
        m = env.model
        m.body("crate").pos[:] = [*xy, half[2] + 0.002]
        m.body("crate").quat[:] = geo.matrix_to_quat(geo.axis_angle_to_matrix([0, 0, yaw]))
        m.body("crate_handle").pos[:] = [-half[0] + 0.035, 0.0, half[2]]
        R = geo.axis_angle_to_matrix([0, 0, yaw])[:2, :2]

        def in_the_way(p):  # on the crate, or on its path toward the robot
            local = R.T @ (p - xy)
            return abs(local[1]) < half[1] + 0.1 and local[0] < half[0] + 0.08

        self.place_free(env, "distractor", env.variant, self.free_spot(env, rng, in_the_way), rng)

    def grasp_point(self, env: TaskEnv) -> np.ndarray:
        """Where the tool centre point pinches the fin: 6 mm over the crate's top."""
        return env.body_T("crate_handle")[:3, 3] + [0, 0, 0.006]

    def subtask_done(self, env: TaskEnv, index: int) -> bool:
        pulled = env.joint_q("crate_slide") >= self.PULLED
        if index == 0:
            return env.grasped("crate_handle")
        if index == 1:
            return pulled
        lifted = env.ee_T()[2, 3] > self.grasp_point(env)[2] + 0.03
        return pulled and lifted and not env.finger_contact("crate_handle")

    def waypoints(self, env: TaskEnv) -> list[Waypoint]:
        p = self.grasp_point(env)
        yaw = body_yaw(env, "crate")  # ee x along the rail: the fingers close across the fin
        pulled = p - env.body_T("crate")[:3, 0] * self.PULL
        return grasp_waypoints(p, yaw, approach=0.08) + [
            Waypoint(top_down(pulled, yaw), 1.0, speed=0.1, pos_tol=0.006, name="pull"),
            Waypoint(top_down(pulled, yaw), 0.0, hold=8, name="release"),
            lift_waypoint(pulled, yaw, 0.0, 0.08, "retreat"),
        ]


class Rotate(Primitive):
    """A dial: a fixed round base with a round knob on a vertical hinge (a pointer on top shows its
    angle); the fingers close on the knob and the hand turns about the hinge axis, which runs through
    the tool centre point, by a quarter turn.  (A bar-shaped knob jams between the pads' edges and
    slips: friction on a round knob turns it reliably.)"""

    name = "rotate"
    subtasks = ("Grasp", "Turn", "Release")
    objects = ("dial", "distractor")
    anchored = ("dial",)
    description = "Grasp the knob of a dial and turn it a quarter turn about its hinge."
    BASE = ((0.03, 0.01, 0.0), (0.05, 0.025, 0.0))  # cylinder radius, half height (m)
    KNOB = ((0.012, 0.01, 0.0), (0.02, 0.015, 0.0))  # cylinder radius, half height (m)
    TURN = np.pi / 2  # rad the expert turns
    TURNED = np.deg2rad(60)  # rad the Turn detector asks for

    def build(self, spec: mujoco.MjSpec, variant: str) -> None:
        base_hi, knob_hi = self.BASE[1], self.KNOB[1]
        dial = spec.worldbody.add_body(name="dial", pos=[0.5, 0.0, base_hi[1]])
        dial.add_geom(name="dial_geom", type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=list(base_hi),
                      friction=OBJECT_FRICTION, solref=STIFF)
        knob = dial.add_body(name="dial_knob", pos=[0, 0, base_hi[1]])
        knob.add_joint(name="dial_hinge", type=mujoco.mjtJoint.mjJNT_HINGE, axis=[0, 0, 1], damping=0.02,
                       frictionloss=0.02, armature=0.001)
        knob.add_geom(name="dial_knob_geom", type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=list(knob_hi),
                      pos=[0, 0, knob_hi[1]], mass=0.03, friction=[1.2, 0.01, 0.001], condim=4, solref=STIFF)
        knob.add_geom(name="dial_pointer", type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.006, 0.002, 0.001],
                      pos=[knob_hi[0] - 0.006, 0, 2 * knob_hi[1]], rgba=[0.9, 0.9, 0.9, 1], contype=0,
                      conaffinity=0, mass=0.0)  # display
        add_free_shape(spec, "distractor", variant)

    def reset(self, env: TaskEnv, rng: np.random.Generator) -> None:
        base, knob = rng.uniform(*self.BASE), rng.uniform(*self.KNOB)
        set_shape(env, "dial_geom", "cylinder", base, rng)
        m = env.model
        m.geom("dial_knob_geom").pos[2] = knob[1]
        set_shape(env, "dial_knob_geom", "cylinder", knob, rng, mass=0.03)
        m.geom("dial_pointer").pos[:] = [knob[0] - 0.006, 0.0, 2 * knob[1]]
        xy = rng.uniform([0.42, -0.18], [0.6, 0.18])
        m.body("dial").pos[:] = [*xy, base[1]]
        m.body("dial").quat[:] = geo.matrix_to_quat(geo.axis_angle_to_matrix([0, 0, rng.uniform(-np.pi, np.pi)]))
        m.body("dial_knob").pos[:] = [0, 0, base[1]]
        self.knob = knob
        self.place_free(env, "distractor", env.variant,
                        self.free_spot(env, rng, lambda p: np.linalg.norm(p - xy) < SPACING), rng)

    def turned(self, env: TaskEnv) -> bool:
        return abs(env.joint_q("dial_hinge")) >= self.TURNED

    def subtask_done(self, env: TaskEnv, index: int) -> bool:
        if index == 0:
            return env.grasped("dial_knob")
        if index == 1:
            return self.turned(env)
        lifted = env.ee_T()[2, 3] > env.body_T("dial_knob")[2, 3] + 2 * self.knob[1] + 0.03
        return self.turned(env) and lifted and not env.finger_contact("dial_knob")

    def waypoints(self, env: TaskEnv) -> list[Waypoint]:
        p = env.body_T("dial_knob")[:3, 3] + [0, 0, 0.004]  # fingertips just over the base
        yaw = wrap_grasp_yaw(body_yaw(env, "dial_knob"))  # ee x along the pointer
        # Turn toward yaw 0 and past it: the hand's yaw stays within +-90 deg (the Panda's wrist).
        end = yaw - np.sign(yaw or 1.0) * self.TURN
        return grasp_waypoints(p, yaw, approach=0.08) + [
            Waypoint(top_down(p, end), 1.0, angular_speed=1.0, rot_tol=0.03, hold=3, name="turn"),
            Waypoint(top_down(p, end), 0.0, hold=8, name="release"),
            lift_waypoint(p, end, 0.0, 0.08, "retreat"),
        ]


def _solid_geoms(model: mujoco.MjModel, root: str) -> list[int]:
    """The colliding geoms of body ``root`` and its descendants."""
    r = model.body(root).id
    inside = {r}
    for b in range(r + 1, model.nbody):  # MuJoCo orders children after their parents
        if model.body_parentid[b] in inside:
            inside.add(b)
    return [g for g in range(model.ngeom) if model.geom_bodyid[g] in inside
            and (model.geom_contype[g] or model.geom_conaffinity[g])]


class TipDistance:
    """The fingertips' gap to each task object (m, capped at FAR, as extraction caps it): the larger of
    the two fingers' distances, since a pinch needs both (as extraction measures it), by ``mj_geomDistance``."""

    def __init__(self, env: TaskEnv):
        self.fingers = [_solid_geoms(env.model, f) for f in env.controller.finger_bodies]
        self.objects = [_solid_geoms(env.model, name) for name in env.task.objects]

    def __call__(self, env: TaskEnv) -> np.ndarray:
        m, d = env.model, env.data
        out = np.empty(len(self.objects))
        for k, geoms in enumerate(self.objects):
            out[k] = max(min(mujoco.mj_geomDistance(m, d, f, g, FAR, None) for f in finger for g in geoms)
                         for finger in self.fingers)
        return np.clip(out, 0.0, FAR)


PRIMITIVES: dict[str, type[Primitive]] = {cls.name: cls for cls in (Reach, Grasp, Place, Pull, Rotate)}


def make_primitive(kind: str, robot: str = "gripper", low_starts: float = 0.0, **kwargs) -> TaskEnv:
    """A new environment for the primitive ``kind`` (a key of PRIMITIVES), ``low_starts`` of its
    episodes starting low (``Primitive.start_pose``)."""
    if kind not in PRIMITIVES:
        raise ValueError(f"unknown primitive {kind!r}: choose one of {', '.join(PRIMITIVES)}")
    return TaskEnv(PRIMITIVES[kind](low_starts), robot=robot, **kwargs)
