"""SE(3)/SO(3) helpers in the project's conventions.

* ``T_a_b`` is a 4x4 homogeneous matrix mapping coordinates in frame b to frame a: ``p_a = T_a_b @ p_b``.
* Quaternions are ``wxyz``; scipy's ``xyzw`` is converted here and nowhere else.
* 6D rotations are the first two *columns* of the rotation matrix (Zhou et al., 2019);
  Gram-Schmidt happens only when decoding.
* Twists are (v, w): linear velocity of the frame origin and angular velocity, both in the
  frame the pose is expressed in (usually the world).
"""

from __future__ import annotations

import mujoco
import numpy as np
from scipy.spatial.transform import Rotation

__all__ = [
    "make_T", "invert", "compose", "transform_points",
    "quat_to_matrix", "matrix_to_quat", "quat_multiply",
    "axis_angle_to_matrix", "matrix_to_axis_angle",
    "rot6d_from_matrix", "matrix_from_rot6d",
    "pose_to_T", "T_to_pose", "integrate_twist", "twist_between",
    "rotation_angle", "rotation_distance", "skew",
]


def make_T(R: np.ndarray | None = None, p: np.ndarray | None = None) -> np.ndarray:
    """Homogeneous transform from a rotation matrix and a translation (both optional)."""
    T = np.eye(4)
    if R is not None:
        T[:3, :3] = R
    if p is not None:
        T[:3, 3] = p
    return T


