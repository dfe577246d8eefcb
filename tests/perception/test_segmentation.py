"""Table plane fit, object clustering, ICP object tracking and camera odometry on synthetic and real RGB-D."""

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from egoshot import geometry as geo
from egoshot.perception.segmentation import Plane, backproject, cluster_objects, fit_table
from egoshot.perception.tracking import MAX_STEP, RELEASE_STEP, ObjectTracker, degenerate, object_frame, settle

REAL = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "real" / "tabletop_frames"

# The table seen by a camera pitched 45 degrees down, 0.5 m above it (OpenCV camera axes).
N = np.array([0.0, -1.0, -1.0]) / np.sqrt(2)  # up, toward the camera
E1, E2 = np.array([1.0, 0, 0]), np.array([0.0, 1.0, -1.0]) / np.sqrt(2)
C0 = -0.5 * N - 0.1 * E2  # a table point in front of the camera
TABLE = Plane(N, 0.5)


def _table(rng, spacing=0.005):
    a, b = np.meshgrid(np.arange(-0.4, 0.4, spacing), np.arange(-0.3, 0.3, spacing))
    pts = C0 + a.reshape(-1, 1) * E1 + b.reshape(-1, 1) * E2
    return pts + rng.normal(0, 0.001, pts.shape)


def _box(rng, size, at=(0.0, 0.0), spacing=0.003, bottom=False, lift=0.0):
    """Surface points of a box of ``size`` (along E1, E2, N) standing on the table at ``at`` (E1, E2), or
    ``lift`` over it."""
    sx, sy, sz = size
    faces = []
    for axis, extent in enumerate(size):
        other = [i for i in range(3) if i != axis]
        u, v = np.meshgrid(*(np.arange(0, size[i] + 1e-9, spacing) for i in other))
        for side in ((0.0, extent) if (axis != 2 or bottom) else (extent,)):
            f = np.zeros((u.size, 3))
            f[:, other[0]], f[:, other[1]], f[:, axis] = u.ravel(), v.ravel(), side
            faces.append(f)
    local = np.concatenate(faces) - [sx / 2, sy / 2, 0]
    pts = C0 + (local[:, :1] + at[0]) * E1 + (local[:, 1:2] + at[1]) * E2 + (local[:, 2:] + lift) * N
    return pts + rng.normal(0, 0.0005, pts.shape)


def test_fit_table_and_one_box():
    """The plane's normal is within 2 deg and its offset within 5 mm; one cluster with the box's size."""
    rng = np.random.default_rng(0)
    pts = np.concatenate([_table(rng), _box(rng, (0.06, 0.04, 0.10))])
    plane = fit_table(pts)
    assert np.degrees(np.arccos(np.clip(plane.normal @ N, -1, 1))) < 2 and abs(plane.offset - 0.5) < 0.005
    clusters = cluster_objects(pts, plane)
    assert len(clusters) == 1
    rel = clusters[0] - C0
    extent = np.ptp(np.stack([rel @ E1, rel @ E2, rel @ N], axis=1), axis=0)
    assert np.allclose(extent, [0.06, 0.04, 0.10 - 0.008], atol=0.01)  # min_height trims the bottom 8 mm


def test_two_boxes_give_two_clusters_largest_first():
    """Two boxes 0.4 m apart are two clusters, the bigger box first."""
    rng = np.random.default_rng(1)
    pts = np.concatenate([_table(rng), _box(rng, (0.04, 0.04, 0.05), at=(-0.2, 0.0)),
                          _box(rng, (0.08, 0.08, 0.12), at=(0.2, 0.05))])
    clusters = cluster_objects(pts, fit_table(pts))
    assert len(clusters) == 2 and len(clusters[0]) > len(clusters[1])
    assert (clusters[0].mean(axis=0) - C0) @ E1 > 0.15 and (clusters[1].mean(axis=0) - C0) @ E1 < -0.15


