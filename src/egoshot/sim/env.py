"""The gymnasium environment every task shares, and the ``Task`` interface a task implements.

Action (7,): ``[vx, vy, vz, wx, wy, wz, g]`` -- the end effector's linear (m/s) and angular (rad/s)
velocity in the world frame, held for one control step, and the gripper command g in [0, 1]
(0 open, 1 closed). Speeds beyond ``MAX_LINEAR_SPEED``/``MAX_ANGULAR_SPEED`` are clipped; an action
of the wrong shape or with NaN/inf raises ``InvalidActionError``.

Observation (dict): ``ee_pose`` [x y z qw qx qy qz], ``gripper_width`` (m), ``joint_pos`` (7, zeros for
the floating gripper), ``object_poses`` (one pose row per task object, privileged) and, with
``obs_mode="rgbd"``, per camera ``{cam}_rgb``, ``{cam}_depth`` (metres), ``{cam}_seg`` (object
index + 1 per pixel, 0 elsewhere), ``{cam}_K`` (intrinsics) and ``{cam}_T_world_cam`` (OpenCV
extrinsics), for cam in ``CAMERAS``: ``front`` (across the table, facing the robot), ``side`` (from
the robot's right; it sees handles that face the robot) and ``wrist``.  Segmented point clouds
come from ``env.point_clouds()``.

Subtasks are sequential: each step only the first pending one is tested, and once done it stays
done.  ``info["subtasks"]`` lists them, ``info["is_success"]`` is true once the last one is done.
"""

from __future__ import annotations

import atexit
import weakref
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Any, ClassVar

import gymnasium as gym
import mujoco
import numpy as np

from egoshot import geometry as geo
from egoshot.errors import InvalidActionError
from egoshot.sim.hand import add_grasp_welds
from egoshot.sim.robot import RobotController, contact_body_ids
from egoshot.sim.scene import WORKSPACE, base_spec

CONTROL_DT = 0.05  # 20 Hz
MAX_LINEAR_SPEED = 0.5  # m/s
MAX_ANGULAR_SPEED = 2.0  # rad/s
HOME_EE = geo.make_T(np.diag([1.0, -1.0, -1.0]), [0.35, 0.0, 0.35])  # above the table, pointing down
CAMERAS = ("front", "side", "wrist")
ROBOTS = ("panda", "gripper", "hand")  # "hand": the human hand of synthetic demonstrations
_OPEN_ENVS: "weakref.WeakSet[TaskEnv]" = weakref.WeakSet()


def _close_renderers() -> None:
    for env in list(_OPEN_ENVS):
        env.close()


class Task(ABC):
    """One manipulation task: its objects, randomisation, subtask detectors and scripted expert."""

    name: ClassVar[str]
    subtasks: ClassVar[tuple[str, ...]]
    variants: ClassVar[tuple[str, ...]]  # object variants; they differ in shape or size
    objects: ClassVar[tuple[str, ...]]  # bodies whose poses and point clouds are observed
    # Control steps per trial: time for a robot at its safe pace (0.2-0.25 m/s) to follow a human's demo
    # of the task, which a person does about twice as fast (pull-drawer: 20 s by hand, ~35 s by robot).
    max_steps: ClassVar[int] = 500
    # The synthetic person's time limit for one take (``sim.egocentric``): recordings depend on it, so it
    # stays put when the robot's limit changes.
    human_steps: ClassVar[int] = 500
    description: ClassVar[str] = ""

    @abstractmethod
    def build(self, spec: mujoco.MjSpec, variant: str) -> None:
        """Add this task's objects (for ``variant``) to the world of ``spec``."""

    @abstractmethod
    def reset(self, env: "TaskEnv", rng: np.random.Generator) -> None:
        """Randomise object poses in ``env.data`` (called after the model's default state is loaded)."""

    @abstractmethod
    def subtask_done(self, env: "TaskEnv", index: int) -> bool:
        """Whether subtask ``index`` holds now, judged from the simulation's state."""

    @abstractmethod
    def expert(self, env: "TaskEnv") -> "Any":
        """A fresh scripted expert for the current episode: a callable ``expert(env) -> action``."""

    def start_pose(self, env: "TaskEnv", rng: np.random.Generator) -> np.ndarray:
        """Where the end effector starts (T_world_ee)."""
        T = HOME_EE.copy()
        T[:3, 3] += rng.uniform([-0.03, -0.03, -0.02], [0.03, 0.03, 0.02])
        return T


