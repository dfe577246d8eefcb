"""Synthetic egocentric demonstrations: a human hand does a task, filmed by a moving RGB-D camera.

A take has two passes.  First the demonstration is simulated (the task's scripted expert driving
the human hand, at a per-take speed, with human-like smoothing) and the state is sampled at the
recording's frame times.  A failed take -- not every subtask completed -- is re-drawn, never saved.
Then the camera path is drawn for the take's duration (a person holding the camera, or wearing it,
looking at the work with drift, distance changes, glances away and, for ``shaky``, hand tremor)
and every frame is rendered: colour, metric depth, and the ground truth of docs/recording.md.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass

import mujoco
import numpy as np
from tqdm import tqdm

from egoshot import geometry as geo
from egoshot.recording.format import CameraInfo, Intrinsics, RecordingWriter
from egoshot.sim import make
from egoshot.sim.env import CONTROL_DT, TaskEnv, render_passes

CAMERA_MOTIONS = ("calm", "walk", "shaky")
VISIBLE_SHARE = (0.5, 0.95)  # the hand is seen in this share of frames
# A frame "shows the hand" when most of it is in the image and some of it is unoccluded (from behind,
# the back of the hand hides many keypoints, as it does for a real detector, which still finds it).
HAND_IN_VIEW_MIN_JOINTS = 15
HAND_SEEN_MIN_JOINTS = 5
GRASP_SHIFT = 0.006  # m: per-take shift of the expert's fixed grasp and place points
WANDER_SPEED = 0.06  # m/s: amplitude of the off-path wander in transit
FAR_GAP = 0.15  # m: true hand-object gaps are computed up to this
OCCLUSION_TOLERANCE = 0.015  # m: a keypoint is unoccluded when the surface at its pixel is this close


class SynthesisError(RuntimeError):
    """No take of the human demonstration succeeded."""


@dataclass
class CameraMotion:
    """Amplitudes of the camera path (metres, radians) and tremor."""

    sway: tuple[float, float, float]  # toward/away from the work, sideways, up/down
    glance: float  # how far (rad) the head turns off the work when the person glances away
    tremor_pos: float  # m, 3-9 Hz
    tremor_rot: float  # rad, 3-9 Hz


MOTIONS = {
    "calm": CameraMotion(sway=(0.06, 0.2, 0.04), glance=0.9, tremor_pos=0.001, tremor_rot=0.002),
    "walk": CameraMotion(sway=(0.12, 0.32, 0.07), glance=1.0, tremor_pos=0.004, tremor_rot=0.006),
    "shaky": CameraMotion(sway=(0.07, 0.2, 0.05), glance=0.9, tremor_pos=0.008, tremor_rot=0.02),
}
HEAD_DISTANCE, HEAD_HEIGHT = 0.62, 0.5  # the person's eyes: this far back along their forearm, and up


@dataclass
class Take:
    """The simulated demonstration, sampled at the frame times."""

    qpos: np.ndarray
    mocap_pos: np.ndarray
    mocap_quat: np.ndarray
    eq_active: np.ndarray
    times: np.ndarray
    subtask_frames: list[int]
    grasp_events: list[dict]
    variant: str
    speed: float
    attempts: int
    grasp_shift: list[float]


def simulate_take(env: TaskEnv, seed: int, fps: float, max_attempts: int = 10) -> Take:
    """Run the human demonstration until a take completes every subtask."""
    from egoshot.sim.expert import ScriptedExpert

    for attempt in range(max_attempts):
        rng = np.random.default_rng([seed, attempt])
        speed = float(rng.uniform(0.75, 1.25))
        obs, info = env.reset(seed=int(rng.integers(2**31)))
        sampler = _FrameSampler(env.data.time, fps)
        expert = ScriptedExpert()
        expert.reset(env)
        # Where this person grasps and places: the expert's fixed waypoints shifted a few millimetres.
        grasp_shift = np.r_[rng.uniform(-GRASP_SHIFT, GRASP_SHIFT, 2), 0.0]
        for wp in expert.expert.waypoints:
            if not callable(wp.pose):
                wp.pose = wp.pose.copy()
                wp.pose[:3, 3] += grasp_shift
        # How they get there: a slow wander off the straight path, fading near each waypoint.
        wander_t = np.arange(env.task.human_steps + 1) * CONTROL_DT
        wander = WANDER_SPEED * np.stack([_smooth_noise(rng, wander_t, (0.2, 0.6)) for _ in range(3)], axis=1)
        smoothed = np.zeros(7)
        env.physics_hook = sampler
        sampler(env)
        try:
            while True:
                a = expert.act(obs)
                a[:3] += wander[env.steps] * _transit_gate(env, expert.expert)
                # People move smoothly: a first-order lag (0.15 s) on the twist, at this take's pace.
                a[:6] *= speed
                smoothed[:6] += (a[:6] - smoothed[:6]) * min(1.0, env.model.opt.timestep * env.n_substeps / 0.15)
                smoothed[6] = a[6]
                obs, _, terminated, truncated, info = env.step(smoothed)
                if terminated or truncated or env.steps >= env.task.human_steps:
                    break
            # Hold still a moment after the last subtask, as people do before stopping the recording.
            for _ in range(int(0.5 * 20)):
                env.step(np.concatenate([np.zeros(6), [0.0]]))
        finally:
            env.physics_hook = None
        if info["is_success"]:
            f = {k: np.array(v) for k, v in sampler.frames.items()}
            return Take(f["qpos"], f["mocap_pos"], f["mocap_quat"], f["eq_active"], f["time"], sampler.subtask_frames,
                        sampler.grasp_events, env.variant, speed, attempt + 1, grasp_shift.tolist())
    raise SynthesisError(f"{env.task.name}: no successful human demonstration in {max_attempts} takes "
                         f"(seed {seed}); try another --seed")


class _FrameSampler:
    """Physics hook: records the state each time the clock passes the next frame time, and the
    frames at which subtasks complete and grasps start or end."""

    def __init__(self, t0: float, fps: float):
        self.t0, self.fps = t0, fps
        self.frames: dict[str, list] = {k: [] for k in ("qpos", "mocap_pos", "mocap_quat", "eq_active", "time")}
        self.subtask_frames: list[int] = []
        self.grasp_events: list[dict] = []
        self.held: int | None = None

    def __call__(self, env: TaskEnv) -> None:
        d = env.data
        while d.time >= self.t0 + len(self.frames["time"]) / self.fps - 1e-9:
            for key, value in (("qpos", d.qpos), ("mocap_pos", d.mocap_pos), ("mocap_quat", d.mocap_quat),
                               ("eq_active", d.eq_active)):
                self.frames[key].append(value.copy())
            self.frames["time"].append(d.time - self.t0)
            frame = len(self.frames["time"]) - 1
            now = env.controller.effector.held
            if now != self.held:
                body = env.model.body(now if now is not None else self.held).name
                self.grasp_events.append({"frame": frame, "event": "grasp" if now is not None else "release",
                                          "object": body})
                self.held = now
            self.subtask_frames += [frame] * (env.progress - len(self.subtask_frames))


class _ContactGaps:
    """The true gap (m) between the hand's pinch and each object: the larger of the thumb's and the
    index finger's distal phalanx surface distance to the object's surface, per frame -- the quantity
    extraction's 5 mm keyframe rule measures from depth.  An object is a task object not mounted on
    another, with all that is mounted on it (a cabinet with its drawer, a case with its lid): what
    extraction sees as one cluster.  Capped at FAR_GAP."""

    def __init__(self, env: TaskEnv):
        m = self.model = env.model
        task_bodies = {m.body(name).id: name for name in env.task.objects}

        def owner(body: int) -> str | None:
            top = None
            while body > 0:
                top = task_bodies.get(body, top)
                body = m.body_parentid[body]
            return top

        self.fingers = [TaskEnv._subtree_geoms(m, m.body(b).id) for b in ("hand_thumb_dp", "hand_index_dp")]
        self.objects: dict[str, list[int]] = {}
        for g in range(m.ngeom):
            name = owner(m.geom_bodyid[g])
            if name is not None:
                self.objects.setdefault(name, []).append(g)

    def __call__(self, d: mujoco.MjData) -> dict[str, float]:
        out = {}
        for name, geoms in self.objects.items():
            out[name] = max(min(mujoco.mj_geomDistance(self.model, d, int(f), g, FAR_GAP, None)
                                for f in finger for g in geoms) for finger in self.fingers)
        return out


def _transit_gate(env: TaskEnv, expert) -> float:
    """1 in free transit, fading to 0 within ~5 cm of the current waypoint (grasps stay precise)."""
    if expert.done:
        return 0.0
    wp = expert.waypoints[expert.index]
    target = wp.pose(env) if callable(wp.pose) else wp.pose
    dist = np.linalg.norm(target[:3, 3] - env.ee_T()[:3, 3])
    return float(np.clip((dist - 0.05) / 0.1, 0.0, 1.0))


def _smooth_noise(rng: np.random.Generator, t: np.ndarray, freqs: tuple[float, float], n: int = 4) -> np.ndarray:
    """A band-limited signal in [-1, 1]: a sum of sinusoids with random frequencies and phases."""
    f = rng.uniform(*freqs, size=n)
    phi = rng.uniform(0, 2 * np.pi, size=n)
    return np.sin(2 * np.pi * f[None] * t[:, None] + phi[None]).sum(axis=1) / n


def camera_path(rng: np.random.Generator, times: np.ndarray, motion: CameraMotion, hand: np.ndarray,
                scene_centre: np.ndarray, forearm: np.ndarray) -> np.ndarray:
    """T_world_cam (OpenCV) per frame: a person's head or hand-held camera looking at the work.

    The person stands where their arm comes from: behind the scene along the mean horizontal
    direction of the forearm (``forearm``: unit vectors from wrist toward elbow, per frame).
    """
    duration = max(times[-1], 1.0)
    back = forearm[:, :2].mean(axis=0)
    back = back / (np.linalg.norm(back) + 1e-9)
    side_dir = np.array([-back[1], back[0], 0.0])
    back3 = np.array([back[0], back[1], 0.0])
    head = np.array([scene_centre[0], scene_centre[1], 0.0]) + HEAD_DISTANCE * back3 + [0, 0, HEAD_HEIGHT]
    u = times / duration  # 0..1 over the take
    # A slow sweep around the workspace over the whole take (so the path always spans a good arc),
    # plus slower wobble; the camera also leans in and out (distance changes).
    sweep = np.sin(np.pi * (u - 0.5) * rng.uniform(0.8, 1.0) + rng.uniform(-0.3, 0.3))
    along = motion.sway[0] * _smooth_noise(rng, times, (0.05, 0.2))
    across = motion.sway[1] * (0.8 * sweep * rng.choice([-1, 1]) + 0.2 * _smooth_noise(rng, times, (0.05, 0.2)))
    up = motion.sway[2] * _smooth_noise(rng, times, (0.05, 0.25))
    pos = head + along[:, None] * back3 + across[:, None] * side_dir + up[:, None] * [0, 0, 1.0]
    # Gaze: mostly on the hand, partly on the scene, drifting; now and then it wanders off the work.
    w_hand = 0.55 + 0.25 * _smooth_noise(rng, times, (0.05, 0.15))
    gaze = w_hand[:, None] * hand + (1 - w_hand[:, None]) * scene_centre
    # Glances away (at the other objects, the room): a few smooth excursions that together last
    # 10-35 % of the take, far enough that the hand leaves the image or is cut by its border.
    away = np.zeros_like(times)
    n_glances = max(1, int(round(duration / 5.0)))
    share = rng.uniform(0.1, 0.35)
    width = share * duration / n_glances
    for centre in rng.uniform(0.1, 0.9, size=n_glances) * duration:
        x = np.clip((times - centre) / width + 0.5, 0.0, 1.0)
        away = np.maximum(away, np.sin(np.pi * x) ** 2)
    sign = rng.choice([-1.0, 1.0])
    turn = np.stack([geo.axis_angle_to_matrix([0, 0, sign * motion.glance * a]) for a in away])
    gaze = pos + np.einsum("nij,nj->ni", turn, gaze - pos) + 0.2 * away[:, None] * [0, 0, 1.0]
    tremor_p = motion.tremor_pos * np.stack([_smooth_noise(rng, times, (3, 9)) for _ in range(3)], axis=1)
    tremor_r = motion.tremor_rot * np.stack([_smooth_noise(rng, times, (3, 9)) for _ in range(3)], axis=1)
    roll = 0.05 * _smooth_noise(rng, times, (0.05, 0.2))
    out = np.empty((len(times), 4, 4))
    for i in range(len(times)):
        p = pos[i] + tremor_p[i]
        z = gaze[i] - p
        z /= np.linalg.norm(z)
        x = np.cross(z, [0.0, 0.0, 1.0])  # OpenCV: x right, y down, z forward
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        R = np.stack([x, y, z], axis=1) @ geo.axis_angle_to_matrix([0, 0, roll[i]])
        out[i] = geo.make_T(geo.axis_angle_to_matrix(tremor_r[i]) @ R, p)
    return out


def path_span(T_world_cam: np.ndarray) -> tuple[float, float]:
    """(largest distance between two camera positions in m, largest angle between two views in rad)."""
    p = T_world_cam[:, :3, 3]
    d = np.linalg.norm(p[:, None] - p[None], axis=-1).max()
    z = T_world_cam[:, :3, 2]
    ang = np.arccos(np.clip(z @ z.T, -1, 1)).max()
    return float(d), float(ang)


@dataclass
class SynthConfig:
    task: str
    seed: int
    camera_motion: str = "calm"
    hand: str = "right"
    fps: float = 30.0
    width: int = 640
    height: int = 480


def synthesize(cfg: SynthConfig, out, force: bool = False, progress: bool = True) -> dict:
    """Write one egocentric recording of a successful human demonstration; returns its summary."""
    if cfg.camera_motion not in MOTIONS:
        raise ValueError(f"unknown camera motion {cfg.camera_motion!r}: one of {', '.join(MOTIONS)}")
    env = make(cfg.task, robot="hand", hand_side=cfg.hand)
    K = env.camera_intrinsics("ego", cfg.height, cfg.width)
    camera = CameraInfo(width=cfg.width, height=cfg.height, fps=cfg.fps,
                        color=Intrinsics(K[0, 0], K[1, 1], K[0, 2], K[1, 2]),
                        extra={"source": "egoshot synth", "task": cfg.task})
    writer = RecordingWriter(out, camera, force=force)
    try:
        take = simulate_take(env, cfg.seed, cfg.fps)
        summary = _render_take(env, take, cfg, camera, writer, progress)
        writer.commit()
    except BaseException:
        writer.abort()
        raise
    finally:
        env.close()
    return summary


def _render_take(env: TaskEnv, take: Take, cfg: SynthConfig, camera: CameraInfo, writer: RecordingWriter,
                 progress: bool) -> dict:
    m, d = env.model, env.data
    K = camera.color.K
    kp_sites = [m.site(f"hand_kp{i}").id for i in range(21)]
    ee_site = m.site("ee").id
    hand_geoms = TaskEnv._subtree_geoms(m, m.body("hand_root").id)
    n = len(take.times)

    def set_state(i: int) -> None:
        d.qpos[:] = take.qpos[i]
        d.mocap_pos[:] = take.mocap_pos[i]
        d.mocap_quat[:] = take.mocap_quat[i]
        d.eq_active[:] = take.eq_active[i]
        mujoco.mj_forward(m, d)

    joints = np.empty((n, 21, 3))
    pinch = np.empty((n, 3))
    forearm = np.empty((n, 3))
    root = m.body("hand_root").id
    objects = {name: np.empty((n, 4, 4)) for name in env.task.objects}
    contact = _ContactGaps(env)
    gaps = {name: np.empty(n) for name in contact.objects}
    for i in range(n):
        set_state(i)
        joints[i] = d.site_xpos[kp_sites]
        pinch[i] = d.site_xpos[ee_site]
        forearm[i] = -d.xmat[root].reshape(3, 3)[:, 1]  # the forearm trails the hand's -y axis
        for name in objects:
            objects[name][i] = env.body_T(name)
        for name, gap in contact(d).items():
            gaps[name][i] = gap
    scene_centre = np.mean([T[0, :3, 3] for T in objects.values()], axis=0)

    # Draw camera paths until the hand is in view in a share of frames well inside VISIBLE_SHARE
    # (occlusion, known only after rendering, lowers it a little); else keep the closest.
    lo, hi = VISIBLE_SHARE[0] + 0.1, VISIBLE_SHARE[1] - 0.07
    best = None
    for attempt in range(20):
        rng = np.random.default_rng([cfg.seed, 7919, attempt])
        path = camera_path(rng, take.times, MOTIONS[cfg.camera_motion], pinch, scene_centre, forearm)
        share = np.mean(_in_view(joints, path, K, camera.width, camera.height).sum(axis=1) >= HAND_IN_VIEW_MIN_JOINTS)
        miss = max(lo - share, share - hi, 0.0)
        if best is None or miss < best[0]:
            best = (miss, path)
        if miss == 0.0:
            break
    T_wc = best[1]

    cam = m.cam("ego").id
    renderer = env.renderer(camera.height, camera.width)
    visibility = np.zeros((n, 21), bool)
    bar = tqdm(range(n), desc=f"rendering {cfg.task}", unit="frame", disable=None if progress else True, leave=False)
    for i in bar:
        set_state(i)
        T_mj = T_wc[i] @ np.diag([1.0, -1.0, -1.0, 1.0])  # OpenCV -> MuJoCo camera axes
        m.cam_pos[cam] = T_mj[:3, 3]
        m.cam_quat[cam] = geo.matrix_to_quat(T_mj[:3, :3])
        mujoco.mj_forward(m, d)  # the camera is a world body child: refresh its pose
        rgb, depth, geom_ids = render_passes(renderer, m, d, "ego")
        visibility[i] = _visible(joints[i], T_wc[i], K, depth, np.isin(geom_ids, hand_geoms))
        writer.add_frame(rgb, depth)

    seen = hand_seen(visibility, _in_view(joints, T_wc, K, camera.width, camera.height))
    truth = writer.path("truth")
    np.save(truth / "world_from_camera.npy", T_wc)
    np.save(truth / "hand_joints_world.npy", joints)
    np.save(truth / "hand_visibility.npy", visibility)
    np.save(truth / "timestamps.npy", take.times)
    np.savez(truth / "object_poses.npz", **objects)
    np.savez(truth / "contact_gaps.npz", **gaps)
    span_m, span_rad = path_span(T_wc)
    summary = {
        "task": cfg.task, "seed": cfg.seed, "variant": take.variant, "hand": cfg.hand,
        "camera_motion": cfg.camera_motion, "fps": cfg.fps, "frames": n, "duration_s": float(take.times[-1]),
        "hand_visible_share": float(seen.mean()), "camera_path_span_m": span_m,
        "camera_path_span_deg": float(np.rad2deg(span_rad)), "demo_speed": take.speed,
        "takes_drawn": take.attempts, "subtasks": [
            {"name": name, "frame": frame} for name, frame in zip(env.task.subtasks, take.subtask_frames)],
        "grasp_events": take.grasp_events, "objects": list(env.task.objects),
        "config": asdict(cfg),
    }
    writer.path("truth/events.json").write_text(json.dumps(summary, indent=2))
    _write_contact_sheet(writer, joints, visibility, T_wc, K, summary)
    return summary


def _write_contact_sheet(writer: RecordingWriter, joints, visibility, T_wc, K, summary, n: int = 12) -> None:
    """contact_sheet.png: 12 frames across the take with the true keypoints drawn (hidden: hollow)."""
    from PIL import Image

    from egoshot.visualize import contact_sheet, draw_hand, save_png

    idx = np.linspace(0, len(joints) - 1, n).astype(int)
    frames, labels = [], []
    names = {s["frame"]: s["name"] for s in summary["subtasks"]}
    for i in idx:
        rgb = np.asarray(Image.open(writer.tmp / "color" / f"{i:06d}.png").convert("RGB"))
        uv, z = geo.project(joints[i], T_wc[i], K)
        if np.all(z > 0.05):
            rgb = draw_hand(rgb, uv, visibility[i])
        done = [name for f, name in names.items() if f <= i]
        frames.append(rgb)
        labels.append(f"#{i}  {done[-1] if done else ''}")
    save_png(writer.path("contact_sheet.png"), contact_sheet(frames, labels))


def hand_seen(visibility: np.ndarray, in_view: np.ndarray) -> np.ndarray:
    """Per frame: is the hand shown (mostly in the image, partly unoccluded)?"""
    return (in_view.sum(axis=-1) >= HAND_IN_VIEW_MIN_JOINTS) & (visibility.sum(axis=-1) >= HAND_SEEN_MIN_JOINTS)


def _in_view(joints: np.ndarray, T_wc: np.ndarray, K: np.ndarray, w: int, h: int) -> np.ndarray:
    return np.stack([geo.in_image(*geo.project(joints[i], T_wc[i], K), w, h) for i in range(len(joints))])


def _visible(joints: np.ndarray, T_wc: np.ndarray, K: np.ndarray, depth: np.ndarray,
             hand_mask: np.ndarray) -> np.ndarray:
    """In view, on a hand pixel, and no surface more than OCCLUSION_TOLERANCE in front of the joint."""
    h, w = depth.shape
    uv, z = geo.project(joints, T_wc, K)
    vis = np.zeros(len(joints), bool)
    for j, ((u, v), zj) in enumerate(zip(uv, z)):
        iu, iv = int(round(u)), int(round(v))
        if zj > 0.05 and 0 <= iu < w and 0 <= iv < h:
            vis[j] = hand_mask[iv, iu] and depth[iv, iu] > zj - OCCLUSION_TOLERANCE
    return vis


__all__ = ["SynthConfig", "synthesize", "simulate_take", "camera_path", "path_span", "CAMERA_MOTIONS"]
