"""Cameras: depth is metric, intrinsics/extrinsics are consistent, point clouds are the objects."""

import numpy as np

from egoshot import geometry as geo
from egoshot.sim import make
from egoshot.sim.env import backproject
from egoshot.sim.expert import top_down


def test_depth_is_metric_on_a_known_plane():
    """The wrist camera looks straight down at the bare table (z = 0) from a known height."""
    env = make("scale-grape", robot="gripper", camera_size=(120, 160))
    env.reset(seed=0)
    # The view spans about x 0.11..0.39, y -0.64..-0.26: bare table, away from the grape and the scale.
    env.controller.reset(env.data, top_down([0.25, -0.45, 0.12]))
    import mujoco

    mujoco.mj_forward(env.model, env.data)
    frame = env.render_camera("wrist")
    cam_z = frame.T_world_cam[2, 3]
    assert np.allclose(frame.T_world_cam[:3, 2], [0, 0, -1], atol=1e-6)  # optical axis straight down
    # Pixels beyond the fingers see the table: their depth is the camera's height above it.
    table = frame.depth > cam_z - 0.02
    assert table.mean() > 0.5
    assert np.allclose(frame.depth[table], cam_z, atol=1e-3)
    # And back-projected through K and T_world_cam, every such pixel lies on the plane z = 0.
    pts = geo.transform_points(frame.T_world_cam, backproject(frame.depth, frame.K)[table])
    assert np.abs(pts[:, 2]).max() < 1e-3
    # The bare table is mottled, not one flat colour: the camera's odometry needs its pattern.
    grey = frame.rgb[table].mean(axis=1)
    assert grey.std() > 8, grey.std()
    env.close()


def test_object_point_clouds_lie_on_the_objects():
    env = make("scale-grape", robot="panda", camera_size=(240, 320))
    env.reset(seed=3)
    clouds = env.point_clouds("front")
    grape = env.body_T("grape")[:3, 3]
    assert len(clouds["grape"]) > 10
    assert np.linalg.norm(clouds["grape"] - grape, axis=1).max() < 0.02  # the grape is 3 cm long at most
    scale = env.body_T("scale")[:3, 3]
    assert np.abs(clouds["scale"][:, :2] - scale[:2]).max() < 0.1  # housing 15 cm + display
    env.close()


def test_projection_of_an_object_lands_in_its_mask():
    env = make("scale-grape", robot="panda", camera_size=(240, 320))
    env.reset(seed=4)
    frame = env.render_camera("front")
    (u, v), _ = geo.project(env.body_T("scale")[:3, 3], frame.T_world_cam, frame.K)
    assert frame.seg[int(round(v)), int(round(u))] == 2  # objects = ("grape", "scale")
    env.close()
