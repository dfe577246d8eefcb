"""Finding a known object in a new scene: an upright object model registered to an observed cloud.

Objects stand on the table, so the search is over the turn about the table normal (every 15 deg,
each refined by point-to-point ICP) rather than all rotations; the turn that explains the most of
both clouds wins.  The search runs on clouds thinned to COARSE_VOXEL, and only the turns that fit
about as well as its best are refined at full resolution (an executor's episode starts with this
search: at full resolution throughout it took 18 of a pull-drawer trial's 25 s).  An object that
looks alike under several turns (a cylinder, a sphere) is ambiguous: among the turns that fit about
as well as the best, the one whose ``facing`` direction points most toward ``toward`` (e.g. the
robot) is taken, as the person faced it in the demo.  An object narrower than SMALL (a grape) shows
no usable turn at all, and ICP slides on its partial views: it is turned to face ``toward`` and its
box is centred on the observed one.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from egoshot import geometry as geo
from egoshot.perception.segmentation import to_cloud

YAW_STEPS = 24
COARSE_VOXEL, FINE_VOXEL = 0.01, 0.004  # m: the clouds' thinning in the turn search, and when refining
ICP_DISTANCES = (0.03, 0.012)  # m: correspondence distance in the search, then when refining
INLIER = 0.01  # m: a point this close to the other cloud is explained by it
TIE = 0.05  # score difference within which two turns are a tie
REFINED = 6  # turns at most refined at full resolution, of those within 2 TIE of the search's best
SMALL = 0.06  # m: a model narrower than this shows no usable turn (a grape seen from one side)


@dataclass
class Registration:
    T_world_obj: np.ndarray
    score: float  # mean share of model and observed points within INLIER of the other cloud
    ambiguous: bool  # several turns fit about equally well


def _score(a: np.ndarray, b: np.ndarray, tree_b: cKDTree, tree_a: cKDTree) -> float:
    return 0.5 * (np.mean(tree_b.query(a)[0] < INLIER) + np.mean(tree_a.query(b)[0] < INLIER))


def register_upright(model: np.ndarray, observed: np.ndarray, facing: np.ndarray | None = None,
                     toward: np.ndarray | None = None, within: float | None = None,
                     floor: float | None = None) -> Registration:
    """T_world_obj placing ``model`` (P, 3; its own frame, z up, origin on the table) on ``observed``
    (Q, 3; world frame, z up).  ``facing``: a unit (x, y) direction in the model frame; ``toward``: a
    world point it should face when turns tie, and, with ``within`` (rad), one it is known to face
    to within that: turns facing further away are not considered (unless no turn is left).  ``floor``:
    the table's height under the object, where known; the object stands on it, so every fit is put
    back onto it (ICP slides a model onto another variant's rims and walls: pour-seasoning's shaker
    fitted to the jar 2-3 cm down, pull-drawer's wheel to the block 1.6 cm up)."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    crit = reg.ICPConvergenceCriteria(max_iteration=30)

    def thinned(voxel):
        src, dst = to_cloud(model).voxel_down_sample(voxel), to_cloud(observed).voxel_down_sample(voxel)
        return src, dst, np.asarray(src.points), np.asarray(dst.points), cKDTree(np.asarray(dst.points))

    def fitted(T, clouds, dist):
        src, dst, model_pts, obs_pts, tree_obs = clouds
        T = _upright(np.array(reg.registration_icp(src, dst, dist, T, reg.TransformationEstimationPointToPoint(),
                                                   crit).transformation))
        if floor is not None:
            T[2, 3] = floor
        moved = geo.transform_points(T, model_pts)
        return _score(moved, obs_pts, tree_obs, cKDTree(moved)), T

    coarse, fine = thinned(COARSE_VOXEL), thinned(FINE_VOXEL)
    model_pts, obs_pts = fine[2], fine[3]
    obs_centre = obs_pts.mean(axis=0)
    table_z = np.percentile(obs_pts[:, 2], 1) - np.percentile(model_pts[:, 2], 1) if floor is None else floor
    candidates = []
    for yaw in np.arange(YAW_STEPS) * 2 * np.pi / YAW_STEPS:
        R = geo.axis_angle_to_matrix([0.0, 0.0, yaw])
        p = obs_centre - R @ model_pts.mean(axis=0)
        candidates.append(fitted(geo.make_T(R, [p[0], p[1], table_z]), coarse, ICP_DISTANCES[0]))
    small = np.ptp(model_pts[:, :2], axis=0).max() < SMALL  # no turn to see (set to face ``toward`` below)
    if within is not None and facing is not None and toward is not None and not small:
        kept = [(s, T) for s, T in candidates if _facing_angle(T, facing, toward) <= within]
        candidates = kept or candidates
    best = max(s for s, _ in candidates)
    promising = sorted((c for c in candidates if c[0] >= best - 2 * TIE), key=lambda c: -c[0])
    refine = promising[:REFINED]
    if facing is not None and toward is not None:  # and the one a tie would be decided for (a cylinder's)
        refine.append(min(promising, key=lambda c: _facing_angle(c[1], facing, toward)))
    candidates = [fitted(T, fine, ICP_DISTANCES[1]) for _, T in refine]
    best = max(s for s, _ in candidates)
    ties = [(s, T) for s, T in candidates if s >= best - TIE]
    score, T = max(ties, key=lambda c: c[0])
    ambiguous = len(ties) > 1 and max(geo.rotation_distance(T[:3, :3], U[:3, :3]) for _, U in ties) > 0.3
    if facing is not None and toward is not None:
        to = np.asarray(toward, float)[:2] - T[:2, 3]
        if small:  # face ``toward``, about the centre
            yaw = np.arctan2(to[1], to[0]) - np.arctan2(facing[1], facing[0])
            R = geo.axis_angle_to_matrix([0.0, 0.0, yaw])
            # Partial views make ICP slide on a small object: centre its box on the observed box.
            c = 0.5 * (model_pts.min(axis=0) + model_pts.max(axis=0))
            o = 0.5 * (obs_pts.min(axis=0) + obs_pts.max(axis=0))
            T = geo.make_T(R, [*(o[:2] - (R @ c)[:2]), T[2, 3]])
        elif ambiguous:  # several turns fit: the one facing ``toward``
            score, T = min(ties, key=lambda c: _facing_angle(c[1], facing, toward))
    return Registration(T_world_obj=T, score=float(score), ambiguous=bool(ambiguous))


def _facing_angle(T: np.ndarray, facing: np.ndarray, toward: np.ndarray) -> float:
    """The angle between the placed model's ``facing`` direction and the direction to ``toward``."""
    d, to = T[:2, :2] @ np.asarray(facing, float), np.asarray(toward, float)[:2] - T[:2, 3]
    return float(np.arccos(np.clip(d @ to / max(np.linalg.norm(d) * np.linalg.norm(to), 1e-9), -1.0, 1.0)))


def _upright(T: np.ndarray) -> np.ndarray:
    """T with its z axis put back on world z (ICP on partial clouds may tilt it a little)."""
    x = T[:3, 0] - T[2, 0] * np.array([0.0, 0.0, 1.0])
    x /= max(np.linalg.norm(x), 1e-9)
    out = T.copy()
    out[:3, :3] = np.stack([x, np.cross([0.0, 0.0, 1.0], x), [0.0, 0.0, 1.0]], axis=1)
    return out
