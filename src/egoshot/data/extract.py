"""``egoshot extract``: one egocentric RGB-D recording -> an object-relative demonstration.

The steps (core paper sec. 4.1; interaction-centric paper sec. III-A..C):

1. Hands: a detector per frame (MediaPipe or the simulated one); frames whose hand label differs
   from the demo's hand (a left/right switch) are dropped; each kept hand is placed in 3D from its
   keypoints, its metric shape and the depth (``lift_hand``), unless its depth and its size in the
   image disagree (``apparent_scale``); the gripper pose comes from the thumb and index tips.
2. Objects: at the first frame with a hand, the table plane is fitted and what stands on it is
   clustered (or the recording's masks/ give the objects); the cluster that holds the hand is the
   hand.  The camera's motion comes from the static scene (robust ICP against keyframes), without
   the hand (its lifted bones, and its region in the image, forearm included), without what the
   hand moves, and without the places that what it moved has left; objects stay put in that world
   unless a portable one is held (then it moves with the hand); a portable one gets small ICP
   corrections where the hand is away from it (a fixed one is held by the static scene itself).
3. Object-relative motion: T_obj_gripper = T_cam_obj^-1 T_cam_gripper per frame, so the camera's
   motion cancels; it is smoothed without lag (centred filters, never across an event).
4. Keyframes where the observed surface of the thumb and index tips comes within 5 mm of an
   object (with hysteresis), segments by PELT on [v, w, d], directional actions.

Nothing is written unless every step succeeds.
"""

from __future__ import annotations

import json
import time
from collections import Counter, deque
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from egoshot import __version__
from egoshot import geometry as geo
from egoshot.data.demo import Demo
from egoshot.errors import UserError
from egoshot.io import atomic_folder
from egoshot.motion.gripper import INDEX_TIP, THUMB_TIP, gripper_from_hand, palm_from_hand
from egoshot.motion.keyframes import (EventConfig, SegmentConfig, change_points, closed_status, gripper_events,
                                      interaction_segments, interaction_signals)
from egoshot.motion.trajectory import directional_actions, smooth_poses, smooth_series
from egoshot.perception.lifting import apparent_scale, lift_hand
from egoshot.perception.segmentation import Plane, backproject, cluster_objects, colors_at, fit_table
from egoshot.perception.tracking import MAX_STEP, RELEASE_STEP, ObjectTracker, SceneOdometry, object_frame, settle
from egoshot.recording.reader import Recording

MAX_RANGE = 1.5  # m: depth beyond this is the room, not the task
FAR = 0.15  # m: distances are capped here (no hand near the object counts as this far)
FINGER_RADIUS = 0.008  # m: a fingertip keypoint is the joint centre, this far inside the skin
TABLE_CLEARANCE = 0.008  # m: points this low in an object's frame are the table it stands on
ON_MODEL = 0.005  # m: a scene point this close to an object's model is the object (3 mm let the depth noise of
# a lid under fingers hovering 2 cm above it read as a gap of 1-3 mm: a grasp 200 frames early; 7 mm hides
# fingertips at contact: closes 9 frames late)
HAND_CLEARANCE = 0.025  # m: scene points this close to the hand's keypoints or bones are the hand
FOREARM = (0.30, 0.05)  # m: length and radius of the forearm behind the wrist, removed like the hand
MOVING_PART = 0.15  # m: while the fingers hold a fixed object, the scene this near them may move with them
CARRIED = 0.08  # m: a carried object is within this of where it was a frame ago, when the hand is not seen
CARRIED_MARGIN = 0.02  # m: ...and within this of its bounding sphere where the hand holding it is seen
SEE_THROUGH = 0.02  # m: depth this far behind a model point shows it is no longer there
REACH = 0.03  # m: a pinch point this close to an object's surface is at it (fingers on it, maybe hidden)
TAKEN_SHARE, TAKEN_WITHIN = 0.6, 60  # an object this much seen through within 2 s of a reach is taken
# (later too, where the hand has not been seen AWAY from it since: a hand hidden near an object, glimpsed
# 6-8 cm off it, may still take it; open-box-1-calm's hand, hidden 400 frames, does)
AWAY = 0.10  # m
# A portable object seen gone where the hand was not seen taking it is looked for between the fingers
# (``_found_at_hand``): ICP from its centre at the pinch, turned by each of these, accepted at this fitness
# and within this of the pinch.
FOUND_TURNS, FOUND_FITNESS, FOUND_NEAR = np.radians([0, 90, 180, 270]), 0.5, 0.04
FOUND_CLEARANCE = 0.012  # m: the scene this near the hand's bones (joint centres) is its fingers
STAY_GAP = 10  # frames: the pinch unseen for up to this long between two frames at an object stayed there
STEADY_FRAMES, GRASP_OUTLIER = 5, np.radians(30)  # a grasp's rotation is judged against the hand's last
# 5 frames at the object (the gripper's rotations 8-16 deg apart in a synthetic pour)
GRASP_FRAMES = 3  # a grasp's place is the median of the pinch's last 3 frames at the object: one frame's can
# be 2 cm off (in a synthetic pour, 1.7 cm in height, its neighbours 0.5), and more frames lag the arrival
HOLD_OUTLIER = np.radians(45)  # a held object's grip is the mean of its hold's fingertip rotations this near
# their medoid (one frame's can be 100 deg off)
GRIPPED_PART = 0.04  # m: the model this near the fingertips is what they hold of a fixed object
SCALE_BAND = (0.65, 1.25)  # a lifted hand projecting outside this share of its detected size (against the
# take's median: the detector's metric shape is an average hand, not this one) was put on the wrong surface:
# mostly one in front of it; a depth from behind the hand is rarer (measured on synthetic takes: 0.7-1.2 fine).
SCALE_FROM = 10  # the take's median is judged from its 10th lifted hand on; before, every hand is kept
HAND_IMAGE = (0.25, 0.4, 3.0)  # the hand's region in the image, in palm lengths (wrist to middle knuckle,
# in pixels): its bones dilated by 0.25, and its forearm a band 0.4 each side of its axis, 3 long (a forearm
# is about 2.7 palms; the band follows the palm's foreshortening)
ODOMETRY_SAMPLE = 4  # the camera's motion from every 4th scene point: a few still in each 1.25 cm voxel, and
# the static scene's masks cost a quarter (measured: 9.4 -> 11.8 frames/s, the scores as before; README)
BONES = ((0, 1), (1, 2), (2, 3), (3, 4), (0, 5), (5, 6), (6, 7), (7, 8), (5, 9), (9, 10), (10, 11), (11, 12),
         (9, 13), (13, 14), (14, 15), (15, 16), (13, 17), (0, 17), (17, 18), (18, 19), (19, 20))


