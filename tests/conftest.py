import os

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import pytest  # noqa: E402

from egoshot import geometry as geo  # noqa: E402
from egoshot.data.demo import Demo  # noqa: E402
from egoshot.motion.trajectory import directional_actions  # noqa: E402

FPS = 30.0


def _cube(size, centre_xy=(0.0, 0.0), n=6):
    g = np.linspace(-size / 2, size / 2, n)
    pts = np.array([[x, y, z + size / 2] for x in g for y in g for z in g])
    return pts + [*centre_xy, 0.0]


def _pick_and_place_demo() -> Demo:
    """A hand-made demo: reach a 4 cm cube (the interactive object), close, carry it onto a 20 cm box
    0.25 m away along the cube's +x, open, retreat.  The person stands along the cube's +y."""
    n = 120
    t = np.arange(n)
    box_in_cube = geo.make_T(p=[0.25, 0.0, 0.0])
    # Gripper path in the world where the cube starts at the origin (the box stays put).
    p = np.zeros((n, 3))
    p[:40] = np.linspace([0.0, -0.15, 0.25], [0.0, 0.0, 0.02], 40)
    p[40:80] = np.linspace([0.0, 0.0, 0.02], [0.25, 0.0, 0.24], 40)
    p[80:] = np.linspace([0.25, 0.0, 0.24], [0.25, 0.0, 0.35], 40)
    R = np.diag([1.0, -1.0, -1.0])
    G_world = np.stack([geo.make_T(R, q) for q in p])
    cube_world = np.stack([np.eye(4)] * n)
    for i in range(40, 80):  # carried with the gripper
        cube_world[i] = geo.make_T(p=p[i] - [0.0, 0.0, 0.02])
    cube_world[80:] = geo.make_T(p=[0.25, 0.0, 0.22])  # put down on the box
    T_obj_gripper = np.linalg.inv(cube_world) @ G_world
    T_cam_world = np.linalg.inv(geo.make_T(np.eye(3), [0.0, 0.8, 0.5]))  # camera along +y
    T_cam_obj = T_cam_world @ cube_world
    closed = (t >= 40) & (t < 80)
    return Demo(fps=FPS, frames=t, T_obj_gripper=T_obj_gripper, width=np.where(closed, 0.04, 0.08), closed=closed,
                distance=np.full(n, 0.01), actions=directional_actions(T_obj_gripper, t, FPS, closed),
                hand_visible=np.ones(n, bool), T_cam_obj=T_cam_obj,
                events=[{"frame": 40, "event": "close", "object": "cube"},
                        {"frame": 80, "event": "open", "object": "cube"}],
                objects=["cube", "box"], T_obj_other={"box": np.linalg.inv(cube_world) @ box_in_cube},
                clouds={"object": _cube(0.04), "box": _cube(0.20, (0.25, 0.0), n=10)},
                meta={"reference_frame": 0})


@pytest.fixture(scope="session")
def pick_and_place_demo() -> Demo:
    return _pick_and_place_demo()