def test_a_knob_seen_apart_from_its_door_is_the_cabinets_a_part_beside_it_is_not():
    """A cluster hanging over the table (a knob, its thin stem unseen) joins the cabinet it is 2.5 cm
    from; an object standing on the table 3 cm from the cabinet stays an object of its own."""
    rng = np.random.default_rng(3)
    cabinet = _box(rng, (0.2, 0.2, 0.25), at=(0.1, 0.0))
    knob = _box(rng, (0.03, 0.03, 0.03), at=(-0.04, 0.0), lift=0.18, bottom=True)
    part = _box(rng, (0.04, 0.04, 0.05), at=(-0.05, 0.15))
    pts = np.concatenate([_table(rng), cabinet, knob, part])
    clusters = cluster_objects(pts, fit_table(pts))
    assert len(clusters) == 2
    big, small = clusters
    assert np.median(cKDTree(big).query(knob)[0]) < 0.004  # the knob is in it (4 mm voxels)
    assert np.linalg.norm(small.mean(axis=0) - part.mean(axis=0)) < 0.01


def test_fit_table_needs_enough_points():
    """Too few points, or no plane holding 10% of them, gives None."""
    rng = np.random.default_rng(2)
    assert fit_table(_table(rng)[:50]) is None
    assert fit_table(rng.uniform(-1, 1, (2000, 3))) is None


@pytest.fixture()
def tracked_box():
    rng = np.random.default_rng(3)
    cloud = _box(rng, (0.10, 0.06, 0.15), spacing=0.002, bottom=True)
    T0 = object_frame(cloud, TABLE)
    assert np.allclose(T0[:3, 2], N) and abs(TABLE.height(T0[None, :3, 3])[0]) < 1e-9
    return cloud, T0, ObjectTracker("box", cloud, T0)


def _move(cloud, T0, dp, angle_deg, axis=(0.3, -0.5, 0.8)):
    """The cloud moved by a rigid motion about the object's origin, and the true new pose."""
    D = np.eye(4)
    D[:3, :3] = Rotation.from_rotvec(np.radians(angle_deg) * np.asarray(axis) / np.linalg.norm(axis)).as_matrix()
    D[:3, 3] = T0[:3, 3] - D[:3, :3] @ T0[:3, 3] + np.asarray(dp)
    return cloud @ D[:3, :3].T + D[:3, 3], D @ T0


def test_tracker_follows_a_small_rigid_motion(tracked_box):
    """ICP recovers a 1 cm / 2 deg motion within 2 mm and 0.5 deg."""
    cloud, T0, tracker = tracked_box
    moved, T_true = _move(cloud, T0, [0.006, -0.005, 0.006], 2.0)
    assert tracker.update(moved)
    assert np.linalg.norm(tracker.T[:3, 3] - T_true[:3, 3]) < 0.002
    assert np.degrees(geo.rotation_distance(tracker.T[:3, :3], T_true[:3, :3])) < 0.5


def test_tracker_rejects_a_step_over_max_step(tracked_box):
    """A well-fitting jump over MAX_STEP is refused (pose stays the prediction); one just under it is taken."""
    cloud, T0, tracker = tracked_box
    moved, _ = _move(cloud, T0, [MAX_STEP[0] + 0.005, 0.0, 0.0], 0.0)
    assert not tracker.update(moved)
    assert tracker.fitness > 0.9 and np.allclose(tracker.T, T0)  # refused for the step, not the fit
    assert tracker.update(_move(cloud, T0, [MAX_STEP[0] - 0.005, 0.0, 0.0], 0.0)[0])
    assert not tracker.update(moved[:10])  # too few points near the object


def test_settle_stands_a_tilted_pose_upright_about_its_centre(tracked_box):
    """A carried pose tilted 25 deg and yawed 40 deg settles with z on the table normal, the yaw kept
    and the object's centre where it was (it may stand on something, so no height is imposed)."""
    cloud, T0, tracker = tracked_box
    centre = tracker.points.mean(axis=0)
    yaw = np.eye(4)
    yaw[:3, :3] = Rotation.from_rotvec(np.radians(40) * N).as_matrix()
    tilt = np.eye(4)
    tilt[:3, :3] = Rotation.from_rotvec(np.radians(25) * E1).as_matrix()
    T_carried = tilt @ yaw @ T0
    T = settle(T_carried, TABLE, centre)
    assert np.allclose(T[:3, 2], N, atol=1e-9)
    assert np.allclose(T[:3, :3] @ centre + T[:3, 3], T_carried[:3, :3] @ centre + T_carried[:3, 3])
    heading = np.degrees(geo.rotation_distance(T[:3, :3], T0[:3, :3]))
    assert abs(heading - 40) < 5  # the tilt's own share of the heading is small at 25 deg
    assert np.allclose(settle(T0, TABLE, centre), T0)


