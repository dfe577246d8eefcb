"""Tracking a rigid object's pose in a moving camera by ICP against its first-frame cloud."""

from __future__ import annotations

import numpy as np

from egoshot import geometry as geo
from egoshot.perception.segmentation import Plane, to_cloud

ICP_POINTS = 800
MAX_STEP = (0.02, np.radians(5))  # ICP may correct a prediction by at most this much per frame


def object_frame(cloud: np.ndarray, plane: Plane) -> np.ndarray:
    """T_cam_obj of a new object: origin at the cloud's centre on the table, z up the table normal,
    x along the cloud's main horizontal axis (so the frame is the object's, not the camera's)."""
    z = plane.normal
    centre = cloud.mean(axis=0)
    centre = centre - plane.height(centre[None])[0] * z
    flat = cloud - cloud.mean(axis=0)
    flat = flat - np.outer(flat @ z, z)
    x = np.linalg.svd(flat, full_matrices=False)[2][0]
    x = x - (x @ z) * z
    x /= np.linalg.norm(x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, np.cross(z, x), z], axis=1)
    T[:3, 3] = centre
    return T


class ObjectTracker:
    """One object: its reference cloud (object frame) and its pose in the camera, frame after frame.

    Each frame, ICP (point to point, coarse then fine correspondence distance) aligns the reference
    cloud to the scene points near where the object is predicted to be.  The prediction is either
    the last pose moved like the camera moved it last frame, or a pose the caller supplies (a grasped
    object moves with the hand).
    """

    def __init__(self, name: str, cloud_cam: np.ndarray, T_cam_obj: np.ndarray, voxel: float = 0.004):
        self.name = name
        self.T = T_cam_obj
        inv = np.linalg.inv(T_cam_obj)
        self.cloud = to_cloud(cloud_cam @ inv[:3, :3].T + inv[:3, 3]).voxel_down_sample(voxel)
        self.points = np.asarray(self.cloud.points)  # (P, 3) in the object frame
        self.radius = float(np.linalg.norm(self.points, axis=1).max())
        # ICP needs far fewer points than the model has: at most ICP_POINTS, spread evenly.
        step = max(1, len(self.points) // ICP_POINTS)
        self._icp_source = to_cloud(self.points[::step])
        self.voxel = voxel
        self._velocity = np.eye(4)
        self.fitness = 1.0

    def points_cam(self, T: np.ndarray | None = None) -> np.ndarray:
        T = self.T if T is None else T
        return self.points @ T[:3, :3].T + T[:3, 3]

    def predict(self) -> np.ndarray:
        return self._velocity @ self.T

    def near(self, scene: np.ndarray, T: np.ndarray, margin: float = 0.03) -> np.ndarray:
        """The scene points within the object's bounding sphere (plus ``margin``) at pose T."""
        return scene[np.linalg.norm(scene - T[:3, 3], axis=1) < self.radius + margin]

    def hold(self, T: np.ndarray) -> None:
        """Take the pose T without measuring it (the object is hidden or being touched)."""
        self._velocity = T @ np.linalg.inv(self.T)
        self.T = T

    def update(self, near: np.ndarray, T_pred: np.ndarray | None = None, min_fitness: float = 0.4) -> bool:
        """Align to ``near`` (camera-frame scene points about the object, hand removed); False (and the
        pose becomes the prediction) if too few points or too poor a fit."""
        import open3d as o3d

        T_pred = self.predict() if T_pred is None else T_pred
        ok = False
        T_new = T_pred
        if len(near) >= 0.2 * len(self.points):
            target = to_cloud(near).voxel_down_sample(1.5 * self.voxel)
            est = o3d.pipelines.registration.TransformationEstimationPointToPoint()
            crit = o3d.pipelines.registration.ICPConvergenceCriteria(max_iteration=30)
            T_try = T_pred
            for dist in (0.03, 0.01):
                result = o3d.pipelines.registration.registration_icp(self._icp_source, target, dist, T_try, est, crit)
                T_try = result.transformation
            self.fitness = float(result.fitness)
            step = np.linalg.inv(T_pred) @ T_try
            plausible = np.linalg.norm(step[:3, 3]) < MAX_STEP[0] and geo.rotation_angle(step[:3, :3]) < MAX_STEP[1]
            if self.fitness >= min_fitness and plausible:
                ok, T_new = True, np.array(T_try)
        else:
            self.fitness = 0.0
        self._velocity = T_new @ np.linalg.inv(self.T) if ok else np.eye(4)
        self.T = T_new
        return ok
