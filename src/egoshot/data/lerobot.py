"""Export a demo as a LeRobotDataset v3.0 folder, so LeRobot policies can train on it as they are.

Written with pyarrow only (no ``lerobot``, ``datasets`` or ``pandas``), following LeRobot's own writer::

    OUT/
      meta/info.json                             schema, fps, path templates (+ "egoshot": camera intrinsics)
      meta/stats.json                            per-feature min/max/mean/std/count/quantiles, for normalization
      meta/tasks.parquet                         task_index, task (the pandas index, as LeRobot reads it)
      meta/episodes/chunk-000/file-000.parquet   one row: length, tasks, where its frames are, its stats
      data/chunk-000/file-000.parquet            one row per trajectory sample
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from egoshot.data.demo import Demo
from egoshot.errors import UserError
from egoshot.io import atomic_folder
from egoshot.geometry import rot6d_from_matrix

CODEBASE_VERSION = "v3.0"
ROBOT_TYPE = "egoshot_hand_gripper"
CHUNKS_SIZE = 1000  # LeRobot's defaults: files per chunk folder, and file size limits (MB)
DATA_FILES_SIZE_IN_MB = 100
VIDEO_FILES_SIZE_IN_MB = 500
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)  # LeRobot's q01..q99, used by quantile normalization

STATE_NAMES = ["x", "y", "z", "r00", "r10", "r20", "r01", "r11", "r21", "width"]  # rIJ = R[I, J]
ACTION_NAMES = ["vx", "vy", "vz", "wx", "wy", "wz", "gripper"]


def export_lerobot(demo: Demo, out: str | Path, task: str, force: bool = False) -> Path:
    """Write ``demo`` as a one-episode LeRobotDataset at ``out``: built beside it, then renamed onto it."""
    out = Path(out)
    if len(demo.frames) == 0:
        raise UserError("the demo has no trajectory samples (the hand was never seen): nothing to export")
    columns = _frame_columns(demo)
    with atomic_folder(out, force) as tmp:
        _write(tmp, demo, columns, task)
    return out


def _frame_columns(demo: Demo) -> dict[str, np.ndarray]:
    """The per-frame columns, in LeRobot's order (own features, then its five bookkeeping ones)."""
    T = np.asarray(demo.T_obj_gripper, dtype=float)
    m = len(T)
    state = np.concatenate([T[:, :3, 3], rot6d_from_matrix(T[:, :3, :3]), np.reshape(demo.width, (m, 1))], axis=1)
    return {
        "observation.state": state.astype(np.float32),
        "action": np.asarray(demo.actions, dtype=np.float32).reshape(m, len(ACTION_NAMES)),
        "timestamp": np.asarray(demo.timestamps, dtype=np.float32),
        "frame_index": np.arange(m, dtype=np.int64),
        "episode_index": np.zeros(m, dtype=np.int64),
        "index": np.arange(m, dtype=np.int64),
        "task_index": np.zeros(m, dtype=np.int64),
    }


def _features(columns: dict[str, np.ndarray]) -> dict[str, dict]:
    names = {"observation.state": STATE_NAMES, "action": ACTION_NAMES}
    return {key: {"dtype": str(a.dtype), "shape": list(a.shape[1:]) or [1], "names": names.get(key)}
            for key, a in columns.items()}


def _stats(a: np.ndarray) -> dict[str, np.ndarray]:
    """LeRobot's per-feature stats (compute_episode_stats): over frames, 1-D columns kept as shape (1,)."""
    keep = a.ndim == 1
    stats = {"min": np.min(a, axis=0, keepdims=keep), "max": np.max(a, axis=0, keepdims=keep),
             "mean": np.mean(a, axis=0, keepdims=keep), "std": np.std(a, axis=0, keepdims=keep),
             "count": np.array([len(a)])}
    for q in QUANTILES:
        stats[f"q{round(q * 100):02d}"] = np.quantile(a, q, axis=0, keepdims=keep)
    return stats


def _column(a: np.ndarray) -> pa.Array:
    """Vectors as fixed-size lists, as Hugging Face datasets stores a ``Sequence(length=n)`` feature."""
    if a.ndim == 1:
        return pa.array(a)
    return pa.FixedSizeListArray.from_arrays(pa.array(a.reshape(-1)), a.shape[1])


def _write(root: Path, demo: Demo, columns: dict[str, np.ndarray], task: str) -> None:
    m = len(columns["index"])
    fps = int(demo.fps) if float(demo.fps).is_integer() else float(demo.fps)
    stats = {key: _stats(a) for key, a in columns.items()}
    info = {
        "codebase_version": CODEBASE_VERSION, "robot_type": ROBOT_TYPE,
        "total_episodes": 1, "total_frames": m, "total_tasks": 1, "chunks_size": CHUNKS_SIZE,
        "data_files_size_in_mb": DATA_FILES_SIZE_IN_MB, "video_files_size_in_mb": VIDEO_FILES_SIZE_IN_MB,
        "fps": fps, "splits": {"train": "0:1"}, "data_path": DATA_PATH, "video_path": None,
        "features": _features(columns),
        # LeRobot has no place for intrinsics or the frame the poses are in: keep them for egoshot's own tools.
        "egoshot": {"camera": demo.camera, "frame": "interactive object",
                    "object": demo.objects[0] if demo.objects else None, "source": demo.meta.get("source")},
    }
    data = root / DATA_PATH.format(chunk_index=0, file_index=0)
    episodes = root / EPISODES_PATH.format(chunk_index=0, file_index=0)
    for folder in (root / "meta", data.parent, episodes.parent):
        folder.mkdir(parents=True, exist_ok=True)
    (root / "meta" / "info.json").write_text(json.dumps(info, indent=4))
    (root / "meta" / "stats.json").write_text(json.dumps(
        {key: {k: v.tolist() for k, v in s.items()} for key, s in stats.items()}, indent=4))
    pq.write_table(pa.table({key: _column(a) for key, a in columns.items()}), data)

    # LeRobot keeps tasks as a pandas frame indexed by the task text (it reads tasks.iloc[i].name):
    # the pandas metadata makes "task" that index again when read back with pandas.
    tasks = pa.table({"task_index": pa.array([0], pa.int64()), "task": pa.array([task], pa.string())})
    pandas_meta = {"index_columns": ["task"], "column_indexes": [], "columns": [
        {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64",
         "metadata": None},
        {"name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object", "metadata": None}]}
    pq.write_table(tasks.replace_schema_metadata({"pandas": json.dumps(pandas_meta)}), root / "meta" / "tasks.parquet")

    episode = {"episode_index": pa.array([0], pa.int64()), "tasks": pa.array([[task]], pa.list_(pa.string())),
               "length": pa.array([m], pa.int64()),
               "data/chunk_index": pa.array([0], pa.int64()), "data/file_index": pa.array([0], pa.int64()),
               "dataset_from_index": pa.array([0], pa.int64()), "dataset_to_index": pa.array([m], pa.int64())}
    for key, s in stats.items():
        for name, v in s.items():
            episode[f"stats/{key}/{name}"] = pa.array([v])
    episode["meta/episodes/chunk_index"] = pa.array([0], pa.int64())
    episode["meta/episodes/file_index"] = pa.array([0], pa.int64())
    pq.write_table(pa.table(episode), episodes)