def test_released_object_may_be_corrected_by_more_than_max_step(tracked_box):
    """A put-down object's pose is re-measured with RELEASE_STEP: a 6 cm error is refused by the
    everyday bound but taken with the release bound."""
    cloud, T0, tracker = tracked_box
    moved, T_true = _move(cloud, T0, [0.06, 0.0, 0.0], 0.0)
    assert not tracker.update(moved, T0)
    assert tracker.update(moved, T0, max_step=RELEASE_STEP)
    assert np.linalg.norm(tracker.T[:3, 3] - T_true[:3, 3]) < 0.003


def test_locate_finds_a_part_seen_in_part_centimetres_from_the_guess():
    """A 4 cm part (a cylinder 5 cm tall) seen only from one side, 100-odd noisy points, 1.5 cm and
    15 deg from the guess (as a part found between fingers is): ``locate`` aligns it within 4 mm, with
    the side seen matched (over 0.4 of the model), and leaves the tracker's pose alone."""
    rng = np.random.default_rng(0)
    a, z = rng.uniform(-np.pi, np.pi, 1500), rng.uniform(0.0, 0.05, 1500)
    model = np.column_stack([0.02 * np.cos(a), 0.02 * np.sin(a), z])
    tracker = ObjectTracker("part", model, np.eye(4), voxel=0.004)
    D = geo.make_T(Rotation.from_rotvec([0.0, 0.0, np.radians(15)]).as_matrix(), [0.012, -0.006, 0.006])
    seen = model[(model[:, 0] > 0.005) & (rng.uniform(size=1500) < 0.15)]
    seen = geo.transform_points(D, seen) + rng.normal(0.0, 0.001, seen.shape)
    T, fitness = tracker.locate(seen, np.eye(4))
    centre = np.array([0.0, 0.0, 0.025])  # a turn about its axis is unseen on a cylinder: compare points
    assert np.linalg.norm(geo.transform_points(T, centre[None]) - geo.transform_points(D, centre[None])) < 0.004
    assert fitness > 0.4 and np.array_equal(tracker.T, np.eye(4))


def test_real_tum_frame_table_and_objects():
    """Real TUM fr3 desk: the desk-top plane is parallel to the floor, 0.5-0.85 m above it, with objects on it."""
    if not (REAL / "TUM_depth.png").exists():
        pytest.skip("real tabletop frames not available")
    from PIL import Image

    depth = np.asarray(Image.open(REAL / "TUM_depth.png")).astype(float) / 5000.0  # SOURCE.txt: 5000 per metre
    K = np.array([[535.4, 0, 320.1], [0, 539.2, 247.6], [0, 0, 1]])  # fr3 intrinsics (SOURCE.txt)
    floor = fit_table(backproject(depth, K, stride=4), threshold=0.02)  # 2.4 m away: Kinect noise ~1-2 cm
    desk = np.zeros(depth.shape, bool)
    desk[170:260, 20:630] = True  # the image rows of the desk top
    pts = backproject(depth, K, stride=2, mask=desk)
    plane = fit_table(pts)
    assert floor is not None and plane is not None
    assert np.degrees(np.arccos(plane.normal @ floor.normal)) < 5
    assert 0.5 < floor.offset - plane.offset < 0.85
    assert np.mean(np.abs(plane.height(pts)) < 0.006) > 0.25
    # At ~2 m the depth comes in ~1 cm layers, so cluster with a coarser voxel and eps than at arm's length.
    clusters = cluster_objects(pts, plane, min_height=0.02, voxel=0.01, eps=0.03)
    assert len(clusters) >= 3
    dice = np.array([-0.656, -0.106, 2.065])  # the yellow foam dice, pixel (150, 220)
    near = [c for c in clusters if np.linalg.norm(c.mean(axis=0) - dice) < 0.05]
    assert len(near) == 1 and 0.08 < np.ptp(near[0], axis=0).max() < 0.3


def _workspace(rng):
    """A table with a few boxes of different sizes: a static scene with structure in all directions."""
    return np.concatenate([_table(rng, 0.008)] + [_box(rng, s, at, spacing=0.006) for s, at in (
        ((0.12, 0.08, 0.10), (-0.15, 0.05)), ((0.06, 0.06, 0.15), (0.12, -0.08)), ((0.2, 0.05, 0.04), (0.05, 0.15)))])