@dataclass
class CameraFrame:
    rgb: np.ndarray  # (H, W, 3) uint8
    depth: np.ndarray  # (H, W) float32 metres along the optical axis; 0 where nothing is seen
    seg: np.ndarray  # (H, W) int32: index into task.objects + 1, 0 for everything else
    K: np.ndarray  # 3x3 pinhole intrinsics
    T_world_cam: np.ndarray  # OpenCV camera frame (x right, y down, z forward)


class TaskEnv(gym.Env):
    metadata = {"render_modes": ["rgb_array"], "render_fps": int(round(1 / CONTROL_DT))}
    control_dt = CONTROL_DT  # s per step

    def __init__(self, task: Task, robot: str = "panda", obs_mode: str = "state",
                 camera_size: tuple[int, int] = (240, 320), render_mode: str | None = "rgb_array",
                 variant: str | None = None, hand_side: str = "right"):
        if robot not in ROBOTS:
            raise ValueError(f"unknown robot {robot!r}: use one of {', '.join(ROBOTS)}")
        if obs_mode not in ("state", "rgbd"):
            raise ValueError(f"unknown obs_mode {obs_mode!r}: use 'state' or 'rgbd'")
        if variant is not None and variant not in task.variants:
            raise ValueError(f"unknown variant {variant!r} for {task.name}: one of {', '.join(task.variants)}")
        self.task, self.robot_kind, self.obs_mode = task, robot, obs_mode
        self.hand_side = hand_side
        self.cameras = CAMERAS if robot != "hand" else ("front", "side")  # a person has no wrist camera
        self.camera_size = camera_size  # (height, width)
        self.render_mode = render_mode
        self.fixed_variant = variant
        self._worlds: dict[str, tuple] = {}  # variant -> (model, data, controller, object geoms)
        self._renderer: mujoco.Renderer | None = None
        self._renderer_key = None
        self.variant = variant or task.variants[0]
        self._load_world(self.variant)
        self.action_space = gym.spaces.Box(
            low=np.array([-MAX_LINEAR_SPEED] * 3 + [-MAX_ANGULAR_SPEED] * 3 + [0.0], dtype=np.float32),
            high=np.array([MAX_LINEAR_SPEED] * 3 + [MAX_ANGULAR_SPEED] * 3 + [1.0], dtype=np.float32))
        n_obj = len(task.objects)
        box = lambda *shape, lo=-np.inf, hi=np.inf: gym.spaces.Box(lo, hi, shape=shape, dtype=np.float64)
        spaces = {"ee_pose": box(7), "gripper_width": box(1), "joint_pos": box(7), "object_poses": box(n_obj, 7)}
        if obs_mode == "rgbd":
            h, w = camera_size
            for cam in self.cameras:
                spaces[f"{cam}_rgb"] = gym.spaces.Box(0, 255, (h, w, 3), np.uint8)
                spaces[f"{cam}_depth"] = gym.spaces.Box(0, np.inf, (h, w), np.float32)
                spaces[f"{cam}_seg"] = gym.spaces.Box(0, n_obj, (h, w), np.int32)
                spaces[f"{cam}_K"] = box(3, 3)
                spaces[f"{cam}_T_world_cam"] = box(4, 4)
        self.observation_space = gym.spaces.Dict(spaces)
        self.progress = 0
        self.steps = 0
        self.episode_seed: int | None = None
        self.physics_hook = None  # called after every physics step when set: hook(env)

    # -- world ---------------------------------------------------------------------------------
    def _load_world(self, variant: str) -> None:
        if variant not in self._worlds:
            spec = base_spec(self.robot_kind, self.hand_side)
            self.task.build(spec, variant)
            model = spec.compile()
            if self.robot_kind == "hand":  # the human hand may weld what it pinches: declare the welds
                movable = sorted({model.body(b).name for name in self.task.objects
                                  for b in self._subtree_bodies(model, model.body(name).id)
                                  if model.body_weldid[b] != 0})
                add_grasp_welds(spec, movable)
                model = spec.compile()
            data = mujoco.MjData(model)
            controller = RobotController(model, self.robot_kind, WORKSPACE, hand_side=self.hand_side)
            object_geoms = [self._subtree_geoms(model, model.body(name).id) for name in self.task.objects]
            self._worlds[variant] = (model, data, controller, object_geoms)
        self.model, self.data, self.controller, self._object_geoms = self._worlds[variant]
        self.variant = variant
        self.n_substeps = int(round(CONTROL_DT / self.model.opt.timestep))  # PHYSICS_DT, unless a task sets its own

    @staticmethod
    def _subtree_bodies(model: mujoco.MjModel, root: int) -> list[int]:
        bodies = [root]
        for b in range(root + 1, model.nbody):  # MuJoCo orders children after their parents
            if model.body_parentid[b] in bodies:
                bodies.append(b)
        return bodies

    @classmethod
    def _subtree_geoms(cls, model: mujoco.MjModel, root: int) -> np.ndarray:
        bodies = set(cls._subtree_bodies(model, root))
        return np.array([g for g in range(model.ngeom) if model.geom_bodyid[g] in bodies])

    # -- gymnasium -----------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.episode_seed = seed  # None: the episode goes on from the generator of the last seeded one
        options = options or {}
        variant = options.get("variant", self.fixed_variant)
        if variant is None:
            variant = self.task.variants[int(self.np_random.integers(len(self.task.variants)))]
        elif variant not in self.task.variants:
            raise ValueError(f"unknown variant {variant!r} for {self.task.name}: one of "
                             f"{', '.join(self.task.variants)}")
        self._load_world(variant)
        mujoco.mj_resetData(self.model, self.data)
        self.task.reset(self, self.np_random)
        self.controller.reset(self.data, self.task.start_pose(self, self.np_random))
        mujoco.mj_forward(self.model, self.data)
        # Let objects settle on the table before the episode starts.
        for _ in range(50):
            mujoco.mj_step(self.model, self.data)
        self.progress, self.steps = 0, 0
        self._update_progress()
        return self._obs(), self._info()

    def step(self, action):
        a = np.asarray(action, dtype=float)
        if a.shape != (7,):
            raise InvalidActionError(f"action must have shape (7,) [vx vy vz wx wy wz gripper], got {a.shape}")
        if not np.all(np.isfinite(a)):
            raise InvalidActionError(f"action contains NaN or inf: {a.tolist()}")
        v = geo.clip_norm(a[:3], MAX_LINEAR_SPEED)
        w = geo.clip_norm(a[3:6], MAX_ANGULAR_SPEED)
        self.controller.command(self.data, v, w, float(np.clip(a[6], 0.0, 1.0)), CONTROL_DT)
        if self.physics_hook is None:
            mujoco.mj_step(self.model, self.data, nstep=self.n_substeps)
        else:  # e.g. a recorder that samples frames at its own rate
            for _ in range(self.n_substeps):
                mujoco.mj_step(self.model, self.data)
                self.physics_hook(self)
        self.steps += 1
        self._update_progress()
        terminated = self.progress == len(self.task.subtasks)
        truncated = not terminated and self.steps >= self.task.max_steps
        reward = float(self.progress)
        return self._obs(), reward, terminated, truncated, self._info()

    def _update_progress(self) -> None:
        while self.progress < len(self.task.subtasks) and self.task.subtask_done(self, self.progress):
            self.progress += 1

    def _obs(self) -> dict:
        obs = {
            "ee_pose": geo.T_to_pose(self.controller.ee_T(self.data)),
            "gripper_width": np.array([self.controller.gripper_width(self.data)]),
            "joint_pos": self.controller.joint_positions(self.data),
            "object_poses": np.stack([geo.T_to_pose(T) for T in self.object_poses().values()]),
        }
        if self.obs_mode == "rgbd":
            for cam in self.cameras:
                frame = self.render_camera(cam)
                obs[f"{cam}_rgb"], obs[f"{cam}_depth"], obs[f"{cam}_seg"] = frame.rgb, frame.depth, frame.seg
                obs[f"{cam}_K"], obs[f"{cam}_T_world_cam"] = frame.K, frame.T_world_cam
        return obs

    def _info(self) -> dict:
        done = [i < self.progress for i in range(len(self.task.subtasks))]
        return {"subtasks": dict(zip(self.task.subtasks, done)), "num_subtasks_done": self.progress,
                "is_success": self.progress == len(self.task.subtasks), "variant": self.variant,
                "ik_residual": self.controller.ik_residual}

    def render(self):
        return self.render_rgb("front")

    def close(self):
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    # -- state queries (privileged: experts, detectors, evaluation) ----------------------------
    def body_T(self, name: str) -> np.ndarray:
        b = self.model.body(name).id
        return geo.make_T(self.data.xmat[b].reshape(3, 3), self.data.xpos[b])

    def object_poses(self) -> dict[str, np.ndarray]:
        return {name: self.body_T(name) for name in self.task.objects}

    def ee_T(self) -> np.ndarray:
        return self.controller.ee_T(self.data)

    def gripper_width(self) -> float:
        return self.controller.gripper_width(self.data)

    def joint_q(self, name: str) -> float:
        return float(self.data.qpos[self.model.joint(name).qposadr[0]])

    def set_free_pose(self, joint: str, T: np.ndarray) -> None:
        """Place a free-jointed body (at reset)."""
        adr = self.model.joint(joint).qposadr[0]
        self.data.qpos[adr:adr + 7] = geo.T_to_pose(T)

    def contact_bodies(self) -> set[tuple[int, int]]:
        """Pairs of body ids currently in contact (both orders)."""
        b1, b2 = (b.tolist() for b in contact_body_ids(self.model, self.data))
        return set(zip(b1, b2)) | set(zip(b2, b1))

    def touching(self, body_a: str, body_b: str) -> bool:
        a, b = self.model.body(body_a).id, self.model.body(body_b).id
        b1, b2 = contact_body_ids(self.model, self.data)
        return bool(np.any(((b1 == a) & (b2 == b)) | ((b1 == b) & (b2 == a))))

    def finger_contact(self, body: str) -> bool:
        """Either finger (the human hand: thumb or index) touches ``body``: not yet released."""
        return any(self.touching(f, body) for f in self.controller.finger_bodies)

    def grasped(self, body: str) -> bool:
        """Both fingers (the human hand: thumb and index) touch ``body``: a grasp."""
        return all(self.touching(f, body) for f in self.controller.finger_bodies)

    # -- cameras -------------------------------------------------------------------------------
    def renderer(self, height: int, width: int) -> mujoco.Renderer:
        """The env's offscreen renderer at this size (made on first use, freed by ``close``)."""
        key = (id(self.model), height, width)
        if self._renderer_key != key:
            self.close()
            ensure_offscreen_size(self.model, height, width)
            try:
                self._renderer = mujoco.Renderer(self.model, height, width)
            except mujoco.FatalError as e:
                raise RuntimeError(f"cannot render offscreen ({e}): set MUJOCO_GL=egl before mujoco is first "
                                   "imported (importing egoshot.sim first does it)") from None
            self._renderer_key = key
            if not _OPEN_ENVS:
                # Free GL contexts at exit before EGL is terminated: atexit runs last-registered
                # first, and mujoco registers eglTerminate when the first context is made.
                atexit.register(_close_renderers)
            _OPEN_ENVS.add(self)
        return self._renderer

    def camera_intrinsics(self, camera: str, height: int, width: int) -> np.ndarray:
        fovy = np.deg2rad(self.model.cam(camera).fovy[0])
        f = 0.5 * height / np.tan(fovy / 2)
        return np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1.0]])

    def camera_pose(self, camera: str) -> np.ndarray:
        """T_world_cam in the OpenCV convention (MuJoCo's camera looks along -z with +y up)."""
        c = self.model.cam(camera).id
        T_mj = geo.make_T(self.data.cam_xmat[c].reshape(3, 3), self.data.cam_xpos[c])
        return T_mj @ np.diag([1.0, -1.0, -1.0, 1.0])

    def render_rgb(self, camera: str = "front", size: tuple[int, int] | None = None) -> np.ndarray:
        """Colour image only (one render pass): for videos."""
        r = self.renderer(*(size or self.camera_size))
        r.update_scene(self.data, camera)
        return r.render().copy()

    def render_camera(self, camera: str, size: tuple[int, int] | None = None,
                      segmentation: bool = True) -> CameraFrame:
        """RGB, metric depth and (unless ``segmentation=False``) the object mask of one camera."""
        h, w = size or self.camera_size
        rgb, depth, geom_ids = render_passes(self.renderer(h, w), self.model, self.data, camera, segmentation)
        seg = np.zeros((h, w), np.int32)
        if segmentation:
            for i, geoms in enumerate(self._object_geoms):
                seg[np.isin(geom_ids, geoms)] = i + 1
        return CameraFrame(rgb, depth, seg, self.camera_intrinsics(camera, h, w), self.camera_pose(camera))

    def camera_frames(self, size: tuple[int, int] | None = None) -> dict[str, CameraFrame]:
        return {cam: self.render_camera(cam, size) for cam in self.cameras}

    def point_clouds(self, camera: str = "front", frame: CameraFrame | None = None) -> dict[str, np.ndarray]:
        """World-frame (N, 3) points of each task object seen by ``camera``, from depth + segmentation."""
        frame = frame or self.render_camera(camera)
        pts_cam = backproject(frame.depth, frame.K)
        out = {}
        for i, name in enumerate(self.task.objects):
            mask = (frame.seg == i + 1) & (frame.depth > 0)
            out[name] = geo.transform_points(frame.T_world_cam, pts_cam[mask])
        return out


