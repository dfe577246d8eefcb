"""Tracking a rigid object's pose in a moving camera by ICP against its first-frame cloud."""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from egoshot import geometry as geo
from egoshot.perception.segmentation import Plane, to_cloud

ICP_POINTS = 800
ICP_DISTANCES = (0.02, 0.008)  # m: correspondence distances of the two ICP stages
SCENE_ICP_DISTANCES = (0.04, 0.015)  # m: ...of the scene odometry's (its fine one also tells a point matched)
LOST_FITNESS = 0.25  # scene odometry: below this share of matched keyframe points the fit is not trusted
MIN_CONSTRAINT = 10.0  # scene odometry: a view whose weakest shift fewer normals resist is degenerate
PATTERN, PATTERN_NEIGHBOURS = 0.01, 10  # ...unless the colours about each point vary this much (std, of 1;
# measured over 10 neighbours at 1 cm: the synthetic table 0.018, a plain one with 1 % colour noise 0.006)
PORTABLE_SIZE = 0.18  # m: wider objects (cabinets, boxes, scales) are never carried by the hand
MAX_STEP = (0.02, np.radians(5))  # ICP may correct a prediction by at most this much per frame
RELEASE_STEP = (0.10, np.radians(30))  # ...and a just-released object's, carried on the hand's noisy pose
RELOCALISE_VOXEL = 0.02  # m: point spacing for relocalising a lost camera by features
RELOCALISE_EVERY = 3  # frames: a lost camera is relocalised on every 3rd (it costs ~10 frames' tracking)
RELOCALISED_COLOUR = 0.03  # a relocalised scene's median grey difference (of 1) from the points it lands on
CAMERA_STEP = (0.03, np.radians(10))  # a camera held or worn by a person moves at most this much per frame
CAMERA_REACH = 10  # ...and, however long it was lost, no farther than in this many frames (30 cm, 100 deg)
COLOR_WEIGHT = 0.999  # coloured ICP: the geometric term's share; the rest, photometric, only holds what shape
# cannot (Park et al. 2017's 0.968 let the pattern's noise pull a well-held camera off by 7 mm a frame)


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

    def locate(self, near: np.ndarray, T_guess: np.ndarray) -> tuple[np.ndarray, float]:
        """The pose and fitness of the model aligned to ``near`` from a rough ``T_guess`` (centimetres
        off), by point-to-point ICP, coarse then fine; the pose is not taken.  ``update``'s point to
        plane, on the hundred-odd points seen of a part between fingers, slid 7 m off."""
        import open3d as o3d

        reg = o3d.pipelines.registration
        target, T = to_cloud(near), T_guess
        for dist in ICP_DISTANCES:
            result = reg.registration_icp(self._icp_source, target, dist, T, reg.TransformationEstimationPointToPoint(),
                                          reg.ICPConvergenceCriteria(max_iteration=30))
            T = np.array(result.transformation)
        return T, float(result.fitness)


def degenerate(cloud) -> bool:
    """Whether ICP on ``cloud`` (with normals) can slide the camera unseen: a plain table alone lets it
    slide anywhere along the table, a table and one cabinet face along their edge.  The smallest
    eigenvalue of sum(n n^T) counts the normals that resist the weakest shift.  A patterned surface
    holds the slide (coloured ICP): where the colours of each point's 10 nearest vary by PATTERN
    (std, the median over points), the view is not degenerate whatever its shape.  (Turns are not
    tested: in the synthetic takes measured, the table and any object outline fixed them.)"""
    n = np.asarray(cloud.normals)
    if np.linalg.eigvalsh(n.T @ n)[0] >= MIN_CONSTRAINT:
        return False
    if not cloud.has_colors() or len(cloud.points) < PATTERN_NEIGHBOURS:
        return True
    points, grey = np.asarray(cloud.points), np.asarray(cloud.colors).mean(axis=1)
    near = cKDTree(points).query(points, k=PATTERN_NEIGHBOURS)[1]
    return bool(np.median(grey[near].std(axis=1)) < PATTERN)


