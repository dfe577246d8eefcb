"""Pretraining demos: the simulated manipulation primitives (the paper's D_s) in the demo format.

A recorded primitive reads as if ``egoshot extract`` had made it from a perfect recording, so that
training consumes it like a human demo: one sample per control step (``fps = 1 / CONTROL_DT``), the
end effector's pose in the interactive object's frame, gripper events where the expert's command
changes, the objects' clouds from the robot's front and side cameras at the first frame.

Object frames follow ``egoshot.perception.tracking.object_frame`` (origin at the object's centre on
the table, z up the table normal, x horizontal) but are built from the bodies' poses, so they are
exact.  A free object's frame moves rigidly with it (extraction carries a held object with the hand);
a mechanism's (``Primitive.anchored``: the crate on its rail, the dial) stays where it was at reset, as
extraction keeps a fixed object still while it is pulled or turned -- so the pull or turn shows in the
trajectory instead of vanishing into a moving frame.
"""

from __future__ import annotations

import warnings
import zlib
from pathlib import Path

import numpy as np

from egoshot import __version__
from egoshot import geometry as geo
from egoshot.data.demo import Demo
from egoshot.motion.keyframes import change_points, interaction_segments, interaction_signals
from egoshot.motion.trajectory import directional_actions
from egoshot.recording.format import CameraInfo, Intrinsics
from egoshot.sim.env import CONTROL_DT, TaskEnv
from egoshot.sim.primitives import PRIMITIVES, TipDistance, make_primitive
from egoshot.sim.scene import TABLE_TOP

VOXEL = 0.004  # m: cloud resolution
CLOUD_CAMERAS = ("front", "side")
CAMERA = "front"  # T_cam_obj's camera
ATTEMPTS = 3  # seeds tried per demo before giving up on it
MIN_POINTS = 20  # an object with fewer cloud points was not seen: the demo would have no model of it


def upright_frame(T_world_body: np.ndarray) -> np.ndarray:
    """T_world_obj: at the body's centre dropped onto the table, z up, x the body's x made horizontal."""
    x = T_world_body[:3, 0].copy()
    x[2] = 0.0
    if np.linalg.norm(x) < 1e-6:  # the body's x points up: use its y
        x = T_world_body[:3, 1].copy()
        x[2] = 0.0
    x /= np.linalg.norm(x)
    z = np.array([0.0, 0.0, 1.0])
    return geo.make_T(np.stack([x, np.cross(z, x), z], axis=1), [*T_world_body[:2, 3], TABLE_TOP])


class ObjectFrames:
    """Every task object's frame, per sample: rigid on a free body, fixed for an anchored mechanism."""

    def __init__(self, env: TaskEnv):
        self.anchored = set(getattr(env.task, "anchored", ()))
        self.T_world_obj0 = {name: upright_frame(env.body_T(name)) for name in env.task.objects}
        self.T_body_obj = {name: geo.invert(env.body_T(name)) @ T for name, T in self.T_world_obj0.items()}

    def __call__(self, env: TaskEnv) -> dict[str, np.ndarray]:
        return {name: T0 if name in self.anchored else env.body_T(name) @ self.T_body_obj[name]
                for name, T0 in self.T_world_obj0.items()}


def _clouds_world(env: TaskEnv) -> dict[str, np.ndarray]:
    """Each object's points seen by the front and side cameras (world frame)."""
    views = [env.point_clouds(cam) for cam in CLOUD_CAMERAS]
    return {name: np.concatenate([v[name] for v in views]) for name in env.task.objects}


def voxel_down(points: np.ndarray, voxel: float = VOXEL) -> np.ndarray:
    import open3d as o3d

    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, float)))
    return np.asarray(cloud.voxel_down_sample(voxel).points)


def _camera_json(env: TaskEnv, kind: str) -> dict:
    h, w = env.camera_size
    K = env.camera_intrinsics(CAMERA, h, w)
    return CameraInfo(width=w, height=h, fps=1 / CONTROL_DT, color=Intrinsics(K[0, 0], K[1, 1], K[0, 2], K[1, 2]),
                      extra={"source": "egoshot pretraining", "task": kind, "camera": CAMERA,
                             "T_world_cam": env.camera_pose(CAMERA).tolist()}).to_json()


def _events(closed: np.ndarray, dist: np.ndarray, names: list[str]) -> list[dict]:
    """Close/open events where the command changes; a close is on the nearest object, an open lets go of
    what the last close took."""
    events, held = [], None
    for i in np.flatnonzero(np.diff(np.concatenate([[False], closed]).astype(int))):
        if closed[i]:
            held = names[int(np.argmin(dist[:, i]))]
        events.append({"frame": int(i), "event": "close" if closed[i] else "open", "object": held})
    return events


def record_primitive(kind: str, seed: int, robot: str = "gripper", env: TaskEnv | None = None) -> Demo | None:
    """One expert episode of primitive ``kind`` (env seeded with ``seed``) as a demo, or None if the
    expert failed (or the cameras do not see every object).  Pass ``env`` (from
    ``make_primitive(kind, robot)``) to reuse it across calls."""
    if env is not None and env.task.name != kind:
        raise ValueError(f"record_primitive({kind!r}) was given an env of {env.task.name!r}")
    own = env is None
    env = env or make_primitive(kind, robot)
    try:
        return _record(env, kind, seed)
    finally:
        if own:
            env.close()


