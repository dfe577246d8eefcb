"""egoshot extract / score-extraction on a synthetic recording, and its clear errors on bad ones."""

import json
import shutil

import numpy as np
import pytest

from egoshot.cli import main
from egoshot.data.demo import Demo
from egoshot.data.extract import seen_through
from egoshot.evaluation.extraction import score_extraction, true_events
from egoshot.sim.egocentric import SynthConfig, synthesize


@pytest.fixture(scope="module")
def rec(tmp_path_factory):
    out = tmp_path_factory.mktemp("rec") / "scale-grape"
    synthesize(SynthConfig(task="scale-grape", seed=0), out, progress=False)
    return out


@pytest.fixture(scope="module")
def demo_path(rec, tmp_path_factory):
    out = tmp_path_factory.mktemp("demo") / "demo"
    assert main(["extract", str(rec), "--out", str(out), "--hands", "simulated"]) == 0
    return out


def test_demo_has_every_part_of_the_format(demo_path):
    for part in ("demo.npz", "demo.json", "meta.json", "clouds/object.npy", "plots/trajectory.png",
                 "plots/signals.png", "plots/keyframes.png", "lerobot/meta/info.json",
                 "lerobot/data/chunk-000/file-000.parquet"):
        assert (demo_path / part).is_file(), part
    demo = Demo.load(demo_path)
    R = demo.T_obj_gripper[:, :3, :3]
    assert np.allclose(R @ R.transpose(0, 2, 1), np.eye(3), atol=1e-6)
    assert np.isfinite(demo.actions).all() and demo.actions.shape == (len(demo.frames), 7)
    assert demo.hand_visible.sum() == len(demo.frames) and len(demo.objects) == 2
    info = json.loads((demo_path / "lerobot/meta/info.json").read_text())
    assert info["total_frames"] == len(demo.frames) and info["egoshot"]["camera"]["width"] == 640


def test_grasp_keyframe_and_object_relative_approach(demo_path, rec):
    demo = Demo.load(demo_path)
    grasp = true_events(rec / "truth")[0]["frame"]  # the fingertips within 5 mm of the grape, exactly
    first = demo.events[0]
    assert first["event"] == "close" and abs(first["frame"] - grasp) <= 3
    scores = score_extraction(demo_path, rec)
    assert scores["object"] == "grape"  # the object the hand picks is the demo's interactive object
    # Up to the grasp, the camera's motion cancels: the approach in the grape's frame is right to ~1 cm.
    assert scores["approach_position_rmse_m"] < 0.015
    # The poses the robot is taught to close and open at: within 2 cm of the true grasp's, and not turned
    # across the jaws (measured: 9 mm, 30 deg; a grape's pinch turns freely about the jaws' axis).
    assert scores["keypose_position_error_m"] < 0.02 and scores["keypose_rotation_error_deg"] < 45
    assert 0 < scores["frames_kept_share"] <= scores["hand_detection_rate"] <= 1  # kept frames have a hand


def test_existing_output_is_not_overwritten(demo_path, rec, capsys):
    assert main(["extract", str(rec), "--out", str(demo_path), "--hands", "simulated"]) == 2
    assert "already exists" in capsys.readouterr().err


def _short_copy(rec, dst, n=20, depth=None, color=None):
    """The first n frames of ``rec`` (truth included), optionally with every depth or colour frame replaced."""
    from PIL import Image

    (dst / "color").mkdir(parents=True)
    (dst / "depth").mkdir()
    (dst / "truth").mkdir()
    shutil.copy(rec / "camera.json", dst)
    for i in range(n):
        if color is None:
            shutil.copy(rec / f"color/{i:06d}.png", dst / "color")
        else:
            Image.fromarray(color).save(dst / f"color/{i:06d}.png")
        if depth is None:
            shutil.copy(rec / f"depth/{i:06d}.png", dst / "depth")
        else:
            Image.fromarray(depth).save(dst / f"depth/{i:06d}.png")
    for name in ("world_from_camera", "hand_joints_world", "hand_visibility", "timestamps"):
        np.save(dst / f"truth/{name}.npy", np.load(rec / f"truth/{name}.npy")[:n])
    poses = np.load(rec / "truth/object_poses.npz")
    np.savez(dst / "truth/object_poses.npz", **{k: poses[k][:n] for k in poses.files})
    shutil.copy(rec / "truth/events.json", dst / "truth")
    return dst


