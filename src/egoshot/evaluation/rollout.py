"""Running a policy in a task environment for a number of trials."""

from __future__ import annotations

import time
from typing import Callable, Protocol

import numpy as np
from tqdm import tqdm

from egoshot.evaluation.metrics import EpisodeResult, summarize


class Policy(Protocol):
    """What evaluation drives: ``reset`` at the start of every episode, then ``act`` every step.  One
    that may have nothing left to do before the task's step limit says so with a ``done`` attribute
    (``CoarseExecutor.done``), and its trial ends there."""

    name: str

    def reset(self, env) -> None: ...

    def act(self, obs: dict) -> np.ndarray: ...


def rollout(env, policy: Policy, seed: int, episode_ix: int = 0, variant: str | None = None,
            on_step: Callable[[object], None] | None = None) -> EpisodeResult:
    """One episode from ``env.reset(seed=seed)`` until success, the task's step limit or the policy is
    ``done``."""
    options = {"variant": variant} if variant else None
    obs, info = env.reset(seed=seed, options=options)
    policy.reset(env)
    first_done = [0] * info["num_subtasks_done"]
    if on_step:
        on_step(env)
    rewards = []
    while True:
        obs, reward, terminated, truncated, info = env.step(policy.act(obs))
        rewards.append(reward)
        first_done += [env.steps] * (info["num_subtasks_done"] - len(first_done))
        if on_step:
            on_step(env)
        if terminated or truncated or getattr(policy, "done", False):
            break
    ended = "success" if info["is_success"] else "step limit" if truncated else "policy done"
    return EpisodeResult(episode_ix=episode_ix, seed=seed, variant=info["variant"],
                         length=info["num_subtasks_done"], success=bool(info["is_success"]),
                         steps=env.steps, sum_reward=float(np.sum(rewards)), max_reward=float(np.max(rewards)),
                         subtask_steps=first_done, ended=ended)


def evaluate(env, policy: Policy, episodes: int, seed: int, progress: bool = True,
             variants: list[str] | None = None, first: int = 0) -> dict:
    """Trials ``first`` .. ``first + episodes - 1``, trial i with seed ``seed + i`` and, if given, variant
    ``variants[i % len(variants)]`` (else drawn by the env): a protocol's trials can run in parts."""
    results = []
    t0 = time.perf_counter()
    bar = tqdm(range(first, first + episodes), desc=f"{env.task.name} [{policy.name}]", unit="ep",
               disable=None if progress else True, leave=False)
    for i in bar:
        variant = variants[i % len(variants)] if variants else None
        results.append(rollout(env, policy, seed + i, episode_ix=i, variant=variant))
        bar.set_postfix(success=f"{np.mean([r.success for r in results]):.2f}")
    return summarize(results, env.task.subtasks, eval_s=time.perf_counter() - t0, task=env.task.name,
                     robot=env.robot_kind, policy=policy.name, seed=seed)
