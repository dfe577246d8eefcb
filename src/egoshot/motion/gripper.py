"""A parallel-jaw gripper pose from a hand (the interaction-centric paper, sec. III-B, after [19]).

The jaw tips sit on the thumb and index fingertips: the gripper's origin is their midpoint, its
closing axis (y) runs from thumb tip to index tip, its approach (z) points from the two fingers'
knuckles toward the tips (orthogonalised against y), and the opening width is the tips' distance.
This is the same ee frame convention as the robot's and the synthetic hand's.
"""

from __future__ import annotations

import numpy as np

from egoshot import geometry as geo

THUMB_TIP, INDEX_TIP, THUMB_MCP, INDEX_MCP = 4, 8, 2, 5
WRIST, PINKY_MCP = 0, 17


def gripper_from_hand(keypoints: np.ndarray) -> tuple[np.ndarray, float]:
    """(T_frame_gripper, width in m) from 21 3D keypoints in any frame."""
    kp = np.asarray(keypoints, float)
    thumb, index = kp[THUMB_TIP], kp[INDEX_TIP]
    y = index - thumb
    width = float(np.linalg.norm(y))
    if width < 1e-6:
        raise ValueError("thumb and index tips coincide: the closing axis is undefined")
    y /= width
    centre = 0.5 * (thumb + index)
    approach = centre - 0.5 * (kp[THUMB_MCP] + kp[INDEX_MCP])
    z = approach - np.dot(approach, y) * y
    if np.linalg.norm(z) < 1e-6:
        raise ValueError("the approach direction is parallel to the closing axis")
    z /= np.linalg.norm(z)
    return geo.make_T(np.stack([np.cross(y, z), y, z], axis=1), centre), width


def palm_from_hand(keypoints: np.ndarray) -> np.ndarray:
    """The palm's frame (T_frame_palm) from 21 3D keypoints: origin at the wrist, x toward the index
    knuckle, z normal to the wrist-index-pinky triangle.  Its three points are 8-9 cm apart on the
    hand's rigid part, where the gripper's closing axis runs between fingertips 2 cm apart in a pinch:
    a synthetic pour's lifted hand turned 19 deg a frame about it (median), the gripper 49."""
    kp = np.asarray(keypoints, float)
    x = kp[INDEX_MCP] - kp[WRIST]
    z = np.cross(x, kp[PINKY_MCP] - kp[WRIST])
    if np.linalg.norm(x) < 1e-6 or np.linalg.norm(z) < 1e-9:
        raise ValueError("the wrist and the index and pinky knuckles are on one line: the palm is undefined")
    x, z = x / np.linalg.norm(x), z / np.linalg.norm(z)
    return geo.make_T(np.stack([x, np.cross(z, x), z], axis=1), kp[WRIST])
