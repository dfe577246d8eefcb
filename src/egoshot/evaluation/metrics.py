"""The paper's metrics over sequential subtasks, in LeRobot's ``eval_info.json`` layout.

A trial's *length* is the number of consecutive subtasks it completed; *average length* is its mean
over trials and the *final success rate* the share of trials that completed the last subtask.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass


@dataclass
class EpisodeResult:
    episode_ix: int
    seed: int
    variant: str
    length: int  # consecutive subtasks completed
    success: bool
    steps: int
    sum_reward: float
    max_reward: float
    subtask_steps: list[int]  # control step at which each completed subtask first held
    ended: str = ""  # why the trial ended: "success", "step limit" or "policy done" (``rollout``)


def summarize(results: list[EpisodeResult], subtasks: tuple[str, ...], eval_s: float | None = None,
              **extra) -> dict:
    """Evaluation JSON: ``per_episode``, ``aggregated`` (LeRobot) + ``subtasks``, ``average_length``,
    ``final_success_rate`` (ours)."""
    n = len(results)
    if n == 0:
        raise ValueError("no episodes to summarise")
    counts = {name: sum(r.length > i for r in results) for i, name in enumerate(subtasks)}
    final = sum(r.success for r in results) / n
    aggregated = {
        "avg_sum_reward": sum(r.sum_reward for r in results) / n,
        "avg_max_reward": sum(r.max_reward for r in results) / n,
        "pc_success": 100.0 * final,
    }
    if eval_s is not None:
        aggregated.update(eval_s=eval_s, eval_ep_s=eval_s / n)
    return {
        **extra,
        "episodes": n,
        "subtasks": counts,
        "average_length": sum(r.length for r in results) / n,
        "final_success_rate": final,
        "aggregated": aggregated,
        "per_episode": [asdict(r) for r in results],
    }


def format_table(summary: dict) -> str:
    """A small human-readable table of a summary, like the paper's Table 1 rows."""
    names = list(summary["subtasks"])
    header = " | ".join(names + ["Ave. Len.", "Succ. Rate"])
    row = " | ".join([str(summary["subtasks"][k]) for k in names]
                     + [f"{summary['average_length']:.3f}", f"{summary['final_success_rate']:.3f}"])
    return f"{header}\n{row}"
