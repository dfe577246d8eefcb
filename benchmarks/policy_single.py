"""One coarse policy per task, from one synthetic human demo, evaluated on the robot.

For each task: ``synthesize`` an egocentric recording (seed 0, calm camera), ``extract`` it with the
simulated hand detector (not the ground truth), train a DP3-encoder diffusion policy on the
proliferated demo (``train_bundle``, preset quick), and evaluate it with the coarse executor over
``--episodes`` trials on environment seeds from 4000 (never used in training or development; the
seeds from 1000 it used before have been used in development since), the task's object variants
cycled.  Prints one JSON line: per task final success rate, average length, subtask counts, training
and evaluation time.  A task whose extraction or training fails is reported
with its message.
Run: .venv/bin/python benchmarks/policy_single.py [--tasks ...] [--episodes 50] [--preset quick] [--jobs 1]
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

from egoshot.sim import TASKS

EVAL_SEED = 4000


def one(task: str, episodes: int, preset: str, seed: int, tmp: str, threads: int) -> dict:
    import torch

    from egoshot.control.executor import CoarseExecutor
    from egoshot.data.extract import ExtractConfig, extract
    from egoshot.errors import UserError
    from egoshot.evaluation import evaluate
    from egoshot.policies.bundle import train_bundle
    from egoshot.sim import make
    from egoshot.sim.egocentric import SynthConfig, synthesize

    torch.set_num_threads(threads)
    rec, demo, out = (Path(tmp) / task / kind for kind in ("recording", "demo", "bundle"))  # egoshot run's layout
    row = {"task": task}
    synthesize(SynthConfig(task=task, seed=0, camera_motion="calm"), rec, progress=False)
    try:
        extract(rec, ExtractConfig(hands="simulated"), progress=False).save(demo)
    except UserError as e:
        return {**row, "error": f"extraction: {e}"}
    t0 = time.perf_counter()
    try:
        bundle = train_bundle(demo, out, preset=preset, seed=seed, progress=False)
    except UserError as e:  # e.g. a demo whose motion does not fit the robot's workspace
        return {**row, "error": f"training: {e}"}
    row.update(train_seconds=round(time.perf_counter() - t0, 1), episodes_trained=bundle.meta["episodes"],
               references=bundle.references)
    env = make(task, robot="panda")
    try:
        summary = evaluate(env, CoarseExecutor(bundle, seed=seed), episodes, seed=EVAL_SEED, progress=False,
                           variants=list(env.task.variants))
    finally:
        env.close()
    row.update({k: summary[k] for k in ("final_success_rate", "average_length", "subtasks")},
               eval_seconds=round(summary["aggregated"]["eval_s"], 1))
    return row


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--tasks", nargs="*", default=list(TASKS))
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--preset", default="quick")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--jobs", type=int, default=1, help="tasks at a time (each then gets 2 // jobs threads)")
    ap.add_argument("--out", default=None, help="keep each task's recording, demo and bundle in OUT/<task> "
                    "(the layout of `egoshot run --out OUT/<task>`, which then reuses them); default: discarded")
    args = ap.parse_args()
    threads = max(1, 2 // args.jobs)
    with tempfile.TemporaryDirectory() as tmp, ProcessPoolExecutor(args.jobs) as pool:
        n = len(args.tasks)
        rows = list(pool.map(one, args.tasks, [args.episodes] * n, [args.preset] * n, [args.seed] * n,
                             [args.out or tmp] * n, [threads] * n))
    targets = {"scale-grape": 0.6, "pull-drawer": 0.6}
    met = all(next((r.get("final_success_rate", 0) for r in rows if r["task"] == t), None) is not None
              and next(r.get("final_success_rate", 0) for r in rows if r["task"] == t) >= v
              for t, v in targets.items() if t in args.tasks)
    print(json.dumps({"benchmark": "policy_single", "preset": args.preset, "episodes": args.episodes,
                      "targets": targets, "met": met, "rows": rows}))


if __name__ == "__main__":
    main()