@dataclass
class ExtractConfig:
    hands: str = "mediapipe"  # or "simulated" (synthetic recordings only)
    # Frames of the centred Savitzky-Golay filters: over 0.3 s (at 30 fps) for the fingers' opening that times
    # events, over 0.8 s for the demo's trajectory (and the segments' signals, whose changes came and went
    # with a 9-frame filter's noise).  The lift's error is about 1 cm a frame, and 9
    # frames leave half of it; 25 took the benchmark's median position error 1.37 -> 1.28 cm and rotation
    # error 12.8 -> 10.3 deg (21-35 frames alike; 45 bend the hand's own motion).  Its rotations over
    # 1.6 s: a pinch's jaw axis runs between fingertips 2 cm apart, so a lift's error turns it by 26 deg
    # (median, raw, while open-box's lid is held) and it wandered 16-25 deg every 0.5 s where the true
    # hand turned 1-3; 49 frames took the held frames' median error 11.1 -> 7.8 deg (pull-drawer 8.4 ->
    # 6.6; 61 and 91 barely better) with the positions untouched.
    smoothing_window: int = 9
    trajectory_window: int = 25
    rotation_window: int = 49
    depth_stride: int = 2  # use every 2nd depth pixel in rows and columns for the scene cloud
    hold_distance: float = 0.008  # m: the hand this close to an object => it moves with the hand
    events: EventConfig = field(default_factory=EventConfig)
    segments: SegmentConfig = field(default_factory=SegmentConfig)
    seed: int = 0
    allow_no_events: bool = False  # for diagnosis: keep a demo in which the hand never touches an object


