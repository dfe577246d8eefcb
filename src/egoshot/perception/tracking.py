"""Tracking a rigid object's pose in a moving camera by ICP against its first-frame cloud."""

from __future__ import annotations

import numpy as np

from egoshot import geometry as geo
from egoshot.perception.segmentation import Plane, to_cloud

ICP_POINTS = 800
ICP_DISTANCES = (0.02, 0.008)  # m: correspondence distances of the two ICP stages
LOST_FITNESS = 0.25  # scene odometry: below this share of matched keyframe points the fit is not trusted
MIN_STRUCTURE = 250  # scene odometry: fewer points off table-parallel planes than this is degenerate
PORTABLE_SIZE = 0.18  # m: wider objects (cabinets, boxes, scales) are never carried by the hand
MAX_STEP = (0.02, np.radians(5))  # ICP may correct a prediction by at most this much per frame
RELEASE_STEP = (0.10, np.radians(30))  # ...and a just-released object's, carried on the hand's noisy pose


def settle(T_obj: np.ndarray, plane: Plane, centre: np.ndarray) -> np.ndarray:
    """The pose T_obj (same frame as ``plane``) turned upright about the object's ``centre`` (object
    frame): an object frame has z along the table normal (see ``object_frame``), and a put-down object
    stands, so only its yaw and place are kept.  Its height is kept: it may stand on another object."""
    z = plane.normal
    x = T_obj[:3, 0] - (T_obj[:3, 0] @ z) * z
    if np.linalg.norm(x) < 1e-6:  # x along the normal: take y's heading instead
        x = np.cross(T_obj[:3, 1] - (T_obj[:3, 1] @ z) * z, z)
    x /= np.linalg.norm(x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, np.cross(z, x), z], axis=1)
    T[:3, 3] = T_obj[:3, :3] @ centre + T_obj[:3, 3] - T[:3, :3] @ centre
    return T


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

    ``update`` aligns the reference cloud by ICP (point to plane with a robust Tukey loss, coarse then
    fine correspondence distance) to the scene points near a predicted pose, and refuses corrections
    larger than MAX_STEP; ``hold`` takes a pose without measuring it.
    """

    def __init__(self, name: str, cloud_cam: np.ndarray, T_cam_obj: np.ndarray, voxel: float = 0.004):
        self.name = name
        self.T = T_cam_obj
        inv = np.linalg.inv(T_cam_obj)
        self.cloud = to_cloud(cloud_cam @ inv[:3, :3].T + inv[:3, 3]).voxel_down_sample(voxel)
        self.points = np.asarray(self.cloud.points)  # (P, 3) in the object frame
        self.radius = float(np.linalg.norm(self.points, axis=1).max())
        self.portable = float(np.ptp(self.points[:, :2], axis=0).max()) < PORTABLE_SIZE  # fits in a hand
        # ICP needs far fewer points than the model has: at most ICP_POINTS, spread evenly.
        step = max(1, len(self.points) // ICP_POINTS)
        self._icp_source = to_cloud(self.points[::step])
        self.voxel = voxel
        self.fitness = 1.0

    def points_cam(self, T: np.ndarray | None = None) -> np.ndarray:
        T = self.T if T is None else T
        return self.points @ T[:3, :3].T + T[:3, 3]

    def near(self, scene: np.ndarray, T: np.ndarray, margin: float = 0.03) -> np.ndarray:
        """The scene points within the object's bounding sphere (plus ``margin``) at pose T."""
        return scene[np.linalg.norm(scene - T[:3, 3], axis=1) < self.radius + margin]

    def hold(self, T: np.ndarray) -> None:
        """Take the pose T without measuring it (the object is hidden or being touched)."""
        self.T = T

    def update(self, near: np.ndarray, T_pred: np.ndarray | None = None, min_fitness: float = 0.4,
               max_step: tuple[float, float] = MAX_STEP) -> bool:
        """Align to ``near`` (camera-frame scene points about the object, hand removed); False (and the
        pose becomes the prediction) if too few points, too poor a fit or a correction beyond max_step."""
        import open3d as o3d

        T_pred = self.T if T_pred is None else T_pred
        ok = False
        T_new = T_pred
        if len(near) >= 0.2 * len(self.points):
            reg = o3d.pipelines.registration
            target = to_cloud(near).voxel_down_sample(1.5 * self.voxel)
            target.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=4 * self.voxel, max_nn=20))
            crit = reg.ICPConvergenceCriteria(max_iteration=30)
            T_try = T_pred
            for dist in ICP_DISTANCES:  # coarse, then fine; the Tukey loss ignores what is not the object
                est = reg.TransformationEstimationPointToPlane(reg.TukeyLoss(k=dist / 2))
                result = reg.registration_icp(self._icp_source, target, dist, T_try, est, crit)
                T_try = result.transformation
            self.fitness = float(result.fitness)
            step = np.linalg.inv(T_pred) @ T_try
            plausible = np.linalg.norm(step[:3, 3]) < max_step[0] and geo.rotation_angle(step[:3, :3]) < max_step[1]
            if self.fitness >= min_fitness and plausible:
                ok, T_new = True, np.array(T_try)
        else:
            self.fitness = 0.0
        self.T = T_new
        return ok