def test_no_hand_ever_found_is_a_clear_error(rec, tmp_path, capsys):
    short = _short_copy(rec, tmp_path / "short", color=np.full((480, 640, 3), 128, np.uint8))  # no hand in view
    assert main(["extract", str(short), "--out", str(tmp_path / "demo"), "--hands", "mediapipe"]) == 2
    assert "no hand found in any of its 20 frames" in capsys.readouterr().err
    assert not (tmp_path / "demo").exists()


def test_a_corrupt_frame_midway_stops_extraction_with_its_name(rec, tmp_path, capsys):
    """Frames are read ahead in a worker thread: its error reaches the user as any other does."""
    short = _short_copy(rec, tmp_path / "corrupt")
    (short / "color/000013.png").write_bytes(b"not a png")
    assert main(["extract", str(short), "--out", str(tmp_path / "demo"), "--hands", "simulated"]) == 2
    err = capsys.readouterr().err
    assert "color/000013.png: corrupt or unreadable frame" in err and "Traceback" not in err
    assert not (tmp_path / "demo").exists()


def test_no_object_on_the_table_is_a_clear_error(rec, tmp_path, capsys):
    flat = np.full((480, 640), 700, np.uint16)  # an empty table seen square-on, 0.7 m away
    short = _short_copy(rec, tmp_path / "flat", depth=flat)
    assert main(["extract", str(short), "--out", str(tmp_path / "demo"), "--hands", "simulated"]) == 2
    err = capsys.readouterr().err
    assert "nothing but the hand stands on the table" in err and "frame" in err
    assert not (tmp_path / "demo").exists()


def test_empty_masks_are_a_clear_error(rec, tmp_path, capsys):
    from PIL import Image

    short = _short_copy(rec, tmp_path / "masked")
    (short / "masks").mkdir()
    for i in range(20):
        Image.fromarray(np.zeros((480, 640), np.uint8)).save(short / f"masks/{i:06d}.png")
    assert main(["extract", str(short), "--out", str(tmp_path / "demo"), "--hands", "simulated"]) == 2
    assert "the mask marks no object" in capsys.readouterr().err


def test_a_real_clip_without_a_hand_is_refused_clearly(tmp_path, capsys):
    """The real 7-Scenes clip (a moving Kinect, no hand in it): MediaPipe finds no hand, extract says so."""
    from pathlib import Path

    clip = Path(__file__).resolve().parents[2].parent / "shared/data/real/moving_camera_7scenes/data/rgbd-frames"
    if not clip.is_dir():
        pytest.skip(f"real test data not found at {clip}")
    rec = tmp_path / "kitchen"
    (rec / "color").mkdir(parents=True)
    (rec / "depth").mkdir()
    for i, f in enumerate(sorted(clip.glob("frame-*.color.png"))):
        (rec / "color" / f"{i:06d}.png").symlink_to(f)
        (rec / "depth" / f"{i:06d}.png").symlink_to(Path(str(f).replace(".color.png", ".depth.png")))
    (rec / "camera.json").write_text(json.dumps({"width": 640, "height": 480, "fps": 30, "depth_scale": 0.001,
                                                 "color": {"fx": 585.0, "fy": 585.0, "cx": 320.0, "cy": 240.0}}))
    assert main(["extract", str(rec), "--out", str(tmp_path / "demo")]) == 2
    assert "no hand found in any of its 50 frames (detector: mediapipe)" in capsys.readouterr().err
    assert not (tmp_path / "demo").exists()


def test_model_points_the_camera_sees_through_are_gone():
    """Depth behind a model point: that part has moved away; depth in front: hidden, still there."""
    K = np.array([[100.0, 0, 50], [0, 100.0, 50], [0, 0, 1]])
    depth = np.full((100, 100), 0.5)
    depth[:, 50:] = 1.0  # the right half of the image sees 1 m away
    model = np.array([[-0.05, 0.0, 0.8], [0.05, 0.0, 0.8], [5.0, 0.0, 0.8]])  # left, right, out of view
    gone, in_view = seen_through(model, depth, K)
    assert gone.tolist() == [False, True, False] and in_view.tolist() == [True, True, False]


