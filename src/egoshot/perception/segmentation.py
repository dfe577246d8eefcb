"""Tabletop segmentation without learned weights: fit the table plane, cluster what stands on it.

Every function works on camera-frame points (metres, OpenCV axes) from one depth image.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from egoshot import geometry as geo

HANGING = 0.04  # m: a cluster whose lowest point is this far over the table does not stand on it
ATTACHED = 0.05  # m: ...and is part of a standing cluster this near it


def backproject(depth: np.ndarray, K: np.ndarray, stride: int = 1, mask: np.ndarray | None = None) -> np.ndarray:
    """Camera-frame points (P, 3) of the valid depth pixels, every ``stride``-th row and column."""
    d = depth[::stride, ::stride]
    keep = d > 0
    if mask is not None:
        keep &= mask[::stride, ::stride]
    v, u = np.nonzero(keep)
    z = d[v, u].astype(float)
    u, v = u * stride, v * stride
    return np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], axis=1)


def colors_at(points: np.ndarray, rgb: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(P, 3) colours in [0, 1] of the camera-frame ``points`` where they project into ``rgb`` (H, W, 3)."""
    uv = np.rint(geo.project(points, None, K)[0]).astype(int)
    u, v = np.clip(uv[:, 0], 0, rgb.shape[1] - 1), np.clip(uv[:, 1], 0, rgb.shape[0] - 1)
    return rgb[v, u, :3] / 255.0


def to_cloud(points: np.ndarray, colors: np.ndarray | None = None):
    import open3d as o3d

    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, float)))
    if colors is not None:
        cloud.colors = o3d.utility.Vector3dVector(np.asarray(colors, float))
    return cloud


@dataclass
class Plane:
    """n . p + d = 0, with the unit normal n pointing toward the camera (up, out of the table)."""

    normal: np.ndarray
    offset: float

    def height(self, points: np.ndarray) -> np.ndarray:
        return points @ self.normal + self.offset


def fit_table(points: np.ndarray, threshold: float = 0.006, seed: int = 0) -> Plane | None:
    """The dominant plane (RANSAC, open3d), or None if there is too little to fit."""
    import open3d as o3d

    if len(points) < 100:
        return None
    o3d.utility.random.seed(seed)
    (a, b, c, d), inliers = to_cloud(points).segment_plane(threshold, 3, 200)
    if len(inliers) < 0.1 * len(points):
        return None
    n = np.array([a, b, c])
    scale = np.linalg.norm(n)
    n, d = n / scale, d / scale
    if d < 0:  # the camera (the origin) must be on the positive side
        n, d = -n, -d
    return Plane(n, float(d))


def cluster_objects(points: np.ndarray, plane: Plane, min_height: float = 0.008, max_height: float = 0.5,
                    voxel: float = 0.004, eps: float = 0.012, min_points: int = 10) -> list[np.ndarray]:
    """Clusters (each (P, 3)) of the points standing on the table, largest first (Euclidean, DBSCAN)."""
    h = plane.height(points)
    above = points[(h > min_height) & (h < max_height)]
    if len(above) < min_points:
        return []
    cloud = to_cloud(above).voxel_down_sample(voxel)
    pts = np.asarray(cloud.points)
    labels = np.asarray(cloud.cluster_dbscan(eps=eps, min_points=4))
    clusters = _attach_hanging([pts[labels == k] for k in range(labels.max() + 1)], plane)
    # A small flat cluster is a mark or a seam on the table, not an object.
    return sorted((c for c in clusters if len(c) >= min_points and (len(c) >= 100 or np.ptp(plane.height(c)) > 0.004)),
                  key=len, reverse=True)


def _attach_hanging(clusters: list[np.ndarray], plane: Plane) -> list[np.ndarray]:
    """Clusters with each one that does not come down to the table (its lowest point over HANGING) joined
    to the standing one it is within ATTACHED of: a door's knob, seen apart from the door across its thin
    stem, is the cabinet's, not an object of its own that the hand could carry away."""
    hanging = [plane.height(c).min() > HANGING for c in clusters]
    out = [c for c, h in zip(clusters, hanging) if not h]
    trees = [cKDTree(c) for c in out]
    for c in (c for c, h in zip(clusters, hanging) if h):
        gaps = [tree.query(c)[0].min() for tree in trees]
        if gaps and min(gaps) <= ATTACHED:
            j = int(np.argmin(gaps))
            out[j] = np.concatenate([out[j], c])
        else:
            out.append(c)
    return out