class SceneOdometry:
    """The camera's motion from the static scene (table, furniture, objects): T_cam_ref per frame.

    Each frame's scene (hand removed) is aligned to a keyframe's by robust point-to-plane ICP, or by
    coloured ICP where the points have colours (a table and a round plate leave a turn about the plate
    unseen by shape alone; the table's pattern holds it); when less of the keyframe is still seen, the
    current frame becomes the keyframe, so drift grows only at keyframe changes.  A frame that fits
    badly, or whose scene leaves a motion unconstrained (see ``degenerate``), is lost: no pose, and
    the next frames are matched from the last good pose until one fits again.  'ref' is the camera at
    the first frame: the world frame.
    """

    def __init__(self, scene: np.ndarray, colors: np.ndarray | None = None, voxel: float = 0.0125,
                 min_fitness: float = 0.5):
        self.voxel, self.min_fitness = voxel, min_fitness
        self.T_cam_key = np.eye(4)  # the current camera from the keyframe's
        self.T_key_ref = np.eye(4)
        self._velocity = np.eye(4)
        self.lost = 0  # frames in a row without a pose
        self._set_keyframe(scene, colors)
        self._anchor = self._key  # the first frame's scene: the world, without drift
        self._anchor_features = None  # its FPFH features, for relocalising (computed when first needed)

    def _cloud(self, points: np.ndarray, colors: np.ndarray | None = None):
        import open3d as o3d

        cloud = to_cloud(points, colors).voxel_down_sample(self.voxel)
        cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=3 * self.voxel, max_nn=20))
        return cloud

    def _set_keyframe(self, scene: np.ndarray, colors: np.ndarray | None) -> None:
        self.T_key_ref = self.T_cam_key @ self.T_key_ref
        self.T_cam_key = np.eye(4)
        self._key = self._cloud(scene, colors)

    @property
    def T_cam_ref(self) -> np.ndarray:
        return self.T_cam_key @ self.T_key_ref

    def forget(self, centre_ref: np.ndarray, radius: float) -> None:
        """Drop the first frame's and the keyframe's points within ``radius`` of ``centre_ref`` (first
        camera's frame): what stood there has moved (a drawer pulled out, an object carried away), and
        matching its old place to a later frame would pull the camera off by as much as it moved."""
        def without(cloud, T):
            points = np.asarray(cloud.points)
            keep = np.linalg.norm(points - geo.transform_points(T, centre_ref[None]), axis=1) >= radius
            return cloud if keep.all() else cloud.select_by_index(np.flatnonzero(keep))

        relocalised = self._key is self._anchor  # the keyframe is the first frame's scene
        anchor = without(self._anchor, np.eye(4))
        if anchor is not self._anchor:
            self._anchor, self._anchor_features = anchor, None
        self._key = self._anchor if relocalised else without(self._key, self.T_key_ref)

    def _register(self, key, target, T, coarse: bool = False):
        """(T_cam_key, fitness) of ``target`` against ``key`` from the guess T by robust ICP, coloured
        where both clouds have colours: the surfaces' pattern holds what their shape cannot (a turn
        about a round plate), and from the motion model's guess it needs no coarse stage first (about
        half the time; see the README for what that changed).  Shape alone, or a rough guess
        (``coarse``), goes from coarse to fine."""
        import open3d as o3d

        reg = o3d.pipelines.registration
        crit = reg.ICPConvergenceCriteria(max_iteration=30)
        colored = key.has_colors() and target.has_colors()
        for dist in SCENE_ICP_DISTANCES if coarse or not colored else SCENE_ICP_DISTANCES[-1:]:
            if colored:
                est = reg.TransformationEstimationForColoredICP(COLOR_WEIGHT, reg.TukeyLoss(k=dist / 2))
                try:
                    result = reg.registration_colored_icp(key, target, dist, T, est, crit)
                except RuntimeError:  # no point within dist: it raises where point-to-plane ICP fits nothing
                    return np.array(T), 0.0
            else:
                est = reg.TransformationEstimationPointToPlane(reg.TukeyLoss(k=dist / 2))
                result = reg.registration_icp(key, target, dist, T, est, crit)
            T = result.transformation
        return np.array(T), float(result.fitness)

    def update(self, scene: np.ndarray, colors: np.ndarray | None = None) -> np.ndarray | None:
        """T_cam_ref of the new frame from its scene points (camera frame, hand removed) and their
        colours (if the first frame's scene had them too), or None if lost.

        When the keyframe fits badly (it is leaving the view, or this frame was lost), the first
        frame's scene is tried before a new keyframe is started: the camera mostly looks back at the
        same work, and a pose against the first frame has no drift.  After a few frames lost, the last
        pose is no guess at all (ICP from it locks onto the table plane in the wrong place, and fits
        it well): only relocalising by features can find the camera again."""
        T = self.T_cam_key if self.lost else self._velocity @ self.T_cam_key
        if len(scene) < 100:
            return self._lose()
        if self.lost >= RELOCALISE_EVERY:
            T_anchor = self._relocalise(scene, colors) if self.lost % RELOCALISE_EVERY == 0 else None
            if T_anchor is None:
                return self._lose()
            self._velocity = np.eye(4)
            self._key, self.T_key_ref, self.T_cam_key, self.lost = self._anchor, np.eye(4), T_anchor, 0
            return self.T_cam_ref
        target = self._cloud(scene, colors)
        if degenerate(target):
            return self._lose()
        T, fitness = self._register(self._key, target, T, coarse=self.lost > 0)  # a lost pose is a rough guess
        good = fitness >= LOST_FITNESS and self._plausible(T)
        if not good or fitness < self.min_fitness:
            guess = (T if good else self.T_cam_key) @ self.T_key_ref  # the camera from the first frame's
            T_anchor, fit_anchor = self._register(self._anchor, target, guess, coarse=self.lost > 0 or not good)
            if fit_anchor >= self.min_fitness and self._plausible(T_anchor @ np.linalg.inv(self.T_key_ref)):
                self._velocity = np.eye(4) if self.lost else T_anchor @ np.linalg.inv(self.T_cam_ref)
                self._key, self.T_key_ref, self.T_cam_key, self.lost = self._anchor, np.eye(4), T_anchor, 0
                return self.T_cam_ref
        if not good:
            return self._lose()
        self._velocity = np.eye(4) if self.lost else T @ np.linalg.inv(self.T_cam_key)
        self.T_cam_key, self.lost = T, 0
        if fitness < self.min_fitness:  # the keyframe is leaving the view: start a new one
            self._set_keyframe(scene, colors)
        return self.T_cam_ref

    def _features(self, points: np.ndarray):
        import open3d as o3d

        cloud = to_cloud(points).voxel_down_sample(RELOCALISE_VOXEL)
        cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2 * RELOCALISE_VOXEL, max_nn=30))
        fpfh = o3d.pipelines.registration.compute_fpfh_feature(
            cloud, o3d.geometry.KDTreeSearchParamHybrid(radius=5 * RELOCALISE_VOXEL, max_nn=100))
        return cloud, fpfh

    def _relocalise(self, scene: np.ndarray, colors: np.ndarray | None) -> np.ndarray | None:
        """T_cam_ref found without a guess (a lost camera may have turned far): FPFH features matched
        by RANSAC against the first frame's scene, refined by ICP; None unless it fits well and the
        camera can have got there since its last pose."""
        import open3d as o3d

        reg = o3d.pipelines.registration
        if self._anchor_features is None:
            self._anchor_features = self._features(np.asarray(self._anchor.points))
        target = self._cloud(scene, colors)
        if degenerate(target):
            return None
        (src, src_f), (dst, dst_f) = self._anchor_features, self._features(scene)
        d = 1.5 * RELOCALISE_VOXEL
        o3d.utility.random.seed(0)  # the same recording, the same poses
        with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):  # its warnings go to stdout
            result = reg.registration_ransac_based_on_feature_matching(
                src, dst, src_f, dst_f, True, d, reg.TransformationEstimationPointToPoint(False), 3,
                [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9), reg.CorrespondenceCheckerBasedOnDistance(d)],
                reg.RANSACConvergenceCriteria(20000, 0.999))
        T, fitness = self._register(self._anchor, target, result.transformation, coarse=True)
        if fitness < self.min_fitness or not self._plausible(T @ np.linalg.inv(self.T_key_ref)):
            return None
        return T if self._colours_agree(T, target) else None

    def _colours_agree(self, T: np.ndarray, target) -> bool:
        """Whether the first frame's scene, placed by T_cam_ref, has the colours of the points it lands on
        (median grey difference within RELOCALISED_COLOUR): a relocalisation can slide the scene along
        its own surfaces -- the table, a cabinet's faces -- and fit them well (16 cm off in a synthetic
        pull-drawer, grey 0.042 off; the right ones 0.005-0.017).  Without colours, no test."""
        if not (self._anchor.has_colors() and target.has_colors()):
            return True
        placed = geo.transform_points(T, np.asarray(self._anchor.points))
        gap, j = cKDTree(np.asarray(target.points)).query(placed, distance_upper_bound=SCENE_ICP_DISTANCES[-1])
        on = np.isfinite(gap)
        grey = np.asarray(self._anchor.colors)[on].mean(axis=1) - np.asarray(target.colors)[j[on]].mean(axis=1)
        return bool(on.any()) and float(np.median(np.abs(grey))) <= RELOCALISED_COLOUR

    def _plausible(self, T: np.ndarray) -> bool:
        """A fit (camera from the keyframe's) that moves the camera farther than a person can in the
        frames since the last good one has slid along the table or locked onto the wrong structure."""
        step = np.asarray(T) @ np.linalg.inv(self.T_cam_key)
        frames = min(self.lost + 1, CAMERA_REACH)
        return (np.linalg.norm(step[:3, 3]) < CAMERA_STEP[0] * frames
                and geo.rotation_angle(step[:3, :3]) < CAMERA_STEP[1] * frames)

    def _lose(self) -> None:
        self.lost += 1
        return None
