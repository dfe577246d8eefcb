"""The coarse executor: a trained bundle driving the robot, one coarse action every ``COARSE_DT``.

At the start of an episode the robot looks with its own cameras (front and side): the segmented
objects' depth becomes world points, clustered on the fitted table plane as extraction does, and
each demo object is found among the clusters by upright registration of its demo cloud.  No
privileged simulator state is read.  Then, every coarse step, the policy sees the current phase's
reference object (its observed cloud in its frame) and the robot state in that frame, and predicts
``horizon`` actions, of which ``n_action_steps`` are executed -- fewer when the gripper command changes,
since the phase and with it the reference frame change then.  Each action becomes an end-effector
target (the current pose moved by v dt, w dt in the reference frame), which ``ArmGuard`` tracks at
the robot's control rate, within the safety limits.

The gripper acts at the demo's keyframes (the core paper's keyframe supervision): near the event's
pose in the reference frame (GRASP_NEAR for a close, RELEASE_NEAR for an opening), when the policy asks
for the event or has stopped closing in on it, or once it turns away after coming that near (or within
KEY_REACHED anyway), the robot goes onto that pose (to within KEY_ON; to a close, down its approach
line) and the gripper closes or opens there.  Asked farther away, the event is refused, and the rest of
the plan, which presupposes it, is dropped.  With ``keyframes=False`` (the ablation) the policy's own
gripper command decides.  A close goes where a parallel gripper can close and the arm can hold
(``_keypose``), which may not be the demo's pose; the robot then holds the object by that offset, and
until it opens the policy sees and moves the taught gripper, the robot's following.
"""

from __future__ import annotations

from collections import deque

import numpy as np
import torch

from egoshot import geometry as geo
from egoshot.control.safety import ArmGuard, Limits
from egoshot.data.proliferate import fixed_grasp, robot_grasp, state_vector
from egoshot.errors import UserError
from egoshot.perception.registration import register_upright
from egoshot.perception.segmentation import Plane, backproject, cluster_objects, fit_table
from egoshot.policies.encoders import sample_points
from egoshot.refine.fine import fine_observation
from egoshot.refine.reward import SPHERE

CAMERAS = ("front", "side")
GRIPPER_VOTE = 3  # predicted steps that decide each gripper command
# m: from a keyframe's pose, where an event may happen.  A close's is wider: the servo's way onto the
# object is short and lined up (PRE_GRASP), while a release moves what the arm carries, which the servo's
# few steps may leave short of where it goes.  On pull-drawer's development trials (seeds 52000-52019),
# the full system, the bracket weighing 0.8 to the pick-place member, came down 12.0-12.8 cm beside its
# grasp and went away again in 3 of 20 bracket trials, all three grabbed at 0.15 (for every event: 17 of 20
# done against 14).  At 0.15 for releases too, the single policy let 2 of 5 small wheels go 7-8 cm short
# of the drawer (14 of 20 over the four parts against 16); for closes only, the full system did 18 of 20
# against 16, the single policy 16 as before.
GRASP_NEAR, RELEASE_NEAR = 0.15, 0.12
KEY_REACHED = 0.01  # m: from a keyframe's pose, where an event will happen
KEY_ON = 0.003  # m: on the pose: the gripper acts (a 1 cm miss pinches a grape at the pads' edge)
# A policy that has stopped closing in on a keyframe's pose that near -- by under STALL_GAIN over
# STALL_STEPS coarse steps -- is hovering by it (pull-drawer's carry: 7-11 cm over the drawer for 14
# steps, the open request never coming): the event is due, so the arm goes onto the pose.
STALL_STEPS, STALL_GAIN = 3, 0.01
# A policy that came that near and then turns away (the gap STALL_GAIN over its least) has passed
# its nearest: the event is due there too.  pour-seasoning's full system, 10.5 cm from the container's release, was
# 13.4 cm away one coarse step later and went back over the plate, the container never let go.
SERVO_STEPS = 3  # coarse steps at most to go onto a keyframe's pose (and as many more to its pre-grasp)
PRE_GRASP = 0.05  # m: back along the approach from a close's pose, where the arm lines up first
DWELL = 1  # coarse steps still after each gripper event, for the gripper to act
# After the plan's last gripper event the executor has no event left to make, and its trial is over once
# what it let go has had SETTLE control steps (2 s) to come to rest.  On development trials (20 each,
# seeds 52000-52019: pour-seasoning's four systems, pull-drawer's and open-box's full system and classical
# control) every last subtask done after that event was done within 6 steps of it, none later; classical
# control, its container let go beside the plate, stood there for the 500 steps left to the step limit.
SETTLE = 40
# rad: the first phase's object shows the robot the side it showed the hand, turned by up to
# ProliferationConfig.facing (25 deg): its fits turned further than this are wrong ones of a near-square
# footprint (pull-drawer's cabinet: 7 of 50 scenes fitted 90 deg off, the handle 29 cm from the real one;
# 0 of 50 within 45 deg, 1 within 60), and turns the policy never saw.
FACING_WITHIN = np.radians(45)
# A close the arm's joints cannot hold is turned about the closing axis, by the least of GRASP_TURNS,
# until every joint is JOINT_MARGIN (rad) from its limits: open-box's demo pinched the lid's fin tilted
# 30 deg forward, as the person's wrist was, where the Panda's joint 6 stops it.
GRASP_TURNS = np.radians([0, -5, 5, -10, 10, -15, 15, -20, 20, -25, 25, -30, 30])
JOINT_MARGIN = 0.2