def test_a_lost_camera_is_relocalised_against_the_first_frame():
    """After the view was lost for a while, a camera that turned 40 degrees and moved 25 cm (beyond
    ICP's reach from its last pose) is found again, by features against the first frame's scene."""
    from egoshot.perception.tracking import SceneOdometry

    rng = np.random.default_rng(0)
    scene = _workspace(rng)
    odo = SceneOdometry(scene)
    T_move = geo.make_T(Rotation.from_rotvec(np.radians(40) * N).as_matrix(), 0.25 * E1)  # camera from ref
    moved = geo.transform_points(T_move, scene)
    for _ in range(12):
        assert odo.update(scene[:50]) is None  # the view is lost (too few points)
    T = odo.update(moved)
    assert T is not None
    err = T @ np.linalg.inv(T_move)
    assert np.linalg.norm(err[:3, 3]) < 0.01 and geo.rotation_angle(err[:3, :3]) < np.radians(1)


@pytest.mark.parametrize("view, expected", [("table", True), ("table and a wall", True), ("workspace", False)])
def test_views_that_let_the_camera_slide_are_degenerate(view, expected):
    """The table alone lets ICP slide the camera along it, a table and one wall along the wall; boxes
    of several orientations hold it."""
    from egoshot.perception.tracking import SceneOdometry

    rng = np.random.default_rng(0)
    a, h = np.meshgrid(np.arange(-0.4, 0.4, 0.005), np.arange(0.04, 0.3, 0.005))
    wall = C0 + a.reshape(-1, 1) * E1 + 0.28 * E2 + h.reshape(-1, 1) * N  # a cabinet front on legs: one plane
    wall += rng.normal(0, 0.001, wall.shape)
    scene = {"table": _table(rng), "table and a wall": np.concatenate([_table(rng), wall]),
             "workspace": _workspace(rng)}[view]
    odo = SceneOdometry(_workspace(rng))
    assert degenerate(odo._cloud(scene)) is expected


def test_a_patterned_table_alone_holds_the_camera_a_plain_one_does_not():
    """The table alone lets the camera slide by its shape; its colours' pattern (coloured ICP) holds
    the slide, unless it is one colour (with a camera's 1 % noise)."""
    from egoshot.perception.tracking import SceneOdometry

    rng = np.random.default_rng(0)
    table = _table(rng)
    a, b = (table - C0) @ E1, (table - C0) @ E2
    mottled = 0.6 + 0.08 * np.sin(2 * np.pi * a / 0.09 + 1.0) * np.cos(2 * np.pi * b / 0.07)
    plain = 0.6 + rng.normal(0, 0.01, len(table))
    odo = SceneOdometry(_workspace(rng))
    assert not degenerate(odo._cloud(table, mottled[:, None].repeat(3, axis=1)))
    assert degenerate(odo._cloud(table, plain[:, None].repeat(3, axis=1)))
    assert degenerate(odo._cloud(table))


def test_a_relocalisation_slid_along_the_scene_is_refused_by_its_colours():
    """A pose that slides the first frame's patterned table 10 cm along itself fits its shape as well
    as the true one does; the colours it lands on are not the table's there, so it is refused."""
    from egoshot.perception.tracking import SceneOdometry

    rng = np.random.default_rng(0)
    table = _table(rng)
    a, b = (table - C0) @ E1, (table - C0) @ E2
    grey = 0.6 + 0.15 * np.sin(2 * np.pi * a / 0.09 + 1.0) * np.cos(2 * np.pi * b / 0.07)
    colours = grey[:, None].repeat(3, axis=1)
    odo = SceneOdometry(table, colours)
    view = odo._cloud(table, colours)
    assert odo._colours_agree(np.eye(4), view)
    assert not odo._colours_agree(geo.make_T(np.eye(3), 0.10 * E1), view)


def test_forget_drops_points_in_the_first_frames_coordinates_from_the_keyframe_too():
    from egoshot.perception.tracking import SceneOdometry

    rng = np.random.default_rng(0)
    scene = _workspace(rng)
    odo = SceneOdometry(scene)
    T_move = geo.make_T(Rotation.from_rotvec(np.radians(3) * N).as_matrix(), 0.01 * E1)
    odo.T_key_ref = T_move  # as if the keyframe were taken 1 cm and 3 degrees from the first
    odo._key = odo._cloud(geo.transform_points(T_move, scene))
    centre = C0 + 0.12 * E1 - 0.08 * E2  # the tall box
    odo.forget(centre, 0.1)
    assert np.linalg.norm(np.asarray(odo._anchor.points) - centre, axis=1).min() >= 0.1
    key_in_ref = geo.transform_points(np.linalg.inv(T_move), np.asarray(odo._key.points))
    assert np.linalg.norm(key_in_ref - centre, axis=1).min() >= 0.1
    assert len(odo._anchor.points) > 0.5 * len(odo._cloud(scene).points)




