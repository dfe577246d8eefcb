"""The LeRobotDataset v3.0 export: layout, schema, round-trip of the state, stats, refusal to overwrite."""

import json

import numpy as np
import pyarrow.parquet as pq
import pytest

from egoshot.data.demo import Demo
from egoshot.data.lerobot import export_lerobot
from egoshot.errors import UserError
from egoshot.geometry import axis_angle_to_matrix, make_T

M, N, FPS = 40, 50, 30.0
LAYOUT = ["meta/info.json", "meta/stats.json", "meta/tasks.parquet", "meta/episodes/chunk-000/file-000.parquet",
          "data/chunk-000/file-000.parquet"]


@pytest.fixture
def demo():
    """A straight-line reach with a slow twist about z, seen on 40 of 50 frames (a gap in the middle)."""
    frames = np.concatenate([np.arange(20), np.arange(30, 50)])
    s = np.linspace(0.0, 1.0, M)
    T = np.stack([make_T(axis_angle_to_matrix([0.1, 0.2, 0.8 * si]), [0.3 - 0.2 * si, 0.1, 0.05 + 0.1 * si])
                  for si in s])
    hand_visible = np.isin(np.arange(N), frames)
    rng = np.random.default_rng(0)
    return Demo(fps=FPS, frames=frames, T_obj_gripper=T, width=np.linspace(0.08, 0.02, M),
                closed=s > 0.5, distance=np.linspace(0.2, 0.0, M), actions=rng.normal(size=(M, 7)),
                hand_visible=hand_visible, T_cam_obj=np.tile(np.eye(4), (N, 1, 1)), objects=["mug"],
                camera={"fx": 600.0, "fy": 600.0, "cx": 320.0, "cy": 240.0, "width": 640, "height": 480},
                meta={"source": "rec/mug"})


def test_export_writes_the_v3_layout_and_schema(demo, tmp_path):
    out = export_lerobot(demo, tmp_path / "lerobot", task="pick up the mug")
    assert all((out / p).is_file() for p in LAYOUT)
    info = json.loads((out / "meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["robot_type"] == "egoshot_hand_gripper"
    assert (info["total_episodes"], info["total_frames"], info["total_tasks"], info["fps"]) == (1, M, 1, 30)
    assert info["splits"] == {"train": "0:1"} and info["video_path"] is None
    assert info["features"]["observation.state"]["shape"] == [10]
    assert info["features"]["action"] == {"dtype": "float32", "shape": [7],
                                          "names": ["vx", "vy", "vz", "wx", "wy", "wz", "gripper"]}
    assert info["features"]["timestamp"] == {"dtype": "float32", "shape": [1], "names": None}
    assert info["egoshot"]["camera"] == demo.camera and info["egoshot"]["source"] == "rec/mug"

    data = pq.read_table(out / info["data_path"].format(chunk_index=0, file_index=0))
    assert data.column_names == list(info["features"])
    assert data.schema.field("observation.state").type.list_size == 10
    assert data.column("index").to_pylist() == list(range(M)) == data.column("frame_index").to_pylist()
    assert set(data.column("episode_index").to_pylist()) == {0} == set(data.column("task_index").to_pylist())
    np.testing.assert_allclose(data.column("timestamp").to_numpy(), demo.frames / FPS, rtol=1e-6)

    tasks = pq.read_table(out / "meta/tasks.parquet").to_pylist()
    assert tasks == [{"task_index": 0, "task": "pick up the mug"}]
    (episode,) = pq.read_table(out / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    assert episode["tasks"] == ["pick up the mug"] and episode["length"] == M
    assert (episode["dataset_from_index"], episode["dataset_to_index"]) == (0, M)
    assert (episode["data/chunk_index"], episode["data/file_index"]) == (0, 0)


def test_state_round_trips_and_stats_match_the_data(demo, tmp_path):
    out = export_lerobot(demo, tmp_path / "lerobot", task="pick up the mug")
    data = pq.read_table(out / "data/chunk-000/file-000.parquet")
    state = np.stack(data.column("observation.state").to_numpy(zero_copy_only=False))
    assert state.dtype == np.float32 and state.shape == (M, 10)
    R = demo.T_obj_gripper[:, :3, :3]
    np.testing.assert_allclose(state[:, :3], demo.T_obj_gripper[:, :3, 3], atol=1e-6)
    np.testing.assert_allclose(state[:, 3:6], R[:, :, 0], atol=1e-6)  # first column
    np.testing.assert_allclose(state[:, 6:9], R[:, :, 1], atol=1e-6)  # second column
    np.testing.assert_allclose(state[:, 9], demo.width, atol=1e-6)
    action = np.stack(data.column("action").to_numpy(zero_copy_only=False))
    np.testing.assert_array_equal(action, demo.actions.astype(np.float32))

    stats = json.loads((out / "meta/stats.json").read_text())
    assert set(stats) == set(data.column_names)
    for key, values in (("observation.state", state), ("action", action)):
        assert stats[key]["min"] == values.min(axis=0).tolist() and stats[key]["max"] == values.max(axis=0).tolist()
        np.testing.assert_allclose(stats[key]["mean"], values.mean(axis=0), rtol=1e-6)
        assert stats[key]["count"] == [M]
    assert stats["index"]["min"] == [0] and stats["index"]["max"] == [M - 1]


def test_export_refuses_to_overwrite_without_force(demo, tmp_path):
    out = export_lerobot(demo, tmp_path / "lerobot", task="pick up the mug")
    with pytest.raises(UserError, match="already exists"):
        export_lerobot(demo, out, task="pick up the mug")
    export_lerobot(demo, out, task="place the mug", force=True)
    assert pq.read_table(out / "meta/tasks.parquet").column("task").to_pylist() == ["place the mug"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["lerobot"]  # no temp folders left behind