def _record(env: TaskEnv, kind: str, seed: int) -> Demo | None:
    env.reset(seed=seed)
    expert = env.task.expert(env)
    frames_of, tip_distance = ObjectFrames(env), TipDistance(env)
    clouds = _clouds_world(env)
    if min(len(c) for c in clouds.values()) < MIN_POINTS:
        return None

    def sample():
        return env.ee_T(), env.gripper_width(), frames_of(env), tip_distance(env)

    samples, commands, info = [sample()], [], {}
    for _ in range(env.task.max_steps):
        action = expert(env)
        commands.append(action[6] > 0.5)
        *_, info = env.step(action)
        samples.append(sample())
        if expert.done:
            break
    if not info.get("is_success"):
        return None
    commands.append(commands[-1])  # the last sample keeps the last command

    names = list(env.task.objects)
    T_world_ee = np.stack([s[0] for s in samples])
    width = np.array([s[1] for s in samples])
    T_world = {name: np.stack([s[2][name] for s in samples]) for name in names}
    dist = np.stack([s[3] for s in samples], axis=1)  # (K objects, N)
    closed = np.array(commands)
    events = _events(closed, dist, names)
    main = next((e["object"] for e in events if e["event"] == "close"), names[0])
    order = [main] + [n for n in names if n != main]

    fps = 1 / CONTROL_DT
    frames = np.arange(len(samples))
    T_main_world = np.linalg.inv(T_world[main])
    T_obj_gripper = T_main_world @ T_world_ee
    actions = directional_actions(T_obj_gripper, frames, fps, closed)
    distance = dist.min(axis=0)  # to the nearest object, as extraction measures it
    cps = frames[change_points(interaction_signals(T_obj_gripper, frames, fps, distance, closed))]
    others = {n: T_main_world @ T_world[n] for n in order[1:]}
    demo_clouds = {"object": voxel_down(geo.transform_points(T_main_world[0], clouds[main]))}
    demo_clouds.update({n: voxel_down(geo.transform_points(T_main_world[0], clouds[n])) for n in order[1:]})
    meta = {"source": "egoshot pretraining", "primitive": kind, "seed": int(seed), "reference_frame": 0,
            "success": True, "variant": env.variant, "robot": env.robot_kind, "egoshot_version": __version__}
    return Demo(fps=fps, frames=frames, T_obj_gripper=T_obj_gripper, width=width, closed=closed, distance=distance,
                actions=actions, hand_visible=np.ones(len(frames), bool),
                T_cam_obj=np.linalg.inv(env.camera_pose(CAMERA)) @ T_world[main], events=events,
                segments=interaction_segments(events, cps, 0), change_points=[int(c) for c in cps], objects=order,
                T_obj_other=others, clouds=demo_clouds, camera=_camera_json(env, kind), meta=meta)


def episode_seed(seed: int, kind: str, index: int, attempt: int = 0) -> int:
    """The env seed of demo ``index`` of ``kind``: fixed by (seed, kind, index, attempt) alone, so a
    generation resumed or run for other kinds makes the same demos."""
    return int(np.random.SeedSequence([seed, zlib.crc32(kind.encode()), index, attempt]).generate_state(1)[0])


def generate_pretraining(out: Path, episodes_per_primitive: int, seed: int = 0, kinds=None,
                         progress: bool = True, robot: str = "gripper", low_starts: float = 0.0) -> list[Path]:
    """Record ``episodes_per_primitive`` successful demos of each primitive into ``out/{kind}-{i:04d}``,
    ``low_starts`` of them starting low (``Primitive.start_pose``).

    Demos already there are kept (saves are atomic, so a folder there is complete): an interrupted
    generation resumes.  A failed expert episode is retried with the next seed, up to ATTEMPTS; a demo
    that still fails is left out with a warning.  Returns the demo folders."""
    from tqdm import tqdm

    kinds = list(PRIMITIVES if kinds is None else kinds)
    unknown = [k for k in kinds if k not in PRIMITIVES]
    if unknown:
        raise ValueError(f"unknown primitive(s) {', '.join(unknown)}: choose from {', '.join(PRIMITIVES)}")
    out = Path(out)
    envs: dict[str, TaskEnv] = {}
    paths = []
    jobs = [(kind, i) for kind in kinds for i in range(episodes_per_primitive)]
    try:
        for kind, i in tqdm(jobs, desc="pretraining demos", unit="demo", disable=not progress):
            path = out / f"{kind}-{i:04d}"
            if not (path / "demo.npz").is_file():
                env = envs.get(kind) or envs.setdefault(kind, make_primitive(kind, robot, low_starts))
                demo = None
                for attempt in range(ATTEMPTS):
                    demo = _record(env, kind, episode_seed(seed, kind, i, attempt))
                    if demo is not None:
                        break
                if demo is None:
                    warnings.warn(f"{kind} demo {i}: the expert failed {ATTEMPTS} times; left out", stacklevel=2)
                    continue
                demo.save(path)
            paths.append(path)
    finally:
        for env in envs.values():
            env.close()
    return paths