def observe_objects(env, cameras=CAMERAS) -> tuple[list[np.ndarray], Plane]:
    """World-frame clusters of what the cameras' segmentation marks as objects, on the fitted table
    (world frame too)."""
    masked, plane = [], None
    for cam in cameras:
        f = env.render_camera(cam)
        R, t = f.T_world_cam[:3, :3], f.T_world_cam[:3, 3]
        if plane is None:
            p = fit_table(backproject(f.depth, f.K, 2))
            if p is not None:
                n = R @ p.normal
                plane = Plane(n, float(p.offset - n @ t))
        pts = backproject(f.depth, f.K, 1, f.seg > 0)
        masked.append(pts @ R.T + t)
    if plane is None:
        raise UserError("the robot's cameras see no table plane: cannot locate the objects")
    return cluster_objects(np.concatenate(masked), plane), plane


def _floor(plane: Plane, points: np.ndarray) -> float:
    """The table's height (world z) under the middle of ``points``."""
    x, y = points[:, :2].mean(axis=0)
    return float(-plane.height(np.array([x, y, 0.0])) / plane.normal[2])


class CoarseExecutor:
    """A bundle behind the evaluation's policy interface: ``reset(env)``, then ``act(obs)`` each step."""

    def __init__(self, bundle, seed: int = 0, name: str | None = None, keyframes: bool = True,
                 limits: Limits = Limits(), policy=None, fine=None):
        self.bundle, self.keyframes, self.limits, self.fine = bundle, keyframes, limits, fine
        self.policy = policy or bundle.policy  # or an Ensemble, predicting as one policy
        self.name = name or f"egoshot-{bundle.policy.config.encoder}"
        self.seed = seed

    # -- perception ----------------------------------------------------------------------------
    def _locate(self, env) -> None:
        clusters, plane = observe_objects(env)
        if not clusters:
            raise UserError("the robot's cameras see no object on the table")
        self.T_world, self.clouds = {}, {}
        base = np.zeros(3)
        floors = [_floor(plane, c) for c in clusters]
        free = list(range(len(clusters)))
        for name in self.bundle.references_by_size():
            model = self.bundle.clouds[name]
            # Proliferation placed the first phase's object showing the robot the side the hand came from.
            within = FACING_WITHIN if name == self.bundle.references[0] else None
            best = max(((register_upright(model, clusters[c], self.bundle.facing.get(name), base, within, floors[c]), c)
                        for c in free if _similar_size(model, clusters[c])), key=lambda rc: rc[0].score, default=None)
            if best is None:
                best = max(((register_upright(model, clusters[c], floor=floors[c]), c) for c in free),
                           key=lambda rc: rc[0].score)
            reg, c = best
            if len(free) > 1:
                free.remove(c)
            self.T_world[name] = reg.T_world_obj
            local = geo.transform_points(np.linalg.inv(reg.T_world_obj), clusters[c])
            self.clouds[name] = torch.from_numpy(sample_points(local, self.policy.config.n_points))

    # -- policy interface ----------------------------------------------------------------------
    def reset(self, env) -> None:
        self.env = env
        self.ticks_per_step = max(1, int(round(self.bundle.coarse_dt / env.control_dt)))
        self._locate(env)
        # Each trial its own noise, the same whichever trials ran before it (an evaluation in parts gives
        # what one in one go does): from the env's episode seed, else from a count of episodes.
        self.episodes = getattr(self, "episodes", -1) + 1
        trial = self.episodes if env.episode_seed is None else env.episode_seed
        self.generator = torch.Generator().manual_seed(self.seed + trial)
        self._first_phase()
        self.target = self.commanded = env.ee_T()
        self.coarse_direction = np.zeros(3)  # this coarse step's move (world), for the fine reward
        self.guard = ArmGuard(env.control_dt, self.limits)

    def _first_phase(self) -> None:
        """The plan at an episode's start: the first phase, the gripper open, nothing planned yet."""
        self.tick, self._planned, self.last_event = 0, -1, 0  # control steps this episode
        self.phase, self.closed = 0, False
        self.queue: deque = deque()
        self.history: deque = deque(maxlen=self.policy.config.n_obs_steps)
        self.servo = 0  # coarse steps spent going onto a keyframe's pose
        self.pre_steps = 0  # of them, lining up over it first (``_servo_target``)
        self.gaps: list[float] = []  # this phase's distance to its keyframe's pose, per coarse step
        self.still = 0  # coarse steps left to stay still while the gripper acts
        self.nan_plans = 0  # predictions refused for NaN
        self.keyposes: dict[int, np.ndarray] = {}  # phase -> its event's pose (reference frame), as it is used
        self.grasps: dict[int, np.ndarray] = {}  # phase of a close -> the robot's grasp in the taught one's frame
        self.grasp = np.eye(4)  # while holding, that of the close made (identity while open)

    @property
    def reference(self) -> str:
        return self.bundle.references[min(self.phase, len(self.bundle.references) - 1)]

    def _taught_pose(self) -> np.ndarray:
        """The taught gripper's pose in the reference frame: the robot's, less the grasp it holds by."""
        return np.linalg.inv(self.T_world[self.reference]) @ self.env.ee_T() @ np.linalg.inv(self.grasp)

    def _observe(self) -> tuple[torch.Tensor, np.ndarray]:
        state = state_vector(self._taught_pose(), self.closed, self.phase / max(1, self.bundle.n_events))
        return self.clouds[self.reference], state

    def _plan(self) -> None:
        while len(self.history) < self.history.maxlen:  # at the start: the first observation, repeated
            self.history.appendleft(self.history[0])
        points = torch.stack([c for c, _ in self.history])[None]
        states = torch.stack([s for _, s in self.history])[None]
        actions = self.policy.predict_action(points, states, generator=self.generator)[0].numpy()
        if not np.all(np.isfinite(actions)):  # NaN guard: stay where the arm is, and plan again next step
            self.nan_plans += 1
            still = np.zeros(7)
            still[6] = float(self.closed)
            self.queue.append(still)
            return
        # The gripper command is a binary decision sampled as a real number: a change counts from a
        # predicted step that has it, when most of the GRIPPER_VOTE steps from there agree, so one
        # stray sample does not close the hand mid-air.
        g = actions[:, 6] > 0.5
        command, votes = self.closed, []
        for k in range(len(g)):
            if g[k] != command and np.mean(g[k:k + GRIPPER_VOTE] != command) > 0.5:
                command = g[k]
            votes.append(float(command))
        actions[:, 6] = votes
        self.queue.extend(actions[:self.policy.config.n_action_steps])

    def _next_target(self) -> None:
        cloud, state = self._observe()
        self.history.append((cloud, torch.from_numpy(state).float()))
        T_ref = self.T_world[self.reference]
        if self.still:  # the gripper is acting: stay on the event's pose
            self.still -= 1
            return
        if not self.queue:
            self._plan()
        if self.keyframes and self._at_keyframe(T_ref):
            return
        a = self.queue.popleft()
        moved = geo.integrate_twist(self._taught_pose(), a[:3], a[3:6], self.bundle.coarse_dt)
        self.target = T_ref @ moved @ self.grasp
        if bool(a[6] > 0.5) != self.closed:
            if not self.keyframes:
                self._event(not self.closed)
            else:  # refused, too far from the event's pose: the rest of the plan presupposes it, so plan afresh
                self.queue.clear()

    def _at_keyframe(self, T_ref: np.ndarray) -> bool:
        """Keyframe supervision: near the demo's gripper event pose (in the reference object's frame),
        once the policy also asks for the event or the pose is reached, go to the pose exactly and
        act the gripper there.  True while this takes the coarse step."""
        if self.phase >= self.bundle.n_events:
            return False
        key = T_ref @ self._keypose()
        gap = np.linalg.norm(key[:3, 3] - self.env.ee_T()[:3, 3])
        if self.servo:  # going onto the pose: once there (or after SERVO_STEPS), act the gripper, still
            self.target = self._servo_target(key)
            if self.target is key:  # lining up over it does not count
                self.servo += 1
            if gap < KEY_ON or self.servo > SERVO_STEPS:
                self.servo = 0
                self._event(not self.closed)
            return True
        asks = bool(self.queue) and bool(self.queue[0][6] > 0.5) != self.closed
        self.gaps.append(gap)
        stalled = len(self.gaps) > STALL_STEPS and self.gaps[-1 - STALL_STEPS] - gap < STALL_GAIN
        nearest = min(self.gaps)
        near = RELEASE_NEAR if self.closed else GRASP_NEAR
        turned_away = nearest < near and gap > nearest + STALL_GAIN
        if gap < KEY_REACHED or ((asks or stalled) and gap < near) or turned_away:
            self.servo, self.pre_steps = 1, 0
            self.target = self._servo_target(key)
            return True
        return False

    def _servo_target(self, key: np.ndarray) -> np.ndarray:
        """Where the arm goes on its way onto a keyframe's pose: the pose itself, except on the way to
        a close from off its approach line (the gripper's z through it), where it goes first to
        PRE_GRASP back along that line: open fingers coming in from the side, low, sweep the object
        away (pull-drawer's wheels); from above they come down around it.  From nearer than that along
        the line, its first step backs out to that depth where it is: fingertips 4 cm over the table
        moving across to the pre-grasp pose knocked open-box's part over.  (Once only: a target kept
        where the arm is follows it wherever it drifts.)"""
        offset = self.env.ee_T()[:3, 3] - key[:3, 3]
        depth = offset @ key[:3, 2]  # along the approach: -PRE_GRASP at the pre-grasp pose
        lateral = np.linalg.norm(offset - depth * key[:3, 2])
        if self.closed or lateral < KEY_REACHED or self.pre_steps >= SERVO_STEPS:
            return key
        self.pre_steps += 1
        pre = key.copy()
        pre[:3, 3] -= PRE_GRASP * key[:3, 2]
        if self.pre_steps == 1 and depth > KEY_REACHED - PRE_GRASP:
            pre[:3, 3] += offset - depth * key[:3, 2]
        return pre

    def _keypose(self) -> np.ndarray:
        """The event's pose in the reference frame; a close where a parallel gripper closes, on the
        observed cloud: on a portable object ``robot_grasp``'s, as proliferation trained it, on a fixed
        one ``fixed_grasp``'s (near it the servo goes there, so the policy need not learn it),
        either turned where the arm could not hold it (``_holdable``); an opening where the grasp made
        takes the taught gripper's pose."""
        if self.phase not in self.keyposes:
            key = self.bundle.keyposes[self.phase].copy()
            if self.closed:
                key = key @ self.grasp
            else:
                cloud = self.clouds[self.reference].numpy()
                taught = robot_grasp(key, cloud)
                key = self._holdable(fixed_grasp(taught, cloud))
                self.grasps[self.phase] = np.linalg.inv(taught) @ key
            self.keyposes[self.phase] = key
        return self.keyposes[self.phase].copy()

    def _holdable(self, key: np.ndarray) -> np.ndarray:
        """A close's pose turned about its closing axis (the gripper's y, through the fingertips), the
        jaws still on the same line, by the least turn that leaves the arm's joints JOINT_MARGIN from
        their limits there (or the most margin, where none does); a robot without an arm takes any."""
        ik = getattr(self.env.controller, "ik", None)
        if ik is None:
            return key
        T_ref = self.T_world[self.reference]
        q = self.env.controller.joint_positions(self.env.data)
        best, best_margin = key, -np.inf
        for turn in GRASP_TURNS:
            turned = key.copy()
            turned[:3, :3] = key[:3, :3] @ geo.axis_angle_to_matrix([0.0, turn, 0.0])
            result = ik.solve(T_ref @ turned, q)
            margin = ik.limit_margin(result.q) if result.success else -np.inf
            if margin >= JOINT_MARGIN:
                return turned
            if margin > best_margin:
                best, best_margin = turned, margin
        return best

    def _event(self, closed: bool) -> None:
        """The gripper acts: the next phase, with its own reference frame, so plan afresh.  A close on
        another pose than the taught one (``_keypose``) holds the object otherwise, by ``self.grasp``;
        while it does, the policy sees and moves the taught gripper, and the robot's follows it by that
        offset, so what it holds moves as the demo's did."""
        self.grasp = self.grasps.get(self.phase, np.eye(4)) if closed else np.eye(4)
        self.closed, self.phase, self.last_event = closed, self.phase + 1, self.tick
        self.queue.clear()
        self.gaps = []
        self.still = DWELL

    @property
    def done(self) -> bool:
        """The plan is over: its last gripper event made, SETTLE control steps ago (evaluation ends the
        trial there)."""
        return self.phase >= self.bundle.n_events and self.tick - self.last_event >= SETTLE

    # -- the fine schedule -------------------------------------------------------------------------
    def p_target(self) -> np.ndarray:
        """The fine controller's target (world): the next event's keypose where the fine action can reach
        it -- within its sphere around the coarse target -- and the coarse target elsewhere (after the
        last event too).  A keypose farther off is the plan's to reach, along its own path: pulled
        straight toward the next keypose from anywhere, classical fine control got pull-drawer's
        fingers away from the drawer in 1 of the 9 trials that pulled it (0.00 success, 10 trials)."""
        key = self._key_in_reach()
        return self.target[:3, 3].copy() if key is None else key

    def _key_in_reach(self) -> np.ndarray | None:
        """The next event's keypose (world position) if it lies within the fine action's sphere around the
        coarse target, else None."""
        if self.phase >= self.bundle.n_events:
            return None
        key = (self.T_world[self.reference] @ self._keypose())[:3, 3]
        return key if np.linalg.norm(key - self.target[:3, 3]) <= SPHERE else None

    def fine_observation(self) -> np.ndarray:
        return fine_observation(self.T_world[self.reference][:3, :3], self.env.ee_T()[:3, 3], self.target[:3, 3],
                                self.p_target(), self.closed, self.phase / max(1, self.bundle.n_events),
                                (self.tick % self.ticks_per_step) / self.ticks_per_step)

    def begin_step(self) -> None:
        """This control step's coarse part: every ``ticks_per_step`` steps the coarse step plans a target
        (once per step, however often it is called: ``FineEnv`` asks before ``act`` does)."""
        if self.tick % self.ticks_per_step == 0 and self._planned != self.tick:
            self._planned = self.tick
            self._next_target()
            self.coarse_direction = self.target[:3, 3] - self.env.ee_T()[:3, 3]

    def fine_applies(self) -> bool:
        """Whether this control step's fine offset moves the coarse target (after ``begin_step``): where
        the fine controller has a target of its own (the next keypose within its sphere: ``p_target``),
        except while the gripper acts on a keyframe's pose, which is exact."""
        return not (self.servo or self.still) and self._key_in_reach() is not None

    def act(self, obs: dict, offset: np.ndarray | None = None) -> np.ndarray:
        """The arm's action this control step: the coarse target (``begin_step``), moved where
        ``fine_applies`` by the fine controller's offset (or ``offset``, in the reference frame, inside
        the sphere)."""
        self.begin_step()
        target = self.target
        if self.fine_applies():
            if offset is None and self.fine is not None:  # asked only where its offset is applied
                offset = self.fine.offset(self.fine_observation())
            if offset is not None:
                target = self.target.copy()
                target[:3, 3] += self.T_world[self.reference][:3, :3] @ offset
        self.tick += 1
        self.commanded = target  # where this control step sends the arm: the fine reward's p_t
        return self.guard.command(self.env.ee_T(), target, float(self.closed))


def _similar_size(model: np.ndarray, observed: np.ndarray, ratio: float = 1.8) -> bool:
    a, b = np.ptp(model[:, :2], axis=0).max(), np.ptp(observed[:, :2], axis=0).max()
    return 1 / ratio < b / max(a, 1e-6) < ratio
