"""The MediaPipe backend on real photos no one here made (shared/data/real/hand_photos)."""

import json
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

PHOTOS = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "real" / "hand_photos"
pytestmark = pytest.mark.skipif(not PHOTOS.is_dir(), reason=f"real test data not found at {PHOTOS}")


def labelled_photos():
    for sub in ("freihand", "onehand10k"):
        coco = json.loads(next((PHOTOS / sub).glob("*.json")).read_text())
        files = {im["id"]: im["file_name"] for im in coco["images"]}
        for ann in coco["annotations"]:
            yield PHOTOS / sub / files[ann["image_id"]], np.array(ann["keypoints"], float).reshape(21, 3)[:, :2]


def test_model_file_is_the_verified_one():
    from egoshot.perception.mediapipe_hands import MODEL_SHA256, model_path

    assert model_path().name == "hand_landmarker.task" and MODEL_SHA256.startswith("fbc2a300")


def test_finds_and_locates_hands_in_real_photos():
    """PCK@0.2: a keypoint counts as found within 0.2 of the hand's box size; a missed hand scores 0."""
    from egoshot.perception.mediapipe_hands import MediaPipeHandDetector

    detector = MediaPipeHandDetector()
    found, correct, total = 0, 0, 0
    try:
        for path, truth in labelled_photos():
            hands = detector.detect(np.asarray(Image.open(path).convert("RGB")))
            total += 21
            if not hands:
                continue
            found += 1
            size = np.ptp(truth, axis=0).max()
            correct += max(int((np.linalg.norm(h.keypoints - truth, axis=1) <= 0.2 * size).sum()) for h in hands)
    finally:
        detector.close()
    assert found >= 11  # 12 of 12 measured at min_confidence 0.1 (11 at 0.3)
    assert correct / total >= 0.75  # measured 191 / 252 = 0.758
