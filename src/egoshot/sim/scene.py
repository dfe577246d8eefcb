"""The shared world: floor, table, lights, a front camera and the robot. Tasks add their objects.

The table top is the plane z = 0 of the world; the robot base stands on it at the origin and the
workspace lies in front of it (+x).
"""

from __future__ import annotations

import mujoco
import numpy as np
from scipy.ndimage import gaussian_filter

from egoshot.geometry import matrix_to_quat
from egoshot.sim.robot import add_floating_gripper, add_panda

TABLE_TOP = 0.0
TABLE_HALF = (0.65, 0.7, 0.02)
TABLE_CENTER = (0.35, 0.0)
# Reachable box for the tool centre point, [[min], [max]] in metres.
WORKSPACE = np.array([[0.15, -0.45, 0.005], [0.8, 0.45, 0.6]])
# "front" faces the robot across the table; "side" looks from the robot's right, so that it also sees
# drawer fronts and handles that face the robot (hidden from "front").
FIXED_CAMERAS = {
    "front": dict(pos=(1.3, 0.0, 0.75), look_at=(0.45, 0.0, 0.05), fovy=50.0),
    "side": dict(pos=(0.25, -0.85, 0.6), look_at=(0.6, 0.0, 0.08), fovy=55.0),
}
PHYSICS_DT = 0.002
TABLE_GREY = (0.62, 0.64, 0.68)  # grey: unlike skin or wood
TABLE_TEXEL, TABLE_TEXTURE_TEXELS = 0.005, 256  # m per texel; the pattern repeats every 1.28 m
TABLE_MOTTLE = 0.015  # m: the scale of the table top's mottling
EGO_FOVY = 58.0  # vertical field of view of the egocentric RGB-D camera (RealSense D435-like colour)


def look_at_quat(pos, target, up=(0.0, 0.0, 1.0)) -> list[float]:
    """wxyz orientation of a MuJoCo camera at pos looking at target (cameras look along their -z)."""
    z = np.asarray(pos, float) - np.asarray(target, float)
    z /= np.linalg.norm(z)
    x = np.cross(up, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return matrix_to_quat(np.stack([x, y, z], axis=1)).tolist()


def add_table_texture(spec: mujoco.MjSpec) -> None:
    """The table top's material: a grey laminate mottled at a few centimetres (fixed noise, the same in
    every world).  A real table is never a flat colour, and a camera that sees only the table and a
    round plate needs its pattern to tell how it turned (the geometry alone cannot)."""
    size = TABLE_TEXTURE_TEXELS
    noise = gaussian_filter(np.random.default_rng(0).standard_normal((size, size)), TABLE_MOTTLE / TABLE_TEXEL,
                            mode="wrap")
    shade = np.clip(1.0 + 0.12 * noise / noise.std(), 0.7, 1.3)
    grey = np.array(TABLE_GREY)[None, None] * shade[..., None]
    texture = spec.add_texture(name="table_top", type=mujoco.mjtTexture.mjTEXTURE_2D, width=size, height=size,
                               nchannel=3)
    texture.data = np.round(255 * grey).astype(np.uint8).tobytes()
    material = spec.add_material(name="table_top", texuniform=True, texrepeat=[1 / (size * TABLE_TEXEL)] * 2,
                                 specular=0.0, shininess=0.0)  # matte: no highlight wandering with the camera
    material.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = "table_top"


def base_spec(robot: str, hand_side: str = "right") -> mujoco.MjSpec:
    """A new spec with floor, table, lights, cameras and the chosen robot (or the human hand)."""
    spec = mujoco.MjSpec()
    spec.modelname = "egoshot"
    spec.compiler.degree = False  # every angle in this code base is in radians
    spec.compiler.autolimits = True
    opt = spec.option
    opt.timestep = PHYSICS_DT
    opt.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    opt.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    opt.impratio = 10.0
    # Several contact points between flat convex faces (a cylinder on a box, a box on a box): with
    # one, resting objects rock, creep and sink.
    opt.enableflags |= int(mujoco.mjtEnableBit.mjENBL_MULTICCD)
    spec.visual.quality.shadowsize = 0
    spec.visual.quality.offsamples = 0
    spec.visual.global_.offwidth = 640
    spec.visual.global_.offheight = 480
    spec.visual.headlight.ambient = [0.3, 0.3, 0.3]
    spec.visual.headlight.diffuse = [0.4, 0.4, 0.4]
    spec.visual.headlight.specular = [0.1, 0.1, 0.1]  # no blown-out highlights: colours stay true
    spec.stat.center = [0.4, 0.0, 0.1]
    spec.stat.extent = 1.0

    world = spec.worldbody
    world.add_geom(name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[3, 3, 0.1],
                   pos=[0, 0, TABLE_TOP - 0.75], rgba=[0.55, 0.55, 0.6, 1])
    table = world.add_body(name="table", pos=[TABLE_CENTER[0], TABLE_CENTER[1], TABLE_TOP - TABLE_HALF[2]])
    add_table_texture(spec)
    table.add_geom(name="table_top", type=mujoco.mjtGeom.mjGEOM_BOX, size=list(TABLE_HALF),
                   material="table_top", friction=[0.8, 0.01, 0.0001])
    for sx in (-1, 1):
        for sy in (-1, 1):
            table.add_geom(type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.03, 0.03, 0.365],
                           pos=[sx * (TABLE_HALF[0] - 0.05), sy * (TABLE_HALF[1] - 0.05), -0.385],
                           rgba=[0.4, 0.3, 0.2, 1], contype=0, conaffinity=0)
    world.add_light(name="key", pos=[0.8, -0.6, 1.8], dir=[-0.3, 0.3, -1.0], diffuse=[0.5, 0.5, 0.5],
                    specular=[0.1, 0.1, 0.1], castshadow=False)
    world.add_light(name="fill", pos=[0.0, 0.8, 1.5], dir=[0.3, -0.4, -1.0], diffuse=[0.25, 0.25, 0.25],
                    specular=[0.0, 0.0, 0.0], castshadow=False)
    for name, cam in FIXED_CAMERAS.items():
        world.add_camera(name=name, pos=list(cam["pos"]), quat=look_at_quat(cam["pos"], cam["look_at"]),
                         fovy=cam["fovy"])
    if robot == "panda":
        add_panda(spec)
    elif robot == "gripper":
        add_floating_gripper(spec)
    elif robot == "hand":
        from egoshot.sim.hand import add_human_hand

        add_human_hand(spec, side=hand_side)
        # The demonstrator's egocentric camera; synthesis moves it every frame.
        world.add_camera(name="ego", pos=[-0.2, 0.0, 0.6], quat=look_at_quat((-0.2, 0.0, 0.6), (0.5, 0.0, 0.0)),
                         fovy=EGO_FOVY)
    else:
        raise ValueError(f"unknown robot {robot!r}: use 'panda', 'gripper' or 'hand'")
    return spec
