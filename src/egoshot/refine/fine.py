"""The SAC fine controller (the core paper's section 4.3): every control step (10 per coarse step) it
moves the coarse target by an offset inside a 5 cm sphere, toward the target keypose.

**p_target**, which the paper leaves open, is the demo's next gripper-event pose (the keypose the
coarse executor would go onto), mapped into the world through the current reference object's observed
pose, where the sphere reaches it (within SPHERE of the coarse target); elsewhere, and after the
last event, it is the coarse target itself (``CoarseExecutor.p_target``), the best offset there is
none, and the executor applies none: a learnt policy's offsets there are noise (open-box, 40 trials
on one bundle: 28 successes with them, 31 without them, 32 with no fine control at all; the lid's fin
pulled out of the pads mid-arc).  The fine controller sees, in the reference object's
frame: the target keypose and the coarse target relative to the end effector, the gripper command,
the task's progress and how far into the coarse step it is.  Its action, in [-1, 1]^3, becomes an
offset in the sphere (``into_sphere``), in the reference frame, added to the coarse target
(the parallelogram rule); the executor does the composing.

It is trained with stable-baselines3's SAC in the robot world, on the task at hand with object
poses drawn by the task, the coarse executor giving the coarse targets (``FineEnv``).
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import gymnasium as gym
import numpy as np

from egoshot.errors import UserError
from egoshot.io import atomic_folder
from egoshot.refine.reward import SPHERE, RewardConfig, fine_reward, into_sphere

OBS_DIM = 9
MODEL_FILE, CONFIG_FILE = "sac.zip", "fine.json"


def fine_observation(R_ref: np.ndarray, p_ee: np.ndarray, p_coarse: np.ndarray, p_target: np.ndarray,
                     closed: bool, progress: float, step_fraction: float) -> np.ndarray:
    """What the fine policy sees (float32, OBS_DIM): world offsets turned into the reference frame, in
    units of the sphere's radius (an MLP's inputs of order one, not a few hundredths)."""
    to_ref = R_ref.T / SPHERE
    return np.concatenate([to_ref @ (p_target - p_ee), to_ref @ (p_coarse - p_ee),
                           [float(closed), progress, step_fraction]]).astype(np.float32)


@dataclass(frozen=True)
class FineConfig:
    steps: int = 20_000  # control steps of SAC training (FineEnv's control_steps)
    learning_starts: int = 100  # of its own steps (a few per episode: FineEnv)
    batch_size: int = 128
    buffer_size: int = 50_000
    learning_rate: float = 1e-3
    gamma: float = 0.95  # a short horizon: the target is the next keypose, seconds away
    net_arch: tuple[int, ...] = (64, 64)
    train_seed: int = 10_000  # the task seeds SAC trains on start here: far from evaluation's
    seed: int = 0
    reward: RewardConfig = RewardConfig()
    observation_units: str = "sphere"  # offsets in sphere radii (in metres before: a policy for the other units)


class FineEnv(gym.Env):
    """The robot world seen by the fine policy: ``task_env`` (a TaskEnv) driven by ``executor`` (a
    CoarseExecutor), whose coarse target each action offsets.  The policy is asked only at the control
    steps where its offset is applied (``CoarseExecutor.fine_applies``: the next keypose within the
    sphere, 1.3 % of pour-seasoning's steps); the steps in between run on the coarse target alone, as
    in evaluation, so every transition SAC learns from is one its action made.  ``control_steps``
    counts all of them, ``fine_steps`` its own; after ``budget`` control steps the episode in progress
    ends (a coarse policy that never nears a keypose would otherwise keep ``reset`` searching)."""

    metadata = {"render_modes": []}

    def __init__(self, task_env, executor, reward: RewardConfig = RewardConfig(), budget: int | None = None):
        self.env, self.executor, self.reward, self.budget = task_env, executor, reward, budget
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (OBS_DIM,), np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (3,), np.float32)
        self.control_steps = self.fine_steps = 0

    @property
    def spent(self) -> bool:
        return self.budget is not None and self.control_steps >= self.budget

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        while True:
            self.task_obs, info = self.env.reset(seed=seed, options=options)
            seed = None  # another try goes on from the env's generator
            self.executor.reset(self.env)
            if self._coarse_until_fine() is None or self.spent:
                return self.executor.fine_observation(), info

    def _coarse_until_fine(self) -> tuple | None:
        """Control steps on the coarse target alone up to the next one the fine policy acts in; the
        episode's end (terminated, truncated, info) if it, the budget's or the last event comes first,
        else None: after the last event there is no keypose left to offset toward, so the rest of the
        episode has no step for the fine policy."""
        info = {}
        while True:
            self.executor.begin_step()
            if self.executor.fine_applies():
                return None
            if self.executor.phase >= self.executor.bundle.n_events or self.spent:
                return False, True, info
            self.task_obs, _, terminated, truncated, info = self.env.step(self.executor.act(self.task_obs))
            self.control_steps += 1
            if terminated or truncated:
                return terminated, truncated, info

    def step(self, action):
        if self.spent:  # the budget ran out in ``reset``: nothing left to do
            return self.executor.fine_observation(), 0.0, False, True, {}
        p0 = self.env.ee_T()[:3, 3].copy()
        arm = self.executor.act(self.task_obs, offset=into_sphere(action))
        p_next, coarse = self.executor.commanded[:3, 3].copy(), self.executor.coarse_direction.copy()
        self.task_obs, _, terminated, truncated, info = self.env.step(arm)
        self.control_steps += 1
        self.fine_steps += 1
        r = fine_reward(p_next, self.executor.p_target(), p_next - p0, coarse, self.reward)
        end = None if terminated or truncated else self._coarse_until_fine()
        if end is not None:
            terminated, truncated, info = end
        return self.executor.fine_observation(), r, terminated, truncated, info


class FineController:
    """A trained fine policy: ``offset(observation)`` -> an offset (3,) inside the sphere of ``radius``
    (the 5 cm action space; a wider one only for the ablation without it), in the reference frame."""

    def __init__(self, model, config: FineConfig, radius: float = SPHERE, trained: dict | None = None):
        self.model, self.config, self.radius = model, config, radius
        self.trained = trained or {}  # what its training saw: control steps, its own steps, gradient updates

    def offset(self, observation: np.ndarray) -> np.ndarray:
        action, _ = self.model.predict(observation, deterministic=True)
        return into_sphere(action, self.radius)

    def save(self, path: str | Path, overwrite: bool = False) -> None:
        with atomic_folder(path, force=overwrite) as tmp:
            self.model.save(tmp / MODEL_FILE)
            (tmp / CONFIG_FILE).write_text(json.dumps({**asdict(self.config), "trained": self.trained}, indent=2))

    @classmethod
    def load(cls, path: str | Path) -> FineController:
        from stable_baselines3 import SAC

        path = Path(path)
        try:
            doc = json.loads((path / CONFIG_FILE).read_text())
            units = doc.setdefault("observation_units", "metres")  # saved before the field
            trained = doc.pop("trained", {})
            config = FineConfig(**{**doc, "net_arch": tuple(doc["net_arch"]), "reward": RewardConfig(**doc["reward"])})
            model = SAC.load(path / MODEL_FILE, device="cpu")
        except Exception as e:  # missing, truncated or foreign files: many kinds of error
            raise UserError(f"{path} is not a readable fine controller ({type(e).__name__}: {e})") from None
        if units != FineConfig.observation_units:
            raise UserError(f"{path} was trained on observations in {units}, this egoshot gives them in "
                            f"{FineConfig.observation_units}: delete it, and `egoshot run` trains it again")
        return cls(model, config, trained=trained)


class ProportionalFine:
    """The classical fine controller of the comparison: the offset a proportional law toward the target
    keypose gives, inside the sphere."""

    def __init__(self, gain: float = 1.0, radius: float = SPHERE):
        self.gain, self.radius = gain, radius

    def offset(self, observation: np.ndarray) -> np.ndarray:
        return into_sphere(self.gain * np.asarray(observation[:3]) * SPHERE / self.radius, self.radius)


def train_fine(task_env, executor, config: FineConfig = FineConfig(), progress: bool = False) -> FineController:
    """SAC on ``FineEnv(task_env, executor)`` for ``config.steps`` control steps (its own, where it acts,
    and the coarse ones between); the task's episodes start at seed ``config.train_seed``."""
    import torch
    from stable_baselines3 import SAC
    from stable_baselines3.common.logger import Logger

    env = FineEnv(task_env, executor, config.reward, budget=config.steps)
    env.reset(seed=config.train_seed)
    torch.manual_seed(config.seed)
    model = SAC("MlpPolicy", env, learning_rate=config.learning_rate, buffer_size=config.buffer_size,
                learning_starts=config.learning_starts, batch_size=config.batch_size, gamma=config.gamma,
                policy_kwargs={"net_arch": list(config.net_arch)}, seed=config.seed, device="cpu", verbose=0)
    model.set_logger(Logger(folder=None, output_formats=[]))  # its default leaves an SB3-<time> folder in /tmp
    # Its own steps are fewer than the control steps: the budget ends the learning (total_timesteps only bounds it).
    model.learn(total_timesteps=config.steps, callback=_budget(env, config.steps, progress))
    return FineController(model, config, trained={"control_steps": env.control_steps, "fine_steps": env.fine_steps,
                                                   "updates": model._n_updates})


def _budget(env: FineEnv, steps: int, progress: bool):
    """Stops SAC once ``env`` has run ``steps`` control steps, with a tqdm bar over them if ``progress``
    (stable-baselines3's own bar needs ``rich``)."""
    from stable_baselines3.common.callbacks import BaseCallback
    from tqdm import tqdm

    class Budget(BaseCallback):
        def _on_training_start(self) -> None:
            self.bar = tqdm(total=steps, desc="SAC", unit="step", leave=False, disable=not progress)

        def _on_step(self) -> bool:
            self.bar.update(min(env.control_steps, steps) - self.bar.n)
            return env.control_steps < steps

        def _on_training_end(self) -> None:
            self.bar.close()

    return Budget()
