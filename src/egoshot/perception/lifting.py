"""Lifting 2D keypoints to 3D with depth, robust to holes, edges and the hand's own occlusion."""

from __future__ import annotations

import numpy as np

from egoshot.geometry import project, skew

# A keypoint is a joint centre inside the hand; the depth camera sees the skin in front of it: about
# a finger's radius for finger joints, half the palm's thickness for the wrist and the knuckles.
PALM = (0, 1, 5, 9, 13, 17)
JOINT_BEHIND_SURFACE = np.full(21, 0.008)
JOINT_BEHIND_SURFACE[list(PALM)] = 0.012


def lift_keypoints(uv: np.ndarray, depth: np.ndarray, K: np.ndarray, radius: int = 3, near_band: float = 0.025,
                   surface_offset: float | np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Camera-frame 3D points (N, 3) of pixel keypoints ``uv`` (N, 2), and which could be lifted (N,).

    Each depth is the median of a (2 radius + 1)^2 patch after dropping holes (0) and everything more
    than ``near_band`` behind the patch's nearest quarter: at a finger's edge that drops the background,
    and where another finger is in front, it keeps the front one (the detector's pixel is on it).
    """
    if surface_offset is None:  # a whole hand gets per-joint offsets, other points a finger's
        surface_offset = JOINT_BEHIND_SURFACE if len(uv) == 21 else float(JOINT_BEHIND_SURFACE[8])
    offsets = np.broadcast_to(surface_offset, len(uv))
    h, w = depth.shape
    uv = np.asarray(uv, float).reshape(-1, 2)
    iu, iv = np.round(uv).astype(int).T
    inside = (iu >= 0) & (iu < w) & (iv >= 0) & (iv < h)
    # Every keypoint's patch at once (N, (2 radius + 1)^2); holes and what lies beyond the image sort last (inf).
    step = np.arange(-radius, radius + 1)
    rows, cols = (iv[:, None] + step)[:, :, None], (iu[:, None] + step)[:, None, :]
    within = (rows >= 0) & (rows < h) & (cols >= 0) & (cols < w)
    patch = depth[np.clip(rows, 0, h - 1), np.clip(cols, 0, w - 1)]
    vals = np.sort(np.where(within & (patch > 0), patch, np.inf).reshape(len(uv), -1), axis=1)
    count = np.isfinite(vals).sum(axis=1)
    ok = inside & (count >= 3)
    vals, count = vals[ok], count[ok]
    # Sorted, the valid depths lead each row: the 25th percentile (linear, as np.percentile) and the
    # median of those within near_band of it (a leading run too) are read off by index.
    pos = 0.25 * (count - 1)
    lo, frac, row = np.floor(pos).astype(int), pos % 1, np.arange(len(vals))
    near = vals[row, lo] + frac * (vals[row, np.minimum(lo + 1, count - 1)] - vals[row, lo])
    kept = (vals <= near[:, None] + near_band).sum(axis=1)
    z = 0.5 * (vals[row, (kept - 1) // 2] + vals[row, kept // 2]) + offsets[ok]
    pts = np.zeros((len(uv), 3))
    pts[ok] = np.stack([(uv[ok, 0] - K[0, 2]) / K[0, 0] * z, (uv[ok, 1] - K[1, 2]) / K[1, 1] * z, z], axis=1)
    return pts, ok


DEPTH_SIGMA = 0.01  # m: how far a keypoint's patch depth may be from the true joint when it is seen
ROTATION_PRIOR = 0.3  # rad: the shape's axes are the camera's up to about this much
MOTION_SIGMA = 0.05  # m: how far a hand (in a moving camera) plausibly moves from one frame to the next


def lift_hand(uv: np.ndarray, shape: np.ndarray | None, depth: np.ndarray, K: np.ndarray,
              confidence: np.ndarray | None = None, previous: np.ndarray | None = None) -> np.ndarray | None:
    """Camera-frame 3D keypoints (21, 3) of one detected hand, or None if its depth cannot be found.

    Depth at one keypoint's pixel is unreliable: fingers are thin, a joint is often hidden behind the
    hand or the forearm, and a detector's pixel error easily lands on the background.  So with the
    detector's metric hand ``shape`` (21 keypoints about the hand's centre, camera axes), the hand is
    placed as a rigid body: its translation and a small rotation are fitted to the 2D keypoints and,
    with a robust (Cauchy) loss that ignores the hidden and the missed ones, to the keypoints' depths.
    Seen from behind, a forearm can cover most of the hand, and then most depths say "30 cm nearer":
    the hand's place a frame ago (``previous``, keypoints, camera frame) breaks that tie -- the fit
    also starts from there and pays for moving far from it.
    Without a shape, each keypoint is lifted on its own.
    """
    from scipy.optimize import least_squares

    pts, ok = lift_keypoints(uv, depth, K)
    if shape is None:
        return pts if ok.all() else None
    seen = np.flatnonzero(ok)
    if len(seen) < 5:
        return None
    conf = np.ones(len(uv)) if confidence is None else np.clip(confidence, 0.05, 1.0)
    sigma_px = max(2.0, 0.134 * float(np.linalg.norm(uv[9] - uv[0])))  # a detector's typical pixel error
    was = None if previous is None else previous.mean(axis=0) - shape.mean(axis=0)
    weight = (np.sqrt(conf) / sigma_px)[:, None]
    f = np.array([K[0, 0], K[1, 1]])
    shape_skew = np.stack([skew(s) for s in shape])  # [s]x per keypoint: (21, 3, 3)

    def placed(x):
        R, J_r = _exp_so3(x[:3])
        return shape @ R.T + x[3:], R, J_r

    def residuals(x):
        X = placed(x)[0]
        z = np.maximum(X[:, 2], 1e-3)
        proj = X[:, :2] / z[:, None] * f + K[:2, 2]
        moved = [] if was is None else (x[3:] - was) / MOTION_SIGMA
        return np.concatenate([((proj - uv) * weight).ravel(), (X[seen, 2] - pts[seen, 2]) / DEPTH_SIGMA,
                               x[:3] / ROTATION_PRIOR, moved])

    def jacobian(x):
        X, R, J_r = placed(x)
        dX = np.concatenate([-np.einsum("ij,njk,kl->nil", R, shape_skew, J_r),  # d(R s)/dw = -R [s]x J_r
                             np.broadcast_to(np.eye(3), (len(X), 3, 3))], axis=2)  # (21, 3, 6)
        z = np.maximum(X[:, 2], 1e-3)
        dz = dX[:, 2] * (X[:, 2] > 1e-3)[:, None]
        dproj = (dX[:, :2] / z[:, None, None] - (X[:, :2] / z[:, None] ** 2)[:, :, None] * dz[:, None]) * f[:, None]
        rows = [(dproj * weight[:, :, None]).reshape(-1, 6), dX[seen, 2] / DEPTH_SIGMA,
                np.eye(3, 6) / ROTATION_PRIOR] + ([] if was is None else [np.eye(3, 6, 3) / MOTION_SIGMA])
        return np.concatenate(rows)

    starts = [np.median(pts[seen] - shape[seen], axis=0)] + ([] if was is None else [was])
    # Tolerances of 1e-6 (not 1e-8): a third fewer iterations, the keypoints within 1 mm of the tighter fit.
    fits = [least_squares(residuals, np.concatenate([np.zeros(3), t0]), jac=jacobian, loss="cauchy", f_scale=1.0,
                          ftol=1e-6, xtol=1e-6) for t0 in starts]
    return placed(min(fits, key=lambda sol: sol.cost).x)[0]


def _exp_so3(w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The rotation exp([w]x) and its right Jacobian J_r: R(w + d) = R(w) exp([J_r d]x) to first order."""
    theta = float(np.linalg.norm(w))
    W = skew(w)
    if theta < 1e-8:
        return np.eye(3) + W, np.eye(3) - W / 2
    a, b = np.sin(theta) / theta, (1 - np.cos(theta)) / theta ** 2
    return np.eye(3) + a * W + b * W @ W, np.eye(3) - b * W + (1 - a) / theta ** 2 * W @ W


def apparent_scale(kp: np.ndarray, uv: np.ndarray, K: np.ndarray) -> float:
    """How much larger the lifted hand ``kp`` (21, 3, camera frame) projects than the detector saw it
    (``uv``, pixels), in RMS spread about its centre: near 1 where its depth agrees with its size in
    the image.  A hand whose depth came from something in front of it (an object or a forearm nearer
    the camera, most of the hand hidden) projects far larger."""
    proj = project(kp, None, K)[0]

    def spread(p):
        return float(np.sqrt(np.mean(np.sum((p - p.mean(axis=0)) ** 2, axis=1))))

    return spread(proj) / max(spread(np.asarray(uv, float)), 1e-9)