def test_the_hand_and_forearm_the_image_shows_are_not_static_scene():
    """Points the camera sees on the detected hand (its palm, between its knuckles) or on the forearm
    behind its wrist (up to three palm lengths) are the hand's whatever their depth; points two palm
    lengths beside the hand, beyond the fingertips or farther behind the wrist are the scene's."""
    from egoshot.data.extract import outside_hand_image

    K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
    wrist = np.array([320.0, 300.0])
    base_x = np.array([-30.0, -10.0, 10.0, 30.0])  # index .. little knuckles, 80 px above the wrist
    kp = [wrist]
    for f in range(5):
        x = 45.0 if f == 0 else base_x[f - 1]
        kp += [wrist + [x, -40.0 - 40.0 * (f > 0) - 22 * j] for j in range(4)]
    kp = np.array(kp)  # palm length: 1.6 x the knuckles' span, 96 px

    def point(u, v, z=0.6):
        return np.array([(u - 320) / 500 * z, (v - 240) / 500 * z, z])

    hand = [point(320, 270), point(300, 215), point(320, 420, 1.2), point(320, 479, 0.3)]  # palm, knuckle, arm
    # beside, beside, beyond the fingertips, and behind the wrist past the forearm (below the picture)
    scene = [point(150, 250), point(490, 250), point(320, 20), point(320, 620)]
    out = outside_hand_image(np.array(hand + scene), kp, K)
    assert out.tolist() == [False] * len(hand) + [True] * len(scene)


def test_the_drawn_hand_region_is_the_bones_dilated_to_within_a_pixel():
    """The region is drawn, not measured: every pixel more than 1.5 px from its edge is on the side that
    its distance to the bones (HAND_IMAGE radii) says, for hands of any size, place and pose."""
    from egoshot.data.extract import BONES, HAND_IMAGE, _segment_distance, outside_hand_image

    K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
    v, u = np.mgrid[0:480, 0:640].reshape(2, -1).astype(float)
    points = np.stack([(u - 320) / 500, (v - 240) / 500, np.ones_like(u)], axis=1)  # at 1 m, on pixel centres
    rng = np.random.default_rng(0)
    for _ in range(5):
        kp = rng.uniform([100, 100], [540, 380]) + rng.normal(0, rng.uniform(15, 50), (21, 2))
        back = kp[0] - kp[9]
        palm = max(np.linalg.norm(back), 1.6 * np.linalg.norm(kp[5] - kp[17]), 1.0)
        bones = np.array(BONES + ((0, 9), (0, 13), (1, 5)))
        margin = _segment_distance(np.stack([u, v], 1), kp[bones[:, 0]], kp[bones[:, 1]]).min(axis=1) \
            - HAND_IMAGE[0] * palm
        arm = _segment_distance(np.stack([u, v], 1), kp[0], kp[0] + HAND_IMAGE[2] * palm * back / np.linalg.norm(back))
        margin = np.minimum(margin, arm[:, 0] - HAND_IMAGE[1] * palm)  # < 0: the hand's
        clear = np.abs(margin) > 1.5
        assert np.array_equal(outside_hand_image(points, kp, K)[clear], margin[clear] > 0)
        assert (margin < 0).sum() > 1000  # a hand, not an empty test


