"""Hand-keypoint detection: the result type, and a simulated detector for synthetic recordings.

The simulated detector sees what a real one would: where the true keypoints fall in the image and
whether they are visible.  It knows nothing of objects or 3D.  Its errors follow the documented
``SimulatedDetectorConfig`` (defaults and their sources below); every draw comes from one seeded
generator, so the same seed gives the same detections.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from egoshot import geometry as geo


@dataclass
class HandDetection:
    """One detected hand in one image (MediaPipe's output, 2D part)."""

    keypoints: np.ndarray  # (21, 2) pixel coordinates, MediaPipe order
    confidence: np.ndarray  # (21,) per-keypoint confidence in [0, 1]
    handedness: str  # "left" or "right", as the detector labels it
    score: float  # hand presence score in [0, 1]
    shape: np.ndarray | None = None  # (21, 3) metric 3D keypoints about the hand's centre, camera axes


@dataclass
class SimulatedDetectorConfig:
    """Error model of a MediaPipe-class detector.

    Defaults: MediaPipe Hands (Zhang et al. 2020, arXiv:2006.10214) reports a keypoint error of
    13.4 % of the palm size for its model trained on real + synthetic data; we read it as the mean
    Euclidean error per keypoint, normalised by the palm size in the image (wrist to middle knuckle).
    The metric 3D hand shape (MediaPipe's "world landmarks") gets the same relative error in 3D: the
    paper gives no separate figure for it.
    On the real photos in shared/data/real/hand_photos the MediaPipe HandLandmarker found 11 of 12
    hands, hence a 5 % miss rate on fully visible hands (clean, centred photos are the easy case).
    """

    palm_relative_error: float = 0.134  # mean keypoint error / palm size (px / px)
    min_error_px: float = 1.5  # resolution floor: small (far) hands get relatively noisier
    occluded_error_factor: float = 2.0  # hidden keypoints are guessed from the visible ones
    outside_error_factor: float = 3.0  # keypoints outside the image are extrapolated
    blur_factor: float = 0.3  # extra error per pixel of keypoint motion between frames
    miss_rate: float = 0.05  # misses on a clearly visible hand
    min_visible_joints: int = 5  # fewer visible keypoints ...
    min_in_view_joints: int = 15  # ... or fewer in the image: the hand is mostly hidden
    hidden_miss_rate: float = 0.9  # misses on a mostly hidden hand
    flip_rate: float = 0.02  # chance per frame that a left/right label flip starts
    flip_mean_frames: float = 3.0  # mean length of a flipped run (geometric)
    shape_relative_error: float = 0.134  # mean 3D keypoint error of the hand shape / palm length (m / m)


class SimulatedHandDetector:
    """Detections from the ground truth of a synthetic recording (``truth/``), with realistic errors."""

    backend = "simulated"

    def __init__(self, joints_world: np.ndarray, visibility: np.ndarray, T_world_cam: np.ndarray, K: np.ndarray,
                 size: tuple[int, int], hand: str = "right", config: SimulatedDetectorConfig | None = None,
                 seed: int = 0):
        self.joints, self.visibility, self.T_wc, self.K = joints_world, visibility, T_world_cam, K
        self.width, self.height = size
        self.hand = hand
        self.config = config or SimulatedDetectorConfig()
        self.seed = seed

    @classmethod
    def from_recording(cls, rec: str | Path, config: SimulatedDetectorConfig | None = None,
                       seed: int = 0) -> "SimulatedHandDetector":
        from egoshot.recording import read_camera

        rec = Path(rec)
        truth = rec / "truth"
        if not (truth / "hand_joints_world.npy").is_file():
            from egoshot.errors import UserError

            raise UserError(f"{rec} has no truth/ folder: the simulated detector needs a synthetic recording "
                            "(egoshot synth); use --hands mediapipe for real ones")
        cam = read_camera(rec)
        hand = json.loads((truth / "events.json").read_text()).get("hand", "right")
        return cls(np.load(truth / "hand_joints_world.npy"), np.load(truth / "hand_visibility.npy"),
                   np.load(truth / "world_from_camera.npy"), cam.color.K, (cam.width, cam.height), hand,
                   config, seed)

    def true_pixels(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """Projected true keypoints (21, 2) and their depths (21,) in frame i."""
        return geo.project(self.joints[i], self.T_wc[i], self.K)

    def detect_all(self) -> list[HandDetection | None]:
        """One entry per frame: the detection, or None where the detector finds no hand."""
        c = self.config
        rng = np.random.default_rng(self.seed)
        out: list[HandDetection | None] = []
        other = "left" if self.hand == "right" else "right"
        flipped_for = 0
        prev_uv = None
        for i in range(len(self.joints)):
            uv, z = self.true_pixels(i)
            in_view = geo.in_image(uv, z, self.width, self.height)
            vis = self.visibility[i] & in_view
            motion = np.zeros(21) if prev_uv is None else np.linalg.norm(uv - prev_uv, axis=1)
            prev_uv = uv
            hidden = vis.sum() < c.min_visible_joints or in_view.sum() < c.min_in_view_joints or np.any(z <= 0.05)
            if rng.random() < (c.hidden_miss_rate if hidden else c.miss_rate):
                out.append(None)
                continue
            palm_px = np.linalg.norm(uv[9] - uv[0])
            # Mean error e of an isotropic 2D Gaussian is sigma * sqrt(pi / 2).
            sigma = (c.palm_relative_error * palm_px + c.min_error_px) / np.sqrt(np.pi / 2)
            factor = np.where(vis, 1.0, np.where(in_view, c.occluded_error_factor, c.outside_error_factor))
            sigma_j = np.hypot(sigma * factor, c.blur_factor * motion / np.sqrt(np.pi / 2))
            noisy = uv + rng.normal(size=(21, 2)) * sigma_j[:, None]
            conf = np.clip(np.where(vis, 0.9, np.where(in_view, 0.5, 0.2)) + rng.normal(0, 0.05, 21), 0, 1)
            if flipped_for == 0 and rng.random() < c.flip_rate:
                flipped_for = int(rng.geometric(1.0 / c.flip_mean_frames))
            label = other if flipped_for > 0 else self.hand
            flipped_for = max(0, flipped_for - 1)
            score = float(np.clip(0.55 + 0.4 * vis.mean() + rng.normal(0, 0.03), 0, 1))
            out.append(HandDetection(noisy, conf, label, score, self._noisy_shape(i, rng)))
        return out

    def _noisy_shape(self, i: int, rng: np.random.Generator) -> np.ndarray:
        """The true keypoints about their centre, in camera axes, with the configured 3D error."""
        T_cw = np.linalg.inv(self.T_wc[i])
        cam = self.joints[i] @ T_cw[:3, :3].T
        palm = np.linalg.norm(cam[9] - cam[0])
        sigma = self.config.shape_relative_error * palm / np.sqrt(8 / np.pi)  # mean of a 3D Gaussian's norm
        cam = cam + rng.normal(size=cam.shape) * sigma
        return cam - cam.mean(axis=0)

    def describe(self) -> dict:
        return {"backend": self.backend, "seed": self.seed, **asdict(self.config)}
