"""The robot: a Franka Emika Panda arm built from its public kinematics, or a free-floating gripper.

Both share one control interface: an end-effector twist target (world frame) plus a gripper
command, integrated into a pose target every control step.  The Panda tracks that target with
damped-least-squares differential IK on joint position servos; the floating gripper follows it
through a soft weld to a mocap body.

The end-effector (``ee``) frame is the tool centre point between the fingertips: +z is the approach
direction (out of the palm), +y the direction the fingers open along, +x = y cross z.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from egoshot import geometry as geo

# Franka's published kinematics (Craig's modified DH: T_{i-1,i} = RotX(alpha) TransX(a) RotZ(q) TransZ(d)).
PANDA_DH = (  # (a, d, alpha) for joints 1..7
    (0.0, 0.333, 0.0),
    (0.0, 0.0, -np.pi / 2),
    (0.0, 0.316, np.pi / 2),
    (0.0825, 0.0, np.pi / 2),
    (-0.0825, 0.384, -np.pi / 2),
    (0.0, 0.0, np.pi / 2),
    (0.088, 0.0, np.pi / 2),
)
PANDA_FLANGE_D = 0.107
PANDA_Q_MIN = np.array([-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973])
PANDA_Q_MAX = np.array([2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973])
PANDA_QDOT_MAX = np.array([2.175, 2.175, 2.175, 2.175, 2.61, 2.61, 2.61])
PANDA_TORQUE_MAX = np.array([87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0])
PANDA_LINK_MASS = (4.97, 0.65, 3.23, 3.59, 1.23, 1.67, 0.74)  # franka_description inertial values
# A comfortable posture with the hand pointing down over the table; the IK null space pulls toward it.
PANDA_Q_HOME = np.array([0.0, -0.4, 0.0, -2.4, 0.0, 2.0, np.pi / 4])
# m per rad: how the IK weighs a rotation error against a position error, where it cannot cancel both
# (a joint at its limit): the fingers stay on what they hold, turned a little off, rather than
# turned right and centimetres away.  Where both can be met it barely matters.
ROTATION_WEIGHT = 0.2

HAND_TCP_OFFSET = 0.1034  # flange to fingertip centre, Franka Hand
FINGER_MAX = 0.04  # each finger travels 4 cm: an 8 cm maximum opening
FINGER_BASE_Z = 0.0584

# Collision groups: the arm touches objects and the table, not itself.
ROBOT_CONTYPE, ROBOT_CONAFFINITY = 2, 1
ROBOT_COLOR = (0.92, 0.92, 0.94, 1.0)
JOINT_COLOR = (0.25, 0.25, 0.28, 1.0)


def _position_servo(act: mujoco.MjsActuator, kp: float, kv: float) -> None:
    """Make ``act`` a PD position servo: force = kp (ctrl - q) - kv qdot."""
    act.gaintype = mujoco.mjtGain.mjGAIN_FIXED
    act.biastype = mujoco.mjtBias.mjBIAS_AFFINE
    gain = [0.0] * 10
    gain[0] = kp
    bias = [0.0] * 10
    bias[1], bias[2] = -kp, -kv
    act.gainprm, act.biasprm = gain, bias
    act.ctrllimited = True


def _quat_rotx(alpha: float) -> list[float]:
    return [np.cos(alpha / 2), np.sin(alpha / 2), 0.0, 0.0]


def _add_hand(parent: mujoco.MjsBody, spec: mujoco.MjSpec, prefix: str = "") -> None:
    """Franka Hand geometry: palm, two sliding fingers with high-friction pads, TCP site, wrist camera."""
    hand = parent.add_body(name=prefix + "hand")
    hand.add_geom(type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.022, 0.095, 0.026], pos=[0, 0, 0.032],
                  rgba=ROBOT_COLOR, mass=0.6, contype=ROBOT_CONTYPE, conaffinity=ROBOT_CONAFFINITY)
    hand.add_geom(type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[0.035, 0.01, 0], pos=[0, 0, 0.0],
                  rgba=JOINT_COLOR, mass=0.1, contype=0, conaffinity=0)
    hand.add_site(name=prefix + "ee", pos=[0, 0, HAND_TCP_OFFSET], size=[0.004] * 3, rgba=[1, 0, 0, 0])
    # Wrist camera looking along the approach axis; MuJoCo cameras look down their -z.
    hand.add_camera(name=prefix + "wrist", pos=[0.06, 0.0, 0.02], quat=[0, 1, 0, 0], fovy=70.0)
    for side, sign in (("left", 1.0), ("right", -1.0)):
        finger = hand.add_body(name=f"{prefix}{side}_finger", pos=[0, 0, FINGER_BASE_Z])
        finger.add_joint(name=f"{prefix}{side}_finger_joint", type=mujoco.mjtJoint.mjJNT_SLIDE,
                         axis=[0, sign, 0], range=[0, FINGER_MAX], damping=5.0, armature=0.05)
        finger.add_geom(name=f"{prefix}{side}_pad", type=mujoco.mjtGeom.mjGEOM_BOX,
                        size=[0.01, 0.006, 0.0225], pos=[0, sign * 0.006, 0.0225], rgba=JOINT_COLOR,
                        mass=0.02, friction=[1.5, 0.02, 0.0002], condim=4, priority=1,
                        solref=[0.01, 1.0], solimp=[0.95, 0.99, 0.001, 0.5, 2.0],
                        contype=ROBOT_CONTYPE, conaffinity=ROBOT_CONAFFINITY)
    spec.add_equality(type=mujoco.mjtEq.mjEQ_JOINT, objtype=mujoco.mjtObj.mjOBJ_JOINT,
                      name1=f"{prefix}left_finger_joint",
                      name2=f"{prefix}right_finger_joint", solref=[0.005, 1.0],
                      data=[0, 1, 0, 0, 0, 0, 0, 0, 0, 0, 0])  # polynomial q1 = q2
    tendon = spec.add_tendon(name=prefix + "finger_split")
    tendon.wrap_joint(f"{prefix}left_finger_joint", 0.5)
    tendon.wrap_joint(f"{prefix}right_finger_joint", 0.5)
    # Closing on an object leaves ~w/2 of tendon error: kp 2500 saturates at 100 N (about 50 N per finger).
    act = spec.add_actuator(name=prefix + "gripper", target=prefix + "finger_split",
                            trntype=mujoco.mjtTrn.mjTRN_TENDON, ctrlrange=[0, FINGER_MAX],
                            forcerange=[-100, 100], forcelimited=True)
    _position_servo(act, kp=2500.0, kv=60.0)


def add_panda(spec: mujoco.MjSpec, base_pos=(0.0, 0.0, 0.0)) -> None:
    """Add a Panda with its hand to ``spec``: bodies link1..link7, joints joint1..joint7."""
    base = spec.worldbody.add_body(name="link0", pos=list(base_pos))
    base.add_geom(type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[0.08, 0.07, 0], pos=[0, 0, 0.07], rgba=ROBOT_COLOR,
                  contype=0, conaffinity=0)
    base.add_geom(type=mujoco.mjtGeom.mjGEOM_CAPSULE, fromto=[0, 0, 0.1, 0, 0, 0.25], size=[0.06, 0, 0],
                  rgba=ROBOT_COLOR, contype=0, conaffinity=0)
    parent = base
    offsets = [(a, -d * np.sin(al), d * np.cos(al), al) for a, d, al in PANDA_DH]
    for i, (x, y, z, alpha) in enumerate(offsets, start=1):
        link = parent.add_body(name=f"link{i}", pos=[x, y, z], quat=_quat_rotx(alpha))
        link.gravcomp = 1.0
        link.add_joint(name=f"joint{i}", type=mujoco.mjtJoint.mjJNT_HINGE, axis=[0, 0, 1],
                       range=[PANDA_Q_MIN[i - 1], PANDA_Q_MAX[i - 1]], armature=0.1, damping=1.0)
        collide = i >= 4  # the shoulder never reaches the workspace; skipping it keeps contacts cheap
        ct, ca = (ROBOT_CONTYPE, ROBOT_CONAFFINITY) if collide else (0, 0)
        radius = 0.06 if i <= 4 else 0.045
        # The segment to the next joint (or the flange) belongs to this link; the link's mass is
        # shared between it and the joint housing.
        nxt = offsets[i] if i < 7 else (0.0, 0.0, PANDA_FLANGE_D, 0.0)
        has_segment = np.linalg.norm(nxt[:3]) > 1e-6
        mass = PANDA_LINK_MASS[i - 1]
        link.add_geom(type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[radius + 0.003, 0.055, 0], rgba=JOINT_COLOR,
                      mass=0.3 * mass if has_segment else mass, contype=ct, conaffinity=ca)
        if has_segment:
            link.add_geom(type=mujoco.mjtGeom.mjGEOM_CAPSULE, fromto=[0, 0, 0, *nxt[:3]], size=[radius, 0, 0],
                          rgba=ROBOT_COLOR, mass=0.7 * mass, contype=ct, conaffinity=ca)
        act = spec.add_actuator(name=f"actuator{i}", target=f"joint{i}", trntype=mujoco.mjtTrn.mjTRN_JOINT,
                                ctrlrange=[PANDA_Q_MIN[i - 1], PANDA_Q_MAX[i - 1]],
                                forcerange=[-PANDA_TORQUE_MAX[i - 1], PANDA_TORQUE_MAX[i - 1]],
                                forcelimited=True)
        kp = 4500.0 if i <= 4 else 2000.0
        _position_servo(act, kp=kp, kv=0.1 * kp)
        parent = link
    flange = parent.add_body(name="flange", pos=[0, 0, PANDA_FLANGE_D], quat=[np.cos(-np.pi / 8), 0, 0,
                                                                                np.sin(-np.pi / 8)])
    flange.gravcomp = 1.0
    _add_hand(flange, spec)
    for b in ("hand", "left_finger", "right_finger"):
        spec.body(b).gravcomp = 1.0


def add_floating_gripper(spec: mujoco.MjSpec, pos=(0.4, 0.0, 0.4)) -> None:
    """A Franka Hand on a free joint, welded softly to the mocap body ``gripper_target``."""
    R0 = np.diag([1.0, -1.0, -1.0])  # pointing down
    q0 = geo.matrix_to_quat(R0).tolist()
    spec.worldbody.add_body(name="gripper_target", mocap=True, pos=list(pos), quat=q0)
    base = spec.worldbody.add_body(name="gripper_base", pos=list(pos), quat=q0)
    base.add_freejoint(name="gripper_free")
    base.gravcomp = 1.0
    _add_hand(base, spec)
    for b in ("hand", "left_finger", "right_finger"):
        spec.body(b).gravcomp = 1.0
    # Weld data: anchor (3), relative pose (pos 3, quat 4), torque scale: the two frames coincide.
    spec.add_equality(type=mujoco.mjtEq.mjEQ_WELD, objtype=mujoco.mjtObj.mjOBJ_BODY, name1="gripper_base",
                      name2="gripper_target",
                      solref=[0.02, 1.0], data=[0, 0, 0, 0, 0, 0, 1, 0, 0, 0, 1.0])


@dataclass
class IKResult:
    q: np.ndarray
    pos_error: float  # metres
    rot_error: float  # radians
    success: bool
    iterations: int


class PandaIK:
    """Damped-least-squares IK for the Panda's TCP, with joint limits and a posture null-space term."""

    def __init__(self, model: mujoco.MjModel, damping: float = 0.03, posture_gain: float = 0.2):
        self.model = model
        self.data = mujoco.MjData(model)  # scratch copy: solving never disturbs the simulation
        self.site = model.site("ee").id
        joints = [model.joint(f"joint{i}") for i in range(1, 8)]
        self.qadr = np.array([j.qposadr[0] for j in joints])
        self.dofadr = np.array([j.dofadr[0] for j in joints])
        self.damping = damping
        self.posture_gain = posture_gain
        self.q_min = PANDA_Q_MIN + 0.01
        self.q_max = PANDA_Q_MAX - 0.01

    def fk(self, q: np.ndarray) -> np.ndarray:
        """T_world_ee for joint angles q (other joints as in the scratch data)."""
        self.data.qpos[self.qadr] = q
        mujoco.mj_kinematics(self.model, self.data)
        return self._site_T()

    def _site_T(self) -> np.ndarray:
        return geo.make_T(self.data.site_xmat[self.site].reshape(3, 3), self.data.site_xpos[self.site])

    def step(self, q: np.ndarray, T_target: np.ndarray, max_dq: float = 0.2) -> tuple[np.ndarray, np.ndarray]:
        """One DLS iteration from q toward T_target; returns (q_new, 6-vector error before the step)."""
        T = self.fk(q)
        err = np.concatenate([T_target[:3, 3] - T[:3, 3],
                              geo.matrix_to_axis_angle(T_target[:3, :3] @ T[:3, :3].T)])
        mujoco.mj_comPos(self.model, self.data)
        jp = np.zeros((3, self.model.nv))
        jr = np.zeros((3, self.model.nv))
        mujoco.mj_jacSite(self.model, self.data, jp, jr, self.site)
        weight = np.r_[np.ones(3), np.full(3, ROTATION_WEIGHT)]
        J, werr = np.vstack([jp, jr])[:, self.dofadr] * weight[:, None], err * weight
        posture = self.posture_gain * (PANDA_Q_HOME - q)
        # A joint the step would take past its limit goes to the limit and no farther, and the others
        # solve for the rest (clipping alone left them moving as if it had gone on: open-box's wrist,
        # at its limit, took the fingers 9 cm off the lid's tab while the target stayed on it).
        dq, free = np.zeros(7), np.ones(7, bool)
        for _ in range(7):
            Jf = J[:, free]
            rest = werr - J[:, ~free] @ dq[~free]  # what the joints held at their limits leave undone
            dq[free] = Jf.T @ np.linalg.solve(Jf @ Jf.T + (self.damping ** 2) * np.eye(6), rest)
            # Exact null-space projector: a damped one would leak the posture pull into the ee pose.
            dq[free] += (np.eye(int(free.sum())) - np.linalg.pinv(Jf, rcond=1e-3) @ Jf) @ posture[free]
            over = free & ((q + dq < self.q_min) | (q + dq > self.q_max))
            if not over.any():
                break
            dq[over] = np.clip(q + dq, self.q_min, self.q_max)[over] - q[over]
            free &= ~over
        scale = np.max(np.abs(dq)) / max_dq
        if scale > 1.0:
            dq /= scale
        return np.clip(q + dq, self.q_min, self.q_max), err

    def solve(self, T_target: np.ndarray, q_init: np.ndarray | None = None, max_iter: int = 200,
              pos_tol: float = 1e-4, rot_tol: float = 1e-3) -> IKResult:
        """Iterate to convergence; ``success`` is False when the target is out of reach."""
        q = np.array(PANDA_Q_HOME if q_init is None else q_init, dtype=float)
        for it in range(1, max_iter + 1):
            q, err = self.step(q, T_target)
            if np.linalg.norm(err[:3]) < pos_tol and np.linalg.norm(err[3:]) < rot_tol:
                break
        T = self.fk(q)
        pos_err = float(np.linalg.norm(T_target[:3, 3] - T[:3, 3]))
        rot_err = geo.rotation_distance(T[:3, :3], T_target[:3, :3])
        return IKResult(q, pos_err, rot_err, pos_err < 1e-3 and rot_err < 1e-2, it)

    @staticmethod
    def limit_margin(q: np.ndarray) -> float:
        """How far (rad) the joint nearest its limit is from it."""
        return float(np.min(np.minimum(q - PANDA_Q_MIN, PANDA_Q_MAX - q)))