def test_a_grasp_is_turned_and_placed_as_its_last_frames_at_the_object():
    """The hand's pose (its palm's) in one frame can be far off; the object carried from that frame keeps
    it.  A grasp frame 100 deg off the medoid of the palm's last rotations at the object (4 frames within
    a few deg of each other) takes the medoid's; one 10 deg off keeps its own.  Its place is the median
    of the pinch's last 3 frames at the object: a pinch 2 cm off its neighbours moves it by none of that.
    With no frames at the object before it, a grasp is the frame's own."""
    from egoshot import geometry as geo
    from egoshot.data.extract import GRASP_FRAMES, _Tracking
    from egoshot.perception.tracking import ObjectTracker

    rng = np.random.default_rng(0)
    T_cam_obj = geo.make_T(geo.axis_angle_to_matrix([0.1, -0.2, 0.3]), [0.05, 0.0, 0.6])
    tracking = _Tracking([ObjectTracker("cup", rng.uniform(-0.03, 0.03, (300, 3)) + [0.05, 0.0, 0.6],
                                        T_cam_obj)], odometry=None, plane=None)
    R_obj_grip = geo.axis_angle_to_matrix([np.pi, 0.0, 0.3])  # the true grasp: from above
    for i in range(10, 14):
        turn = geo.axis_angle_to_matrix(np.radians(1.5) * rng.normal(size=3))
        tracking.at_object[0].append((i, geo.make_T(R_obj_grip @ turn, [0.0, 0.0, 0.05 - 0.005 * (i - 10)])))
    take = geo.make_T(R_obj_grip @ geo.axis_angle_to_matrix([0.0, 0.0, np.radians(100)]), [0.02, 0.0, 0.03])
    tracking.at_object[0].append((14, take))
    T_obj_grip = np.linalg.inv(tracking._grasp(0, 14, T_cam_obj @ take))
    assert np.degrees(geo.rotation_angle(T_obj_grip[:3, :3].T @ R_obj_grip)) < 5
    assert GRASP_FRAMES == 3 and np.allclose(T_obj_grip[:3, 3], [0.0, 0.0, 0.035])  # frames 12-14's median
    near = geo.make_T(R_obj_grip @ geo.axis_angle_to_matrix([0.0, 0.0, np.radians(10)]), [0.02, 0.0, 0.03])
    T_obj_grip = np.linalg.inv(tracking._grasp(0, 14, T_cam_obj @ near))
    assert np.allclose(T_obj_grip[:3, :3], near[:3, :3]) and np.allclose(T_obj_grip[:3, 3], [0.0, 0.0, 0.035])
    tracking.at_object[0].clear()
    assert np.allclose(np.linalg.inv(tracking._grasp(0, 14, T_cam_obj @ take)), take)


def test_a_held_objects_grip_is_one_pose_and_other_objects_poses_are_smoothed():
    """While the hand holds the interactive object, the gripper in its frame is one pose, the mean of the
    hold's (fingers do not slide on what they hold); before and after it, as it was.  Another object's
    pose in its frame is smoothed (the carried object's follows the hand's lift of each frame): a still
    pair 20 cm apart, seen with 20 deg and 1 cm of noise a frame on the interactive object's pose (4 cm
    and more on the other's place in its frame), comes within 5 deg and 2 cm; frames without a pose keep
    none."""
    from egoshot import geometry as geo
    from egoshot.data.extract import ExtractConfig, _rigid_holds, _smooth_relative

    rng = np.random.default_rng(3)
    frames = np.arange(0, 120)
    R_grip = geo.axis_angle_to_matrix([np.pi, 0.0, 0.4])
    noisy = np.stack([geo.make_T(R_grip @ geo.axis_angle_to_matrix(rng.normal(0, 0.2, 3)),
                                 [0.0, 0.0, 0.05] + rng.normal(0, 0.01, 3)) for _ in frames])
    events = [{"frame": 40, "event": "close", "object": "cup"}, {"frame": 90, "event": "open", "object": "cup"},
              {"frame": 100, "event": "close", "object": "plate"}]
    held = _rigid_holds(noisy, frames, events, "cup")
    hold = (frames >= 40) & (frames < 90)
    assert np.allclose(held[hold], held[40]) and np.array_equal(held[~hold], noisy[~hold])
    assert geo.rotation_distance(held[40][:3, :3], R_grip) < np.radians(8)  # a frame's own: 20 deg off
    assert np.linalg.norm(held[40][:3, 3] - [0.0, 0.0, 0.05]) < 0.003

    T_true = geo.make_T(geo.axis_angle_to_matrix([0.0, 0.0, 1.0]), [0.2, -0.1, 0.0])
    # The noise of the interactive object's own pose (the hand's lift, when it is carried): it turns the
    # other about the interactive object, 20 cm away.
    seen = np.stack([geo.make_T(geo.axis_angle_to_matrix(rng.normal(0, 0.2, 3)), rng.normal(0, 0.01, 3)) @ T_true
                     for _ in frames])
    seen[:5] = np.nan  # not yet tracked
    smooth = _smooth_relative(seen, [40, 90], ExtractConfig())
    assert np.isnan(smooth[:5]).all()
    error = lambda T: np.median([geo.rotation_distance(R, T_true[:3, :3]) for R in T[5:, :3, :3]])  # noqa: E731
    assert np.degrees(error(seen)) > 15 and np.degrees(error(smooth)) < 5
    assert np.median(np.linalg.norm(smooth[5:, :3, 3] - T_true[:3, 3], axis=1)) < 0.02
    assert np.median(np.linalg.norm(seen[5:, :3, 3] - T_true[:3, 3], axis=1)) > 0.04