def invert(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid transform (or a stack of them), using R^T rather than a general inverse."""
    T = np.asarray(T, dtype=float)
    out = np.zeros_like(T)
    R_t = np.swapaxes(T[..., :3, :3], -1, -2)
    out[..., :3, :3] = R_t
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", R_t, T[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out


def compose(*Ts: np.ndarray) -> np.ndarray:
    """``compose(T_a_b, T_b_c, ...)`` = ``T_a_b @ T_b_c @ ...``."""
    out = np.eye(4)
    for T in Ts:
        out = out @ T
    return out


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply T_a_b to (N, 3) points in frame b, giving points in frame a."""
    points = np.asarray(points, dtype=float)
    return points @ T[:3, :3].T + T[:3, 3]


def _wxyz_to_xyzw(q: np.ndarray) -> np.ndarray:
    return np.asarray(q, dtype=float)[..., [1, 2, 3, 0]]


def _xyzw_to_wxyz(q: np.ndarray) -> np.ndarray:
    return np.asarray(q, dtype=float)[..., [3, 0, 1, 2]]


def quat_to_matrix(q_wxyz: np.ndarray) -> np.ndarray:
    """Rotation matrix of a (not necessarily unit) wxyz quaternion."""
    return Rotation.from_quat(_wxyz_to_xyzw(q_wxyz)).as_matrix()


def matrix_to_quat(R: np.ndarray) -> np.ndarray:
    """wxyz unit quaternion with non-negative w (the canonical one of the pair +-q)."""
    R = np.asarray(R, dtype=float)
    if R.shape == (3, 3):  # one rotation, as the control loop converts several each step: through
        q = np.empty(4)    # MuJoCo's conversion this takes 9 us, through scipy's 160 (measured here)
        mujoco.mju_mat2Quat(q, R.ravel())
    else:
        q = _xyzw_to_wxyz(Rotation.from_matrix(R).as_quat())
    return np.where(q[..., :1] < 0, -q, q)


def quat_multiply(q1: np.ndarray, q2: np.ndarray) -> np.ndarray:
    """Hamilton product q1 * q2 (rotation q2 first, then q1), wxyz."""
    r = Rotation.from_quat(_wxyz_to_xyzw(q1)) * Rotation.from_quat(_wxyz_to_xyzw(q2))
    return _xyzw_to_wxyz(r.as_quat())


def axis_angle_to_matrix(rotvec: np.ndarray) -> np.ndarray:
    """Rotation matrix of an axis-angle vector (axis * angle, radians)."""
    return Rotation.from_rotvec(rotvec).as_matrix()


def matrix_to_axis_angle(R: np.ndarray) -> np.ndarray:
    """Axis-angle vector (angle in [0, pi]) of a rotation matrix."""
    q = matrix_to_quat(R)  # w >= 0: the half angle is in [0, pi / 2]
    sin_half = np.linalg.norm(q[..., 1:], axis=-1, keepdims=True)
    angle = 2 * np.arctan2(sin_half, q[..., :1])
    return q[..., 1:] * np.where(sin_half > 1e-12, angle / np.maximum(sin_half, 1e-12), 2.0)


def rot6d_from_matrix(R: np.ndarray) -> np.ndarray:
    """6D representation: the first two columns of R, stacked column after column."""
    R = np.asarray(R, dtype=float)
    return np.concatenate([R[..., :, 0], R[..., :, 1]], axis=-1)


def matrix_from_rot6d(d6: np.ndarray) -> np.ndarray:
    """Nearest rotation to a (possibly noisy) 6D vector, by Gram-Schmidt on its two columns."""
    d6 = np.asarray(d6, dtype=float)
    a1, a2 = d6[..., :3], d6[..., 3:]
    n1 = np.linalg.norm(a1, axis=-1, keepdims=True)
    if np.any(n1 < 1e-9):
        raise ValueError("degenerate 6D rotation: first column is zero")
    b1 = a1 / n1
    u2 = a2 - np.sum(b1 * a2, axis=-1, keepdims=True) * b1
    n2 = np.linalg.norm(u2, axis=-1, keepdims=True)
    if np.any(n2 < 1e-9):
        raise ValueError("degenerate 6D rotation: columns are parallel")
    b2 = u2 / n2
    b3 = np.cross(b1, b2)
    return np.stack([b1, b2, b3], axis=-1)


def pose_to_T(pose: np.ndarray) -> np.ndarray:
    """[x, y, z, qw, qx, qy, qz] to a 4x4 transform."""
    pose = np.asarray(pose, dtype=float)
    return make_T(quat_to_matrix(pose[3:7]), pose[:3])


def T_to_pose(T: np.ndarray) -> np.ndarray:
    """4x4 transform to [x, y, z, qw, qx, qy, qz]."""
    return np.concatenate([T[:3, 3], matrix_to_quat(T[:3, :3])])


def skew(w: np.ndarray) -> np.ndarray:
    """Matrix [w]x such that [w]x @ v = w x v."""
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def integrate_twist(T: np.ndarray, v: np.ndarray, w: np.ndarray, dt: float) -> np.ndarray:
    """Pose after moving with constant twist (v, w) for dt: p += v dt, R = exp([w] dt) R.

    v and w are in the frame T is expressed in; the rotation is about the frame's own origin.
    """
    out = np.array(T, dtype=float)
    out[:3, 3] = T[:3, 3] + np.asarray(v) * dt
    out[:3, :3] = axis_angle_to_matrix(np.asarray(w) * dt) @ T[:3, :3]
    return out


def twist_between(T0: np.ndarray, T1: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """The constant twist (v, w) that takes T0 to T1 in dt: the inverse of ``integrate_twist``."""
    v = (T1[:3, 3] - T0[:3, 3]) / dt
    w = matrix_to_axis_angle(T1[:3, :3] @ T0[:3, :3].T) / dt
    return v, w


def clip_norm(x: np.ndarray, limit: float) -> np.ndarray:
    """``x`` scaled down to norm ``limit`` if it is longer (a speed cap that keeps the direction)."""
    n = np.linalg.norm(x)
    return x * (limit / n) if n > limit else x


def rotation_angle(R: np.ndarray) -> float:
    """Angle (radians) of a rotation matrix, robust to round-off."""
    return float(np.linalg.norm(matrix_to_axis_angle(R)))


def rotation_distance(R1: np.ndarray, R2: np.ndarray) -> float:
    """Geodesic distance (radians) between two rotations."""
    return rotation_angle(R1.T @ R2)


def rotation_distances(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """``rotation_distance`` broadcast over stacks of rotations A and B (..., 3, 3)."""
    return np.arccos(np.clip(((A * B).sum(axis=(-2, -1)) - 1) / 2, -1.0, 1.0))


def project(points_world: np.ndarray, T_world_cam: np.ndarray | None, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pinhole projection (OpenCV camera frame): pixel coordinates (..., 2) and depths (...) of world points
    (of camera-frame points if T_world_cam is None)."""
    pts = np.asarray(points_world, dtype=float)
    p = pts.reshape(-1, 3) if T_world_cam is None else transform_points(invert(T_world_cam), pts.reshape(-1, 3))
    z = p[:, 2]
    uv = p[:, :2] / np.maximum(z[:, None], 1e-9) * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
    return uv.reshape(*pts.shape[:-1], 2), z.reshape(pts.shape[:-1])


def in_image(uv: np.ndarray, z: np.ndarray, width: int, height: int, min_depth: float = 0.05) -> np.ndarray:
    """Which projected points lie in front of the camera and inside a width x height image."""
    return (z > min_depth) & (uv[..., 0] >= 0) & (uv[..., 0] <= width - 1) & (uv[..., 1] >= 0) & \
        (uv[..., 1] <= height - 1)