def _segment_distance(points: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance of each point (P, 3) to each segment a[j]-b[j] ((S, 3) each): (P, S)."""
    a, b = np.atleast_2d(a), np.atleast_2d(b)
    ab = b - a
    ap = points[:, None, :] - a[None]
    t = np.clip(np.einsum("psk,sk->ps", ap, ab) / np.maximum(np.einsum("sk,sk->s", ab, ab), 1e-12), 0, 1)
    return np.linalg.norm(ap - t[..., None] * ab[None], axis=2)


def _near_segment(points: np.ndarray, a: np.ndarray, b: np.ndarray, radius: float) -> np.ndarray:
    """Which points (P, D) lie within ``radius`` of the segment a-b; only those in its box are measured."""
    inside = np.all((points > np.minimum(a, b) - radius) & (points < np.maximum(a, b) + radius), axis=1)
    near = np.zeros(len(points), bool)
    near[inside] = _segment_distance(points[inside], a, b)[:, 0] < radius
    return near


def hand_points(points: np.ndarray, kp: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """(the hand's points, the rest, without the forearm): near the hand's bones, with clearance."""
    if kp is None or not len(points):
        return points[:0], points
    hand = np.zeros(len(points), bool)
    centre = kp.mean(axis=0)
    near = np.flatnonzero(np.linalg.norm(points - centre, axis=1)
                          < np.linalg.norm(kp - centre, axis=1).max() + HAND_CLEARANCE)
    bones = np.array(BONES)
    hand[near] = _segment_distance(points[near], kp[bones[:, 0]], kp[bones[:, 1]]).min(axis=1) < HAND_CLEARANCE
    back = kp[0] - kp[9]
    back /= max(np.linalg.norm(back), 1e-9)
    arm = _near_segment(points, kp[0], kp[0] + FOREARM[0] * back, FOREARM[1])
    return points[hand], points[~hand & ~arm]


def outside_hand_image(points: np.ndarray, keypoints_px: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Which camera-frame points lie outside the hand and its forearm as the image shows them: the
    detected keypoints' bones and palm, dilated, and a band from the wrist away from the fingers
    (sizes: HAND_IMAGE).  It needs no depth: the hand of a frame whose lift failed or was dropped, and
    the fringe a noisy lift leaves, are kept out of the static scene all the same."""
    import cv2

    px = np.asarray(keypoints_px, float)
    back = px[0] - px[9]  # from the middle knuckle to the wrist, and on along the forearm
    palm = max(np.linalg.norm(back), 1.6 * np.linalg.norm(px[5] - px[17]), 1.0)
    bones = [(px[a], px[b], HAND_IMAGE[0] * palm) for a, b in BONES + ((0, 9), (0, 13), (1, 5))]  # and the palm
    forearm = px[0] + HAND_IMAGE[2] * palm * back / max(np.linalg.norm(back), 1e-9)
    bones.append((px[0], forearm, HAND_IMAGE[1] * palm))
    # Drawn as round-capped thick lines (every pixel within its radius of a bone) into a mask over their box,
    # where each point looks up its pixel (within a pixel of each point's distance to 25 segments, in a third
    # of the time).
    ends = np.array([e for a, b, _ in bones for e in (a, b)])
    reach = np.ceil(max(radius for _, _, radius in bones)) + 1
    lo, hi = np.floor(ends.min(axis=0) - reach).astype(int), np.ceil(ends.max(axis=0) + reach).astype(int)
    mask = np.zeros((hi[1] - lo[1] + 1, hi[0] - lo[0] + 1), np.uint8)

    def fixed(p):  # a pixel position in the mask, with 4 fractional bits (cv2.line's shift=4)
        return tuple(np.round(16 * (p - lo)).astype(int).tolist())

    for a, b, radius in bones:
        cv2.line(mask, fixed(a), fixed(b), 1, max(1, 2 * int(radius)), cv2.LINE_8, 4)
    q = np.round(geo.project(points, None, K)[0]).astype(int) - lo
    inside = np.all((q >= 0) & (q < [mask.shape[1], mask.shape[0]]), axis=1)
    out = np.ones(len(points), bool)
    out[inside] = mask[q[inside, 1], q[inside, 0]] == 0
    return out


def odometry_sample(rest: np.ndarray, keypoints_px: np.ndarray | None, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(every ODOMETRY_SAMPLE-th of the scene points ``rest`` the lifted hand left, which of them lie
    outside the hand's image region): the camera's motion is measured on these (all of them where no hand
    was detected)."""
    sample = rest[::ODOMETRY_SAMPLE]
    if keypoints_px is None:
        return sample, np.ones(len(sample), bool)
    return sample, outside_hand_image(sample, keypoints_px, K)


def seen_through(model_cam: np.ndarray, depth: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(gone, in_view) per model point (camera frame): gone where the depth lies well behind it -- that
    part has moved away (an opened lid, a pulled drawer front, an object picked up) and fingers near
    where it was touch nothing.  Points hidden behind something in front, or out of view, are not gone."""
    h, w = depth.shape
    z = np.maximum(model_cam[:, 2], 1e-3)
    u = np.round(model_cam[:, 0] / z * K[0, 0] + K[0, 2]).astype(int)
    v = np.round(model_cam[:, 1] / z * K[1, 1] + K[1, 2]).astype(int)
    inside = (u >= 0) & (u < w) & (v >= 0) & (v < h) & (model_cam[:, 2] > 0)
    seen = np.zeros(len(model_cam))
    seen[inside] = depth[v[inside], u[inside]]
    return seen > z + SEE_THROUGH, inside & (seen > 0)


def hand_object_distance(hand: np.ndarray, kp: np.ndarray | None, model: cKDTree, T_cam_obj: np.ndarray) -> float:
    """The gap (m) between the object's model (a tree of its camera-frame points) and the observed
    surface of the thumb's and the index finger's tips -- the larger of the two, since a pinch needs
    both -- robust to stray points.

    Hand points that lie on the model (within ON_MODEL: its depth noise) are the object itself, seen
    between the fingers; those at the table (the object frame's z = 0) are the table.  A fingertip with
    no point off the model is hidden (inf: no evidence).
    """
    if kp is None or len(hand) == 0:
        return np.inf
    hand = hand[geo.transform_points(np.linalg.inv(T_cam_obj), hand)[:, 2] > TABLE_CLEARANCE]
    gaps = []
    for a, b in ((THUMB_TIP - 1, THUMB_TIP), (INDEX_TIP - 1, INDEX_TIP)):
        tip = hand[_segment_distance(hand, kp[a], kp[b])[:, 0] < HAND_CLEARANCE]
        if not len(tip):
            gaps.append(np.inf)  # this fingertip is not seen
            continue
        d = model.query(tip)[0]
        d = np.sort(d[d > ON_MODEL]) - ON_MODEL  # the gap beyond the model's own thickness
        gaps.append(float(d[min(2, len(d) - 1)]) if len(d) else np.inf)  # all on the object: the tip is hidden
    return max(gaps)


@contextmanager
def _detector(rec: Recording, config: ExtractConfig):
    """detect(i, rgb) -> hands, closed after the frames."""
    if config.hands == "simulated":
        from egoshot.perception.hands import SimulatedHandDetector

        dets = SimulatedHandDetector.from_recording(rec.path, seed=config.seed).detect_all()
        yield lambda i, rgb: [] if dets[i] is None else [dets[i]]
    elif config.hands == "mediapipe":
        from egoshot.perception.mediapipe_hands import MediaPipeHandDetector

        mp = MediaPipeHandDetector(video=True)
        try:
            yield lambda i, rgb: mp.detect(rgb, timestamp_ms=round(1000 * i / rec.fps))
        finally:
            mp.close()  # its graph, left to the interpreter's exit, fails to shut down
    else:
        raise UserError(f"unknown hand detector {config.hands!r}: use mediapipe or simulated")


READ_AHEAD = 4  # frames read and searched for hands ahead of the one being tracked


@contextmanager
def _read_ahead(rec: Recording, detect, config: ExtractConfig):
    """An iterator of (i, rgb, depth, scene, hands) over every frame, in order (scene: its points within
    reach, camera frame).  Reading the frames, their points and their hands run in one worker thread a
    few frames ahead of the rest, so on two cores the detector's time overlaps the tracking's (one
    worker: a video-mode detector takes its frames in order)."""
    from concurrent.futures import ThreadPoolExecutor

    def read(i):
        rgb, depth = rec.color(i), rec.depth(i)  # rgb: the detector's input, and the scene's pattern
        return i, rgb, depth, _scene(depth, rec.camera.color.K, config), detect(i, rgb)

    def frames():
        pending = deque(pool.submit(read, i) for i in range(min(READ_AHEAD, len(rec))))
        for i in range(READ_AHEAD, len(rec) + READ_AHEAD):
            frame = pending.popleft().result()  # re-raises the worker's error (a corrupt frame)
            if i < len(rec):
                pending.append(pool.submit(read, i))
            yield frame

    pool = ThreadPoolExecutor(max_workers=1)
    try:
        yield frames()
    finally:  # before the detector closes: it may be running on a frame no one will take
        pool.shutdown(wait=True, cancel_futures=True)


def _read_masks(rec: Recording, i: int) -> np.ndarray | None:
    path = rec.path / "masks" / f"{i:06d}.png"
    if not path.is_file():
        return None
    from PIL import Image

    mask = np.asarray(Image.open(path))
    if mask.shape[:2] != (rec.camera.height, rec.camera.width):
        raise UserError(f"{path}: mask is {mask.shape[1]}x{mask.shape[0]}, the frames are "
                        f"{rec.camera.width}x{rec.camera.height}")
    return mask if mask.ndim == 2 else mask[..., 0]


def extract(rec_path: str | Path, config: ExtractConfig = ExtractConfig(), progress: bool | None = None) -> Demo:
    """The demo of one recording (see the module docstring); raises UserError with what went wrong."""
    from tqdm import tqdm

    t_start = time.perf_counter()
    rec = Recording(rec_path)
    K = rec.camera.color.K
    n = len(rec)
    detections: list = [None] * n
    kp_cam = np.full((n, 21, 3), np.nan)
    trackers: list[ObjectTracker] = []
    T_cam_objs = np.full((0, n, 4, 4), np.nan)
    dist = np.full((0, n), np.inf)  # per object and frame: the hand's distance to it
    state = None
    plane = None
    use_masks = (rec.path / "masks").is_dir()
    scales: list[float] = []  # every lifted hand's apparent_scale so far
    with _detector(rec, config) as detect, _read_ahead(rec, detect, config) as frames:
        for i, rgb, depth, scene, hands in tqdm(frames, total=n, desc="extract", unit="frame",
                                         disable=None if progress is None else not progress):
            if hands:
                detections[i] = hands[0]
                previous = kp_cam[i - 1] if i and np.isfinite(kp_cam[i - 1, 0, 0]) else None
                kp = lift_hand(hands[0].keypoints, hands[0].shape, depth, K, hands[0].confidence, previous)
                if kp is not None:
                    scales.append(apparent_scale(kp, hands[0].keypoints, K))
                    if len(scales) < SCALE_FROM or SCALE_BAND[0] < scales[-1] / np.median(scales) < SCALE_BAND[1]:
                        kp_cam[i] = kp  # else its depth and its size in the image disagree: not placed
            kp = kp_cam[i] if np.isfinite(kp_cam[i, 0, 0]) else None
            masks = _read_masks(rec, i) if use_masks else None
            if state is None:
                if kp is None:
                    continue
                plane, found = _segment_objects(rec, i, depth, K, kp, masks, config)
                trackers = [ObjectTracker(name, cloud, object_frame(cloud, plane)) for name, cloud in found]
                sample, static = odometry_sample(hand_points(scene, kp)[1], hands[0].keypoints, K)
                odometry = SceneOdometry(sample[static], colors_at(sample[static], rgb, K))
                state = _Tracking(trackers, odometry, plane)
                T_cam_objs = np.full((len(trackers), n, 4, 4), np.nan)
                dist = np.full((len(trackers), n), np.inf)
            elif not state.step(depth, scene, rgb, K, kp, hands[0].keypoints if hands else None, masks, config,
                                i, dist):
                continue  # the camera's pose is lost in this frame: no object poses
            for k, tr in enumerate(trackers):
                T_cam_objs[k, i] = tr.T
    elapsed = time.perf_counter() - t_start
    return _assemble(rec, config, detections, kp_cam, trackers, T_cam_objs, dist, plane, elapsed)


def _segment_objects(rec, i, depth, K, kp, masks, config) -> tuple:
    """The table plane and the named object clouds (camera frame) at the reference frame i."""
    scene = backproject(depth, K, config.depth_stride)
    plane = fit_table(scene, seed=config.seed)
    if plane is None:
        raise UserError(f"{rec.path}: frame {i}: no table plane in the depth image ({len(scene)} valid depth "
                        "points); the table must be in view when the hand first appears")
    if masks is not None:
        labels = [v for v in np.unique(masks) if v != 0]
        found = [(f"object_{v}", hand_points(backproject(depth, K, config.depth_stride, masks == v), kp)[1])
                 for v in labels]
        found = [(name, c) for name, c in found if len(c) >= 20]
        if not found:
            raise UserError(f"{rec.path}/masks/{i:06d}.png: the mask marks no object with depth at frame {i}")
        return plane, found
    clusters = cluster_objects(scene, plane)
    tree_hand = cKDTree(kp)
    objects = [c for c in clusters if tree_hand.query(c, distance_upper_bound=0.04)[0].min() > 0.04]
    if not objects:
        raise UserError(f"{rec.path}: frame {i} (the first with a hand): nothing but the hand stands on the table "
                        f"({len(clusters)} clusters); the object must be in view, or give masks/ (one PNG per frame)")
    return plane, [(f"object_{k}", c) for k, c in enumerate(objects)]


def _scene(depth: np.ndarray, K: np.ndarray, config: ExtractConfig) -> np.ndarray:
    """The frame's points within reach of the person (farther is the room, not the task)."""
    pts = backproject(depth, K, config.depth_stride)
    return pts[pts[:, 2] < MAX_RANGE]


class _Tracking:
    """The objects' poses frame after frame.

    The camera's motion comes from the static scene (``SceneOdometry``).  An object stays where it is
    in the first camera's frame (the world) unless the fingers hold it and it is portable: then it
    moves with the hand.  Where the hand is away from a portable object, ICP corrects its pose a little
    (it may have been moved unseen).  A fixed one is not corrected: the odometry's static scene holds it
    already, and its own ICP only jitters (a cabinet whose drawer is out: +-5-19 mm a frame along the
    pull, doubling the gripper's error in pull-drawer-1-shaky).  A released object is put down upright
    and may be corrected more, once: its carried pose holds the hand's rotation noise times the lever arm.
    """

    def __init__(self, trackers: list[ObjectTracker], odometry: SceneOdometry, plane: Plane):
        self.trackers, self.odometry, self.plane = trackers, odometry, plane  # plane: first camera's frame
        self.T_ref_obj = [tr.T.copy() for tr in trackers]  # in the first camera's frame
        self.held: list[np.ndarray | None] = [None] * len(trackers)  # T_hold_obj while held
        self.released = [False] * len(trackers)  # put down, not yet re-measured
        self.apart = [0] * len(trackers)  # frames in a row the fingertips are seen away from each object
        self.grasp_width: list[list[float]] = [[] for _ in trackers]  # pinch widths since each was gripped
        self.reached: list[tuple[int, int, np.ndarray] | None] = [None] * len(trackers)
        # (first frame, last frame, T_hold_obj) of the last stay of the pinch at each portable
        # object: if it is then taken away unseen, the hand took it; its fingers closed on arrival
        self.away = [0] * len(trackers)  # samples in a row the hand is seen AWAY from each since that stay,
        # kept at 2 once it is: then it did not take it, however long it was hidden after
        self.in_place = [0] * len(trackers)  # the last frame each was seen where it stood
        self.part: list[np.ndarray | None] = [None] * len(trackers)  # a fixed object's gripped part (a
        # drawer's handle, a lid's edge), gripper frame: it may move with the hand
        self.at_object = [deque(maxlen=STEADY_FRAMES) for _ in trackers]  # (frame, T_obj_hold) of the
        # last frames with the pinch at each portable object, for the grasp

    def _take(self, k: int, T_hold_obj: np.ndarray) -> None:
        """Object k moves with the hand (its hold: the pinch, turned as the palm) from now on, and where
        it stood is no longer static scene."""
        self.held[k] = T_hold_obj
        self.at_object[k].clear()
        self.odometry.forget(self.T_ref_obj[k][:3, 3], self.trackers[k].radius + CARRIED_MARGIN)

    def _pinch_seen(self, k: int, i: int, gap: float, T_hold: np.ndarray) -> None:
        """The pinch seen in frame i ``gap`` from portable object k's surface: at it (REACH: a stay there,
        maybe a grasp), or AWAY from it -- in two samples in a row, as one glimpse of a hand mostly hidden
        can be far off."""
        if gap < REACH:
            staying = self.reached[k] is not None and i - self.reached[k][1] <= STAY_GAP
            self.at_object[k].append((i, np.linalg.inv(self.trackers[k].T) @ T_hold))
            self.reached[k] = (self.reached[k][0] if staying else i, i, self._grasp(k, i, T_hold))
            self.away[k] = 0
        elif self.away[k] < 2:
            self.away[k] = self.away[k] + 1 if gap > AWAY else 0

    def _may_have_taken(self, k: int, i: int) -> bool:
        """Whether portable object k, if seen gone in frame i, went with the hand: it is not held, and the
        pinch was at it within TAKEN_WITHIN frames or the hand has not been seen away from it since."""
        return self.held[k] is None and self.reached[k] is not None and (
            i - self.reached[k][1] <= TAKEN_WITHIN or self.away[k] < 2)

    def _grasp(self, k: int, i: int, T_hold: np.ndarray) -> np.ndarray:
        """T_hold_obj of a grasp of object k in frame i: the hand's hold as it is, unless its rotation is
        an outlier among its last frames at the object (over GRASP_OUTLIER from their medoid): then turned
        as the medoid.  One frame's lift can be far off (the fingertips' axis by 101 deg in a synthetic
        pour, its neighbours 8-16), and a carried object keeps it; so does its place, which is the median
        of the last GRASP_FRAMES.  The hold turns as the palm, not as the fingertips' axis, whose lift
        turns it more (``palm_from_hand``); it is at the pinch, which moves on the palm as fingers close."""
        T_obj_hold = np.linalg.inv(self.trackers[k].T) @ T_hold
        recent = [T for j, T in self.at_object[k] if i - j <= STAY_GAP]
        if len(recent) >= 3:
            rotations = [T[:3, :3] for T in recent]
            medoid = min(rotations, key=lambda a: sum(geo.rotation_distance(a, b) for b in rotations))
            if geo.rotation_distance(medoid, T_obj_hold[:3, :3]) > GRASP_OUTLIER:
                T_obj_hold = geo.make_T(medoid, T_obj_hold[:3, 3])
        if len(recent) >= GRASP_FRAMES:
            T_obj_hold[:3, 3] = np.median([T[:3, 3] for T in recent[-GRASP_FRAMES:]], axis=0)
        return np.linalg.inv(T_obj_hold)

    def _holding(self, besides: int | None = None) -> bool:
        """Whether the fingers hold something (but object ``besides``): a portable object, or a fixed one's part."""
        return any((self.held[j] is not None or self.part[j] is not None) for j in range(len(self.trackers))
                   if j != besides)

    def _found_at_hand(self, k: int, scene: np.ndarray, kp: np.ndarray) -> np.ndarray | None:
        """Portable object k's pose (camera frame) between the fingers of the lifted hand ``kp``, where it
        is seen gone from where it stood and the hand was not seen taking it: taken in a reach the camera
        did not see (open-box-2's part, its hand hidden for 70 frames while it took it).  ICP of its model
        from its centre at the pinch, turned about its up axis by each of FOUND_TURNS, on the ``scene``
        about the pinch less what lies within FOUND_CLEARANCE of the hand's bones (the scene less the
        hand, with the clearance that keeps a hand out of the static scene, kept 4-90 of the 200-470
        points seen of that part); the best fit over FOUND_FITNESS that moved less than FOUND_NEAR from
        its guess, else None."""
        tr, T_was = self.trackers[k], self.trackers[k].T
        pinch = kp[[THUMB_TIP, INDEX_TIP]].mean(axis=0)
        near = tr.near(scene, geo.make_T(p=pinch), margin=FOUND_NEAR)
        bones = np.array(BONES)
        near = near[_segment_distance(near, kp[bones[:, 0]], kp[bones[:, 1]]).min(axis=1) > FOUND_CLEARANCE]
        if len(near) < 0.2 * len(tr.points):
            return None
        centre, best, best_fit = tr.points.mean(axis=0), None, FOUND_FITNESS
        for turn in FOUND_TURNS:  # about its own up axis: it stood upright
            T0 = T_was.copy()
            T0[:3, :3] = T_was[:3, :3] @ geo.axis_angle_to_matrix([0.0, 0.0, turn])
            T0[:3, 3] += pinch - geo.transform_points(T0, centre[None])[0]
            T, fitness = tr.locate(near, T0)
            if fitness >= best_fit and np.linalg.norm(T[:3, 3] - T0[:3, 3]) < FOUND_NEAR:
                best, best_fit = T, fitness
        return best

    def _correct(self, k: int, points: np.ndarray, T: np.ndarray, T_cam_ref: np.ndarray, max_step) -> bool:
        """Object k's pose by ICP from the prediction T against the scene ``points`` about it (the hand
        removed, the table left out), corrected by up to ``max_step``; False where it is not."""
        tr = self.trackers[k]
        near = tr.near(points, T)
        near = near[geo.transform_points(np.linalg.inv(T), near)[:, 2] > TABLE_CLEARANCE]
        if not tr.update(near, T, max_step=max_step):
            return False
        self.T_ref_obj[k] = np.linalg.inv(T_cam_ref) @ tr.T
        return True

    def _remeasure(self, k: int, rest: np.ndarray, T_cam_ref: np.ndarray) -> None:
        """Object k's pose against the scene (``rest``), corrected by up to RELEASE_STEP: a hand that comes
        into view already holding it may have moved it unseen (3.4 cm in a synthetic insert-tube, where the
        grasp then kept that offset through the carry)."""
        if self._correct(k, rest, self.trackers[k].T, T_cam_ref, RELEASE_STEP):
            self.at_object[k].clear()  # the pinch's places at it were measured against the old pose

    def step(self, depth, scene, rgb, K, kp, kp_px, masks, config, i, dist) -> bool:
        """Frame i (scene: its points within reach; kp: the lifted hand, kp_px: the detected one); False
        if the camera's pose cannot be found in it."""
        hand, rest = hand_points(scene, kp)
        T_grip = gripper_from_hand(kp)[0] if kp is not None else None
        # What a held object moves with: the pinch, turned as the palm (``palm_from_hand``).
        T_hold = geo.make_T(palm_from_hand(kp)[:3, :3], T_grip[:3, 3]) if kp is not None else None
        pinch = kp[[THUMB_TIP, INDEX_TIP]].mean(axis=0) if kp is not None else None
        pulling = pinch is not None and any(p is not None for p in self.part)
        # What moves with the hand is not the static scene: the hand as the image shows it,
        sample, static = odometry_sample(rest, kp_px, K)
        if pulling:  # what the fingers pull or lift,
            static &= np.linalg.norm(sample - pinch, axis=1) > MOVING_PART
        for k, tr in enumerate(self.trackers):  # and what they carry (about where it was, if the hand is unseen)
            if self.held[k] is not None:
                T, margin = (tr.T, CARRIED) if T_hold is None else (T_hold @ self.held[k], CARRIED_MARGIN)
                static &= np.linalg.norm(sample - T[:3, 3], axis=1) > tr.radius + margin
        still = sample[static]
        T_cam_ref = self.odometry.update(still, colors_at(still, rgb, K))
        if T_cam_ref is None:
            return False
        if pulling:  # nor is it, from now on, where it was
            self.odometry.forget(geo.transform_points(np.linalg.inv(T_cam_ref), pinch[None])[0], MOVING_PART)
        for k, tr in enumerate(self.trackers):
            if self.held[k] is not None and T_hold is not None:
                self.T_ref_obj[k] = np.linalg.inv(T_cam_ref) @ T_hold @ self.held[k]
            T = T_cam_ref @ self.T_ref_obj[k]
            if tr.portable and self.held[k] is None and not len(tr.near(hand, T)):  # a fixed one: see the docstring
                points = rest if masks is None else backproject(depth, K, config.depth_stride,
                                                                masks == int(tr.name.split("_")[1]))
                if self._correct(k, points, T, T_cam_ref, RELEASE_STEP if self.released[k] else MAX_STEP):
                    self.released[k] = False
            tr.hold(T_cam_ref @ self.T_ref_obj[k])
        models = []
        for k, tr in enumerate(self.trackers):
            model = tr.points_cam()
            gone, in_view = seen_through(model, depth, K)
            taken = self.held[k] is None and in_view.sum() >= 30 and gone.sum() > TAKEN_SHARE * in_view.sum()
            if taken and self._may_have_taken(k, i):  # taken away, unseen
                arrived, left, T_hold_obj = self.reached[k]
                self._take(k, T_hold_obj)
                dist[k, arrived:left + 1] = 0.0  # the fingers were on it while the pinch stayed, hidden
                self.reached[k] = None
            elif taken and tr.portable and T_hold is not None and not self._holding():  # back with it?
                T_found = self._found_at_hand(k, scene, kp)
                if T_found is not None:
                    self.T_ref_obj[k] = np.linalg.inv(T_cam_ref) @ T_found
                    self._take(k, np.linalg.inv(T_hold) @ T_found)
                    tr.hold(T_found)
                    model = tr.points_cam()
                    dist[k, self.in_place[k] + 1:i] = 0.0  # it left with the fingers on it, since last seen there
            elif self.held[k] is None and in_view.sum() >= 30:
                self.in_place[k] = i
            if self.held[k] is None:  # a held model moves with the hand's noisy pose: nothing to see through
                model = model[~gone]
            if self.part[k] is not None and T_grip is not None:  # the gripped part has moved with the hand
                model = np.concatenate([model, geo.transform_points(T_grip, self.part[k])])
            models.append(cKDTree(model))  # each frame's model, queried by every object's distance
            if T_grip is not None and tr.portable and self.held[k] is None and len(model):
                self._pinch_seen(k, i, models[k].query(T_grip[:3, 3])[0], T_hold)
        for k, tr in enumerate(self.trackers):
            fingers = hand
            for j, other in enumerate(models):  # what the fingers hold (or just put down) is not the hand
                if j != k and other.n and len(fingers):
                    fingers = fingers[other.query(fingers, distance_upper_bound=ON_MODEL)[0] > ON_MODEL]
            dist[k, i] = hand_object_distance(fingers, kp, models[k], tr.T)
        if T_grip is None:
            return True  # holding is judged only where the hand is seen
        # An online guess of what the fingers hold, for the prediction only (the events come later).
        nearest = int(np.argmin(dist[:, i]))
        width = float(np.linalg.norm(kp[THUMB_TIP] - kp[INDEX_TIP]))
        ev = config.events
        for k, tr in enumerate(self.trackers):
            grasp = self.grasp_width[k]
            widening = (width - np.median(grasp)) / 2 if len(grasp) >= ev.grasp_frames else 0.0
            if (self.held[k] is not None or self.part[k] is not None) and len(grasp) < ev.grasp_frames:
                grasp.append(width)
            if np.isfinite(dist[k, i]) or widening > ev.release_gap:  # let go, as the events judge it
                band = ev.carried_open if self.held[k] is not None else ev.open_above
                self.apart[k] = self.apart[k] + 1 if dist[k, i] > band or widening > ev.release_gap else 0
            grips = k == nearest and dist[k, i] < config.hold_distance and not self._holding(besides=k)
            if grips and tr.portable and self.held[k] is None:
                if not any(0 < i - j <= STAY_GAP for j, _ in self.at_object[k]):  # it arrived unseen
                    self._remeasure(k, rest, T_cam_ref)
                self._take(k, self._grasp(k, i, T_hold))
            elif grips and not tr.portable and self.part[k] is None:
                model = tr.points_cam()
                patch = model[np.linalg.norm(model - pinch, axis=1) < GRIPPED_PART]
                self.part[k] = geo.transform_points(np.linalg.inv(T_grip), patch)
            elif self.apart[k] >= ev.open_frames:
                if self.held[k] is not None:
                    self.T_ref_obj[k] = settle(self.T_ref_obj[k], self.plane, tr.points.mean(axis=0))
                    self.released[k] = True
                self.held[k] = self.part[k] = None
                self.grasp_width[k] = []
        return True


def _rigid_holds(T_obj_grip: np.ndarray, frames: np.ndarray, events: list[dict], name: str) -> np.ndarray:
    """The gripper in the frame of portable object ``name`` held, from each close on it to the next
    open: one pose, the hold's mean (of the rotations within HOLD_OUTLIER of their medoid).  Fingers
    that hold an object do not slide on it; the object turns with the palm (``_Tracking._grasp``), and
    the fingertips' axis, lifted about it, would make its carry in the frame of what it is carried to
    turn as that axis does: a synthetic pour's gripper, so seen every 0.5 s, turned 17-68 deg, the true
    hand 0-5 (in the true pour 14-45)."""
    out = T_obj_grip.copy()
    closes = [e["frame"] for e in events if e["object"] == name and e["event"] == "close"]
    for start in closes:
        end = min((e["frame"] for e in events if e["object"] == name and e["event"] == "open"
                   and e["frame"] > start), default=np.inf)
        held = (frames >= start) & (frames < end)
        if held.any():
            R = T_obj_grip[held, :3, :3]
            angles = geo.rotation_distances(R[:, None], R[None])
            near = angles[np.argmin(angles.sum(axis=1))] <= HOLD_OUTLIER  # of the medoid
            out[held] = geo.make_T(Rotation.from_matrix(R[near]).mean().as_matrix(),
                                   np.median(T_obj_grip[held, :3, 3], axis=0))
    return out


def _smooth_relative(T: np.ndarray, breaks: list[int], config: ExtractConfig) -> np.ndarray:
    """An object's pose in the interactive object's frame (N, 4, 4), smoothed as the gripper's trajectory
    is, over the frames where both are known, never across an event.  While the hand carries the
    interactive object, that object's pose is the hand's lift of each frame: raw, a carried container's
    pose relative to the plate it was poured on turned by 34 deg a frame (median; the truth 0.1), and
    the carry the policy learns in the plate's frame with it; smoothed, 2.5 deg a frame, and its tilt
    (the pour) off the truth's by 9 deg (median) rather than 16."""
    known = np.flatnonzero(np.isfinite(T[:, 0, 0]))
    out = T.copy()
    inverse = np.linalg.inv(T[known])  # smoothed as the interactive object seen from the other: its own
    out[known] = np.linalg.inv(smooth_poses(inverse, known, config.trajectory_window, breaks, config.rotation_window))
    return out


def _assemble(rec, config, detections, kp_cam, trackers, T_cam_objs, dist_all, plane, elapsed) -> Demo:
    n = len(rec)
    found = np.array([d is not None for d in detections])
    if not found.any():
        raise UserError(f"{rec.path}: no hand found in any of its {n} frames (detector: {config.hands}); the "
                        "hand doing the task must be in view")
    labels = Counter(d.handedness for d in detections if d is not None)
    hand = labels.most_common(1)[0][0]
    same_hand = np.array([d is not None and d.handedness == hand for d in detections])
    lifted = np.isfinite(kp_cam[:, 0, 0])
    tracked = np.isfinite(T_cam_objs[0, :, 0, 0]) if len(trackers) else np.zeros(n, bool)
    keep = same_hand & lifted & tracked
    frames = np.flatnonzero(keep)
    if len(frames) < 10:
        raise UserError(f"{rec.path}: a usable hand in only {len(frames)} of {n} frames (found in {found.sum()}, "
                        f"with depth in {lifted.sum()}); extraction needs the hand in view with valid depth")

    grip_cam = np.stack([gripper_from_hand(kp_cam[i])[0] for i in frames])
    width = np.linalg.norm(kp_cam[frames, THUMB_TIP] - kp_cam[frames, INDEX_TIP], axis=1)
    dist = dist_all[:, frames]
    distance = np.minimum(dist.min(axis=0), FAR)
    opening = smooth_series(width[:, None], frames, config.smoothing_window)[:, 0]
    pinch = np.stack([(np.linalg.inv(T_cam_objs[k, frames]) @ grip_cam)[:, :3, 3] for k in range(len(trackers))])
    events = gripper_events(dist, frames, config.events, opening, pinch, [t.portable for t in trackers], n)
    if not any(e["event"] == "close" for e in events) and not config.allow_no_events:
        raise UserError(f"{rec.path}: the hand never comes within {1000 * config.events.close_below:.0f} mm of an "
                        f"object ({len(trackers)} tracked; closest {1000 * distance.min():.0f} mm): no grasp to learn")
    main = next((e["object"] for e in events if e["event"] == "close"), 0)  # the first object grasped
    for e in events:
        e["object"] = trackers[e["object"]].name
    order = [main] + [k for k in range(len(trackers)) if k != main]
    names = [trackers[k].name for k in order]

    T_cam_obj = T_cam_objs[main]
    T_obj_grip_raw = np.linalg.inv(T_cam_obj[frames]) @ grip_cam
    if trackers[main].portable:
        T_obj_grip_raw = _rigid_holds(T_obj_grip_raw, frames, events, trackers[main].name)
    breaks = [e["frame"] for e in events]
    T_obj_grip = smooth_poses(T_obj_grip_raw, frames, config.trajectory_window, breaks, config.rotation_window)
    width = smooth_series(width[:, None], frames, config.trajectory_window, breaks)[:, 0]
    closed = closed_status(frames, events)
    actions = directional_actions(T_obj_grip, frames, rec.fps, closed)
    tip_distance = _tip_distance(T_obj_grip, width, trackers, order, T_cam_objs, frames)
    signals = interaction_signals(T_obj_grip, frames, rec.fps, tip_distance, closed, config.segments)
    cps = frames[change_points(signals, config.segments)]
    segments = interaction_segments(events, cps, int(frames[0]), config.segments.goal_margin)

    inv_main = np.linalg.inv(T_cam_obj)
    others = {trackers[k].name: _smooth_relative(inv_main @ T_cam_objs[k], breaks, config) for k in order[1:]}
    clouds = {"object": trackers[main].points}
    ref = int(np.flatnonzero(tracked)[0])
    for k in order[1:]:
        clouds[trackers[k].name] = geo.transform_points(others[trackers[k].name][ref], trackers[k].points)
    keypoints_px = {str(e["frame"]): np.round(detections[e["frame"]].keypoints, 1).tolist() for e in events
                    if detections[e["frame"]] is not None}
    meta = {"source": str(Path(rec.path).resolve()), "egoshot_version": __version__, "config": asdict(config),
            "keypoints_px": keypoints_px, "hand": hand, "frames_found": int(found.sum()),
            "frames_same_hand": int(same_hand.sum()),
            "frames_lifted": int(lifted.sum()), "frames_kept": int(len(frames)), "reference_frame": ref,
            "table_normal_cam": plane.normal.tolist(), "extract_seconds": elapsed,
            "frames_per_second": n / elapsed if elapsed > 0 else None}
    return Demo(fps=rec.fps, frames=frames, T_obj_gripper=T_obj_grip, width=width, closed=closed,
                distance=distance, actions=actions, hand_visible=keep, T_cam_obj=T_cam_obj, events=events,
                segments=segments, change_points=[int(c) for c in cps], objects=names, T_obj_other=others,
                clouds=clouds, camera=json.loads((Path(rec.path) / "camera.json").read_text()), meta=meta)


def _tip_distance(T_obj_grip, width, trackers, order, T_cam_objs, frames) -> np.ndarray:
    """The trajectory's fingertips' distance to the nearest object's model (m, capped): PELT's d(t).
    (Events use the fingertips' observed surface instead, which is exact at contact but noisier.)"""
    y = T_obj_grip[:, :3, 1]
    tips = T_obj_grip[:, None, :3, 3] + np.stack([-0.5, 0.5])[None, :, None] * width[:, None, None] * y[:, None]
    out = np.full(len(frames), FAR)
    T_cam_main = T_cam_objs[order[0], frames]
    for k in order:
        T_k_main = np.linalg.inv(T_cam_objs[k, frames]) @ T_cam_main
        local = np.einsum("mij,mtj->mti", T_k_main[:, :3, :3], tips) + T_k_main[:, None, :3, 3]
        d = cKDTree(trackers[k].points).query(local.reshape(-1, 3))[0].reshape(-1, 2).max(axis=1) - FINGER_RADIUS
        out = np.minimum(out, d)
    return out


def write_demo(demo: Demo, rec_path: str | Path, out: str | Path, force: bool = False) -> Path:
    """Save ``demo`` with its plots (keyframes drawn from the recording) and its LeRobot export."""
    from egoshot.data.lerobot import export_lerobot
    from egoshot.data.plots import write_demo_plots
    from egoshot.visualize import draw_hand

    rec = Recording(rec_path)
    task = json.loads((Path(rec_path) / "camera.json").read_text()).get("task", "manipulation task")
    with atomic_folder(out, force) as folder:
        demo.write_into(folder)
        keyframes = []
        for e in demo.events:
            image = rec.color(e["frame"])
            kp = demo.meta.get("keypoints_px", {}).get(str(e["frame"]))
            if kp is not None:
                image = draw_hand(image, np.asarray(kp))
            keyframes.append((f"#{e['frame']} {e['event']} {e['object']}", image))
        write_demo_plots(demo, folder / "plots", keyframes)
        export_lerobot(demo, folder / "lerobot", task)
    return Path(out)