class ParallelJaw:
    """The Franka-Hand-like gripper: two coupled fingers on one servo; g = 1 closes them."""

    finger_bodies = ("left_finger", "right_finger")

    def __init__(self, model: mujoco.MjModel):
        self.act = model.actuator("gripper").id
        self.qadr = [model.joint(n).qposadr[0] for n in ("left_finger_joint", "right_finger_joint")]

    def width(self, data: mujoco.MjData) -> float:
        return float(data.qpos[self.qadr].sum())

    def reset(self, data: mujoco.MjData, g: float) -> None:
        data.qpos[self.qadr] = FINGER_MAX * (1.0 - g)
        self.command(data, g)

    def command(self, data: mujoco.MjData, g: float) -> None:
        data.ctrl[self.act] = FINGER_MAX * (1.0 - g)


def contact_body_ids(model: mujoco.MjModel, data: mujoco.MjData) -> tuple[np.ndarray, np.ndarray]:
    """The two bodies of every active contact (vectorised: scenes with grains have hundreds)."""
    n = data.ncon
    return model.geom_bodyid[data.contact.geom1[:n]], model.geom_bodyid[data.contact.geom2[:n]]


# Mocap body and welded base of each floating effector.
FLOATING_BASES = {"gripper": ("gripper_target", "gripper_base"), "hand": ("hand_target", "hand_root")}