def test_the_table_pattern_holds_a_turn_about_a_round_plate_that_its_shape_cannot():
    """A table and a round plate look the same after the camera turns about the plate's axis: the
    shape alone (point-to-plane ICP) cannot see the turn; the table's mottled colour can."""
    from egoshot.perception.tracking import SceneOdometry

    rng = np.random.default_rng(0)
    table = _table(rng)
    a, b = (table - C0) @ E1, (table - C0) @ E2
    table_rgb = (0.6 + 0.08 * np.sin(2 * np.pi * a / 0.09 + 1.0) * np.cos(2 * np.pi * b / 0.07)
                 + 0.04 * np.sin(2 * np.pi * (a + b) / 0.13))[:, None].repeat(3, axis=1)
    r, t = np.sqrt(rng.uniform(0, 0.11 ** 2, 4000)), rng.uniform(0, 2 * np.pi, 4000)
    plate = C0 + 0.015 * N + (r * np.cos(t))[:, None] * E1 + (r * np.sin(t))[:, None] * E2
    scene, rgb = np.concatenate([table, plate]), np.concatenate([table_rgb, np.full((len(plate), 3), 0.9)])
    # The camera turned 3 degrees about the plate's axis: the scene turns the other way about it.
    T_move = geo.make_T(Rotation.from_rotvec(np.radians(3) * N).as_matrix(), np.zeros(3))
    T_move[:3, 3] = C0 - T_move[:3, :3] @ C0
    moved = geo.transform_points(T_move, scene)
    for colors, within in ((rgb, (0.0, 0.3)), (None, (1.5, 3.5))):  # shape: most of it missed
        T = SceneOdometry(scene, colors).update(moved, colors)
        assert T is not None
        assert within[0] <= np.degrees(geo.rotation_angle((T @ np.linalg.inv(T_move))[:3, :3])) <= within[1]
    # A frame with nothing near the keyframe's points is lost (coloured ICP raises where it finds none).
    assert SceneOdometry(scene, rgb).update(scene + 0.5 * N, rgb) is None


def test_the_camera_is_followed_through_a_real_hand_held_clip():
    """The real 7-Scenes kitchen clip (a hand-held Kinect, 21 cm and 32 degrees over 50 frames): every
    second frame's pose from the scene odometry, with colours, stays within 5 cm and 2.5 degrees of the
    clip's (KinectFusion's) poses, and none is lost."""
    from PIL import Image

    from egoshot.perception.segmentation import colors_at
    from egoshot.perception.tracking import SceneOdometry

    clip = REAL.parent / "moving_camera_7scenes" / "data" / "rgbd-frames"
    if not clip.is_dir():
        pytest.skip(f"real test data not found at {clip}")
    K = np.array([[585.0, 0, 320], [0, 585.0, 240], [0, 0, 1]])  # SOURCE.txt: 7-Scenes nominal

    def frame(i):
        depth = np.asarray(Image.open(clip / f"frame-{i:06d}.depth.png")).astype(float)
        depth[depth >= 65535] = 0  # invalid
        pts = backproject(depth / 1000.0, K, stride=4)
        pts = pts[pts[:, 2] < 4.0]
        rgb = np.asarray(Image.open(clip / f"frame-{i:06d}.color.png").convert("RGB"))
        return pts, colors_at(pts, rgb, K), np.loadtxt(clip / f"frame-{i:06d}.pose.txt")  # world from camera

    pts, rgb, P0 = frame(150)
    odo = SceneOdometry(pts, rgb)
    for i in range(152, 200, 2):
        pts, rgb, P = frame(i)
        T = odo.update(pts, rgb)
        assert T is not None, f"lost at frame {i}"
        err = T @ np.linalg.inv(np.linalg.inv(P) @ P0)
        assert np.linalg.norm(err[:3, 3]) < 0.05 and np.degrees(geo.rotation_angle(err[:3, :3])) < 2.5, i