class SceneOdometry:
    """The camera's motion from the static scene (table, furniture, objects): T_cam_ref per frame.

    Each frame's scene (hand removed) is aligned to a keyframe's by robust point-to-plane ICP; when
    less of the keyframe is still seen, the current frame becomes the keyframe, so drift grows only
    at keyframe changes.  A frame that fits badly, or that shows little but the table (a plane fixes
    only three of the six degrees of freedom), is lost: no pose, and the next frames are matched from
    the last good pose until one fits again.  'ref' is the camera at the first frame: the world frame.
    """

    def __init__(self, scene: np.ndarray, up_ref: np.ndarray, voxel: float = 0.01, min_fitness: float = 0.5):
        self.voxel, self.min_fitness, self.up_ref = voxel, min_fitness, up_ref
        self.T_cam_key = np.eye(4)  # the current camera from the keyframe's
        self.T_key_ref = np.eye(4)
        self._velocity = np.eye(4)
        self.lost = False
        self._set_keyframe(scene)

    def _cloud(self, points: np.ndarray):
        import open3d as o3d

        cloud = to_cloud(points).voxel_down_sample(self.voxel)
        cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=3 * self.voxel, max_nn=20))
        return cloud

    def _set_keyframe(self, scene: np.ndarray) -> None:
        self.T_key_ref = self.T_cam_key @ self.T_key_ref
        self.T_cam_key = np.eye(4)
        self._key = self._cloud(scene)

    @property
    def T_cam_ref(self) -> np.ndarray:
        return self.T_cam_key @ self.T_key_ref

    def update(self, scene: np.ndarray) -> np.ndarray | None:
        """T_cam_ref of the new frame from its scene points (camera frame, hand removed), or None if lost."""
        import open3d as o3d

        reg = o3d.pipelines.registration
        T = self.T_cam_key if self.lost else self._velocity @ self.T_cam_key
        if len(scene) < 100:
            return self._lose()
        target = self._cloud(scene)
        up = (T @ np.linalg.inv(self.T_key_ref))[:3, :3] @ self.up_ref
        if np.sum(np.abs(np.asarray(target.normals) @ up) < 0.9) < MIN_STRUCTURE:
            return self._lose()
        crit = reg.ICPConvergenceCriteria(max_iteration=30)
        for dist in (0.04, 0.015):
            est = reg.TransformationEstimationPointToPlane(reg.TukeyLoss(k=dist / 2))
            result = reg.registration_icp(self._key, target, dist, T, est, crit)
            T = result.transformation
        if result.fitness < LOST_FITNESS:
            return self._lose()
        self._velocity = np.eye(4) if self.lost else np.array(T) @ np.linalg.inv(self.T_cam_key)
        self.T_cam_key, self.lost = np.array(T), False
        if result.fitness < self.min_fitness:  # the keyframe is leaving the view: start a new one
            self._set_keyframe(scene)
        return self.T_cam_ref

    def _lose(self) -> None:
        self.lost = True
        return None