class RobotController:
    """Turns (twist, gripper) commands into actuator targets for every robot kind.

    ``panda`` tracks the pose target with IK on its joint servos; ``gripper`` and ``hand`` (the
    human hand of synthetic demonstrations) follow it through a soft weld to a mocap body.
    The pose target integrates the commanded twist, is clipped to the workspace box and is never
    allowed to run more than ``max_lead`` (m) / ``max_rot_lead`` (rad) ahead of the measured hand
    pose (no wind-up against obstacles or joint limits).  ``ik_residual`` is how far the commanded
    joint angles leave the tool from the target: large when the target is out of reach.
    """

    def __init__(self, model: mujoco.MjModel, kind: str, workspace: np.ndarray, max_lead: float = 0.03,
                 max_rot_lead: float = 0.25, hand_side: str = "right"):
        self.model, self.kind = model, kind
        self.workspace = np.asarray(workspace, dtype=float)  # [[xmin, ymin, zmin], [xmax, ymax, zmax]]
        self.max_lead, self.max_rot_lead = max_lead, max_rot_lead
        self.site = model.site("ee").id
        if kind == "hand":
            from egoshot.sim.hand import HumanHandFingers

            self.effector = HumanHandFingers(model, hand_side)
        else:
            self.effector = ParallelJaw(model)
        self.finger_bodies = self.effector.finger_bodies
        if kind == "panda":
            self.ik = PandaIK(model)
            self.arm_acts = np.array([model.actuator(f"actuator{i}").id for i in range(1, 8)])
        else:
            mocap, base = FLOATING_BASES[kind]
            self.mocap = model.body(mocap).mocapid[0]
            self.free_qadr = model.joint(model.body(base).jntadr[0]).qposadr[0]
            # The ee site is rigid on the floating base: T_base_ee from the model at rest.
            scratch = mujoco.MjData(model)
            mujoco.mj_kinematics(model, scratch)
            b = model.body(base).id
            T_world_base = geo.make_T(scratch.xmat[b].reshape(3, 3), scratch.xpos[b])
            T_world_ee = geo.make_T(scratch.site_xmat[self.site].reshape(3, 3), scratch.site_xpos[self.site])
            self.T_ee_base = geo.invert(T_world_ee) @ T_world_base
        self.target = np.eye(4)
        self.q_cmd = np.zeros(7)
        self.ik_residual = 0.0

    # -- state -----------------------------------------------------------------------------
    def ee_T(self, data: mujoco.MjData) -> np.ndarray:
        return geo.make_T(data.site_xmat[self.site].reshape(3, 3), data.site_xpos[self.site])

    def gripper_width(self, data: mujoco.MjData) -> float:
        return self.effector.width(data)

    def joint_positions(self, data: mujoco.MjData) -> np.ndarray:
        return data.qpos[self.ik.qadr].copy() if self.kind == "panda" else np.zeros(7)

    # -- commands ----------------------------------------------------------------------------
    def reset(self, data: mujoco.MjData, T_world_ee: np.ndarray, gripper: float = 0.0) -> None:
        """Place the robot at an ee pose (arm: by IK from home) and hold it there."""
        if self.kind == "panda":
            res = self.ik.solve(T_world_ee)
            if not res.success:
                raise ValueError(f"initial ee pose out of reach (error {res.pos_error:.3f} m)")
            data.qpos[self.ik.qadr] = res.q
            data.ctrl[self.arm_acts] = res.q
            self.q_cmd = res.q.copy()
        else:
            T_base = T_world_ee @ self.T_ee_base
            data.qpos[self.free_qadr:self.free_qadr + 7] = geo.T_to_pose(T_base)
            self._set_mocap(data, T_world_ee)
        self.effector.reset(data, gripper)
        self.target = np.array(T_world_ee, dtype=float)
        self.ik_residual = 0.0

    def _set_mocap(self, data: mujoco.MjData, T_world_ee: np.ndarray) -> None:
        T_base = T_world_ee @ self.T_ee_base
        data.mocap_pos[self.mocap] = T_base[:3, 3]
        data.mocap_quat[self.mocap] = geo.matrix_to_quat(T_base[:3, :3])

    def command(self, data: mujoco.MjData, v: np.ndarray, w: np.ndarray, gripper: float, dt: float) -> None:
        """Advance the pose target by the twist (v, w) over dt and set actuator targets."""
        target = geo.integrate_twist(self.target, v, w, dt)
        target[:3, 3] = np.clip(target[:3, 3], self.workspace[0], self.workspace[1])
        # No wind-up: the target stays within a short lead of where the hand really is, whether
        # a contact blocks it or the arm cannot get there.
        actual = self.ee_T(data)
        lead = target[:3, 3] - actual[:3, 3]
        dist = np.linalg.norm(lead)
        if dist > self.max_lead:
            target[:3, 3] = actual[:3, 3] + lead * (self.max_lead / dist)
        rot_lead = geo.matrix_to_axis_angle(target[:3, :3] @ actual[:3, :3].T)
        angle = np.linalg.norm(rot_lead)
        if angle > self.max_rot_lead:
            target[:3, :3] = geo.axis_angle_to_matrix(rot_lead * (self.max_rot_lead / angle)) @ actual[:3, :3]
        if self.kind == "panda":
            q = self.q_cmd
            for _ in range(3):
                q, _ = self.ik.step(q, target, max_dq=0.1)
            # Joint speed limits: the servo target may not move faster than the real joints can.
            q = self.q_cmd + np.clip(q - self.q_cmd, -PANDA_QDOT_MAX * dt, PANDA_QDOT_MAX * dt)
            self.ik_residual = float(np.linalg.norm(target[:3, 3] - self.ik.fk(q)[:3, 3]))
            self.q_cmd = q
            data.ctrl[self.arm_acts] = q
        else:
            self._set_mocap(data, target)
        self.target = target
        self.effector.command(data, float(np.clip(gripper, 0.0, 1.0)))
