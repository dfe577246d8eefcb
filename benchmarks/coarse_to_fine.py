"""The coarse-to-fine controller end to end, against its baselines, on the paper's three tasks.

For each task, ``egoshot run``'s flow (``egoshot.evaluation.run``: synthetic demo -> extraction with the
simulated detector -> egocentric policy, ensemble, SAC -> the paper's 40-trial protocol on unseen
seeds) gives the final success rate and average length of the full system and of each baseline.
Then, on the first task's bundle, the median control-loop latency of one coarse step (the ensemble:
morphology embedding, bagging weights and every member in one batched call; DDIM 10 steps, 512
points) and of one fine step (the SAC actor).  Prints one JSON line.
Run: OMP_NUM_THREADS=1 .venv/bin/python benchmarks/coarse_to_fine.py [--tasks ...] [--out DIR] [--jobs 2]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

TASKS = ("pull-drawer", "open-box", "pour-seasoning")


def one(task: str, preset: str, seed: int, trials: int, out: str, ablations: bool, jobs: int) -> dict:
    import torch

    from egoshot.evaluation.run import RunConfig, run

    torch.set_num_threads(1)
    s = run(RunConfig(task=task, preset=preset, seed=seed, trials=trials, ablations=ablations, jobs=jobs),
            Path(out) / task, progress=False)
    pick = lambda r: {"final_success_rate": r["final_success_rate"], "average_length": r["average_length"]}  # noqa
    return {"task": task, "egoshot": pick(s), "baselines": {n: pick(r) for n, r in s["baselines"].items()},
            "ablations": {n: pick(r) for n, r in s["ablations"].items()},
            "fine_control": {n: pick(r) for n, r in s["fine_control"].items()}, "seconds": s["seconds"]}


def latency(bundle_path: Path, repeats: int = 50) -> dict:
    import numpy as np
    import torch

    from egoshot.ensemble.build import load_ensemble
    from egoshot.policies.bundle import Bundle
    from egoshot.refine.fine import OBS_DIM, FineController

    torch.set_num_threads(1)
    bundle = Bundle.load(bundle_path)
    ensemble, fine = load_ensemble(bundle, bundle_path), FineController.load(bundle_path / "fine")
    c = bundle.policy.config
    points = torch.from_numpy(next(iter(bundle.clouds.values()))[:c.n_points]).float()[None, None]
    points = points.expand(1, c.n_obs_steps, -1, -1).contiguous()
    state = torch.zeros(1, c.n_obs_steps, c.state_dim)
    coarse, fine_s = [], []
    for i in range(repeats + 3):
        t = time.perf_counter()
        ensemble.predict_action(points, state, generator=torch.Generator().manual_seed(i))
        coarse.append(time.perf_counter() - t)
    obs = np.random.default_rng(0).normal(size=(repeats * 10, OBS_DIM)).astype(np.float32)
    for o in obs:
        t = time.perf_counter()
        fine.offset(o)
        fine_s.append(time.perf_counter() - t)
    return {"coarse_step_ms": round(1000 * statistics.median(coarse[3:]), 2),
            "fine_step_ms": round(1000 * statistics.median(fine_s), 3), "members": len(ensemble.names)}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--tasks", nargs="*", default=list(TASKS))
    ap.add_argument("--preset", default="quick")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--trials", type=int, default=40)
    ap.add_argument("--ablations", action="store_true",
                    help="also the fine-control comparison and the ablation rows (six systems and a training more)")
    ap.add_argument("--out", default=None, help="keep the runs here (default: a temporary folder)")
    ap.add_argument("--jobs", type=int, default=1)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        out = args.out or tmp
        n = len(args.tasks)
        with ProcessPoolExecutor(args.jobs) as pool:
            # Each run runs its stages on the cores the runs at once leave it.
            eval_jobs = max(1, (os.cpu_count() or 1) // args.jobs)
            rows = list(pool.map(one, args.tasks, [args.preset] * n, [args.seed] * n, [args.trials] * n, [out] * n,
                                 [args.ablations] * n, [eval_jobs] * n))
        lat = latency(Path(out) / args.tasks[0] / "bundle")
    beats = {r["task"]: all(r["egoshot"]["final_success_rate"] > b["final_success_rate"]
                            for b in r["baselines"].values()) for r in rows}
    print(json.dumps({"benchmark": "coarse_to_fine", "preset": args.preset, "trials": args.trials,
                      "targets": {"final_success_rate": 0.6, "beats_every_baseline": True},
                      "met": all(r["egoshot"]["final_success_rate"] >= 0.6 and beats[r["task"]] for r in rows),
                      "beats_every_baseline": beats, "latency": lat, "rows": rows}))


if __name__ == "__main__":
    main()
