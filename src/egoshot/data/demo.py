"""The demo format: what ``egoshot extract`` writes and training reads (docs/demo.md).

A demo is one folder::

    DEMO/
      demo.npz      per-sample and per-frame arrays (fields of ``Demo`` below)
      demo.json     events, segments, change points, object names, camera, fps
      meta.json     source recording, extraction config, versions
      clouds/       object point clouds at key moments, in the interactive object's frame (.npy, (P, 3))
      plots/        PNGs for people
      lerobot/      the same demo as a LeRobotDataset v3.0
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from egoshot.errors import UserError
from egoshot.io import atomic_folder

ARRAYS = ("frames", "T_obj_gripper", "width", "closed", "distance", "actions", "hand_visible", "T_cam_obj")


@dataclass
class Demo:
    """One extracted demonstration.  N = frames in the recording, M = trajectory samples (hand seen)."""

    fps: float
    frames: np.ndarray  # (M,) recording frame of each sample: the hand was found and stable there
    T_obj_gripper: np.ndarray  # (M, 4, 4) gripper pose in the interactive object's frame (smoothed)
    width: np.ndarray  # (M,) jaw opening = thumb-index tip distance (m)
    closed: np.ndarray  # (M,) bool: gripper status (closed between a close and the next open event)
    distance: np.ndarray  # (M,) hand-object distance (m): fingertips to the nearest object's surface
    actions: np.ndarray  # (M, 7) directional action: linear (m/s), angular (rad/s) velocity in the object
    #                      frame, gripper (1 = closed)
    hand_visible: np.ndarray  # (N,) bool: frame kept as a trajectory sample
    T_cam_obj: np.ndarray  # (N, 4, 4) interactive object's pose in the camera (NaN where not tracked)
    events: list[dict] = field(default_factory=list)  # {"frame", "event": "close" | "open", "object"}
    segments: list[dict] = field(default_factory=list)  # {"start", "goal", "event"}: interaction intervals
    change_points: list[int] = field(default_factory=list)  # PELT change points (recording frames)
    objects: list[str] = field(default_factory=list)  # tracked objects; objects[0] is the interactive one
    T_obj_other: dict[str, np.ndarray] = field(default_factory=dict)  # name -> (N, 4, 4) in the object frame
    clouds: dict[str, np.ndarray] = field(default_factory=dict)  # name -> (P, 3) in the object frame
    camera: dict = field(default_factory=dict)  # the recording's camera.json
    meta: dict = field(default_factory=dict)

    @property
    def n_frames(self) -> int:
        return len(self.hand_visible)

    @property
    def timestamps(self) -> np.ndarray:
        """(M,) seconds from the recording's first frame."""
        return self.frames / self.fps

    def save(self, out: str | Path, force: bool = False) -> Path:
        """Write the demo atomically: built in a hidden folder beside ``out``, then renamed onto it."""
        with atomic_folder(out, force) as tmp:
            self.write_into(tmp)
        return Path(out)

    def write_into(self, folder: Path) -> None:
        folder.mkdir(parents=True, exist_ok=True)
        others = {f"T_obj_{k}": v for k, v in self.T_obj_other.items()}
        np.savez_compressed(folder / "demo.npz", **{k: getattr(self, k) for k in ARRAYS}, **others)
        doc = {"fps": self.fps, "n_frames": self.n_frames, "objects": self.objects, "events": self.events,
               "segments": self.segments, "change_points": self.change_points, "camera": self.camera}
        (folder / "demo.json").write_text(json.dumps(doc, indent=2))
        (folder / "meta.json").write_text(json.dumps(self.meta, indent=2))
        (folder / "clouds").mkdir(exist_ok=True)
        for name, cloud in self.clouds.items():
            np.save(folder / "clouds" / f"{name}.npy", cloud.astype(np.float32))

    @classmethod
    def load(cls, path: str | Path) -> "Demo":
        path = Path(path)
        if not (path / "demo.npz").is_file() or not (path / "demo.json").is_file():
            raise UserError(f"{path} is not a demo (no demo.npz / demo.json); make one with egoshot extract")
        try:
            doc = json.loads((path / "demo.json").read_text())
            with np.load(path / "demo.npz") as z:
                arrays = {k: z[k] for k in ARRAYS}
                others = {k[len("T_obj_"):]: z[k] for k in z.files if k.startswith("T_obj_") and k != "T_obj_gripper"}
            clouds = {p.stem: np.load(p) for p in sorted((path / "clouds").glob("*.npy"))}
            meta = json.loads((path / "meta.json").read_text()) if (path / "meta.json").is_file() else {}
            return cls(fps=doc["fps"], **arrays, events=doc["events"], segments=doc["segments"],
                       change_points=doc["change_points"], objects=doc["objects"], T_obj_other=others,
                       clouds=clouds, camera=doc["camera"], meta=meta)
        except (OSError, ValueError, KeyError, TypeError) as e:  # bad JSON, zip or arrays; fields missing
            raise UserError(f"{path} is not a readable demo ({type(e).__name__}: {e}); make it again with egoshot "
                            "extract") from None