def test_an_object_the_hand_comes_back_holding_is_measured_again_before_the_grasp():
    """A hand that comes into view already holding an object may have moved it unseen: ``_remeasure``
    finds it where the scene shows it (1.5 cm off, turned 5 deg), and forgets the pinch's places at it,
    which were measured against the old pose."""
    from egoshot import geometry as geo
    from egoshot.data.extract import _Tracking
    from egoshot.perception.tracking import ObjectTracker

    rng = np.random.default_rng(1)
    size = np.array([0.04, 0.06, 0.10])  # a box's surface, standing on the table (z = 0 in its frame)
    faces = rng.uniform(-0.5, 0.5, (6000, 3)) * size
    axis = rng.integers(0, 3, len(faces))
    faces[np.arange(len(faces)), axis] = np.sign(rng.normal(size=len(faces))) * size[axis] / 2
    box = faces[faces[:, 2] > -size[2] / 2] + [0, 0, size[2] / 2]
    T_cam_obj = geo.make_T(geo.axis_angle_to_matrix([np.pi / 2 + 0.3, 0.0, 0.2]), [0.02, 0.05, 0.55])
    tracking = _Tracking([ObjectTracker("tube", geo.transform_points(T_cam_obj, box), T_cam_obj)], None, None)
    tracking.at_object[0].append((3, np.eye(4)))
    moved = T_cam_obj @ geo.make_T(geo.axis_angle_to_matrix([0.0, 0.0, np.radians(5)]), [0.012, -0.009, 0.0])
    tracking._remeasure(0, geo.transform_points(moved, box), np.eye(4))
    assert np.linalg.norm(tracking.trackers[0].T[:3, 3] - moved[:3, 3]) < 0.002
    assert np.allclose(tracking.T_ref_obj[0], tracking.trackers[0].T) and not tracking.at_object[0]


def test_an_object_goes_with_a_hand_hidden_since_it_was_at_it_not_one_seen_elsewhere():
    """A portable object gone from view went with the hand if the pinch was at it within TAKEN_WITHIN
    frames, or later where the hand has not been seen AWAY from it since (hidden 400 frames, glimpsed
    once 12 cm off: a mostly hidden hand's one glimpse can be that far off); not once it is seen away
    in two samples in a row."""
    from egoshot import geometry as geo
    from egoshot.data.extract import AWAY, REACH, TAKEN_WITHIN, _Tracking
    from egoshot.perception.tracking import ObjectTracker

    rng = np.random.default_rng(2)
    T_cam_obj = geo.make_T(np.eye(3), [0.0, 0.0, 0.6])
    tracking = _Tracking([ObjectTracker("cup", rng.uniform(-0.03, 0.03, (300, 3)) + [0.0, 0.0, 0.6],
                                        T_cam_obj)], odometry=None, plane=None)
    assert not tracking._may_have_taken(0, 5)  # never reached
    for i in range(10, 14):
        tracking._pinch_seen(0, i, REACH / 2, T_cam_obj)
    assert tracking._may_have_taken(0, 13 + TAKEN_WITHIN)
    tracking._pinch_seen(0, 200, 0.12, T_cam_obj)
    assert tracking._may_have_taken(0, 400)
    tracking._pinch_seen(0, 401, AWAY * 1.5, T_cam_obj)
    assert not tracking._may_have_taken(0, 402)
    tracking._pinch_seen(0, 410, REACH / 2, T_cam_obj)  # back at it
    assert tracking._may_have_taken(0, 411)


def test_a_corrupt_demo_is_a_user_error(tmp_path):
    """A demo folder whose files are garbage is refused with a message, not a traceback."""
    from egoshot.errors import UserError

    (tmp_path / "demo.json").write_text("garbage")
    (tmp_path / "demo.npz").write_bytes(b"x")
    with pytest.raises(UserError, match="not a readable demo"):
        Demo.load(tmp_path)
