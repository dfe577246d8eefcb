"""The demo's PNGs: written, readable, not blank."""

import numpy as np
from PIL import Image

from egoshot.data.demo import Demo
from egoshot.data.plots import write_demo_plots

FPS = 30.0


def helix_demo() -> Demo:
    """70 recording frames, the hand hidden in frames 30-39: 60 samples along a helix around the object."""
    n = 70
    visible = np.ones(n, bool)
    visible[30:40] = False
    frames = np.flatnonzero(visible)
    angle = frames / n * 2 * np.pi
    poses = np.tile(np.eye(4), (len(frames), 1, 1))
    poses[:, 0, 0] = poses[:, 1, 1] = np.cos(angle)
    poses[:, 1, 0] = np.sin(angle)
    poses[:, 0, 1] = -np.sin(angle)
    poses[:, :3, 3] = np.stack([0.1 * np.cos(angle), 0.1 * np.sin(angle), 0.002 * frames], axis=1)
    t = frames / FPS
    linear = np.gradient(poses[:, :3, 3], t, axis=0)
    angular = np.zeros_like(linear)
    angular[:, 2] = np.gradient(angle, t)
    closed = (frames >= 20) & (frames < 50)
    actions = np.concatenate([linear, angular, closed[:, None].astype(float)], axis=1)
    rng = np.random.default_rng(0)
    return Demo(
        fps=FPS, frames=frames, T_obj_gripper=poses, width=np.where(closed, 0.01, 0.06), closed=closed,
        distance=np.abs(frames - 20) * 0.004, actions=actions, hand_visible=visible,
        T_cam_obj=np.tile(np.eye(4), (n, 1, 1)),
        events=[{"frame": 20, "event": "close", "object": "object"},
                {"frame": 50, "event": "open", "object": "object"}],
        segments=[{"start": 8, "goal": 20, "event": "close"}], change_points=[8, 20, 45, 50], objects=["object"],
        clouds={"object": rng.uniform(-0.05, 0.05, (500, 3))},
    )


def assert_picture(path):
    image = np.asarray(Image.open(path).convert("RGB"))
    assert image.shape[1] > 300 and image.shape[0] > 200
    assert len(np.unique(image.reshape(-1, 3), axis=0)) > 1


def test_writes_the_trajectory_signals_and_keyframes(tmp_path):
    keyframes = [(f"frame {i}", np.full((240, 320, 3), 40 * i, np.uint8)) for i in range(5)]
    paths = write_demo_plots(helix_demo(), tmp_path / "plots", keyframes)
    assert [p.name for p in paths] == ["trajectory.png", "signals.png", "keyframes.png"]
    for path in paths:
        assert_picture(path)


def test_no_keyframes_no_contact_sheet(tmp_path):
    paths = write_demo_plots(helix_demo(), tmp_path)
    assert [p.name for p in paths] == ["trajectory.png", "signals.png"]
    assert not (tmp_path / "keyframes.png").exists()