def render_passes(renderer: mujoco.Renderer, model: mujoco.MjModel, data: mujoco.MjData, camera: str,
                  segmentation: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """One camera's colour (H, W, 3), metric depth (H, W; 0 = no return, as a depth sensor reports
    the background) and, if asked, the geom id seen at each pixel (-1 = none)."""
    renderer.update_scene(data, camera)
    rgb = renderer.render().copy()
    renderer.enable_depth_rendering()
    depth = renderer.render().astype(np.float32)
    renderer.disable_depth_rendering()
    depth[depth >= 0.99 * model.stat.extent * model.vis.map.zfar] = 0.0
    geom_ids = None
    if segmentation:
        renderer.enable_segmentation_rendering()
        raw = renderer.render()
        renderer.disable_segmentation_rendering()
        # int(): comparing an array with the pybind enum itself falls back to slow Python objects
        geom_ids = np.where(raw[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM), raw[..., 0], -1)
    return rgb, depth, geom_ids


def ensure_offscreen_size(model: mujoco.MjModel, height: int, width: int) -> None:
    """Grow the model's offscreen framebuffer so that a renderer of this size fits."""
    model.vis.global_.offwidth = max(model.vis.global_.offwidth, width)
    model.vis.global_.offheight = max(model.vis.global_.offheight, height)


def backproject(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(H, W, 3) camera-frame points of a metric depth image (OpenCV pinhole)."""
    h, w = depth.shape
    u, v = np.meshgrid(np.arange(w), np.arange(h))
    x = (u - K[0, 2]) / K[0, 0] * depth
    y = (v - K[1, 2]) / K[1, 1] * depth
    return np.stack([x, y, depth], axis=-1)
