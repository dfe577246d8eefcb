"""Diffusion policy latency on CPU: one prediction (batch 1, DDIM), and four policies in one PolicyBatch call.

The weights are random: latency does not depend on training.  Prints one JSON line.
On a 2-core machine that anything else keeps busy, PyTorch's default of 2 threads is 5-100x slower
(each op waits for a descheduled OpenMP thread): measure with --threads 1 as well.
Run: .venv/bin/python benchmarks/policy_latency.py [--threads N] [--repeats N] [--down-dims 64,128,256]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import statistics
import time

import torch

from egoshot.policies.batched import PolicyBatch
from egoshot.policies.diffusion import DiffusionConfig, DiffusionPolicy

TARGET_MS_SINGLE, TARGET_MS_BATCHED4 = 25, 50


def latencies_ms(predict, repeats: int, warmup: int = 5) -> list[float]:
    for _ in range(warmup):
        predict()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        predict()
        times.append(1e3 * (time.perf_counter() - t0))
    return times


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, help="torch.set_num_threads (default: PyTorch's own)")
    ap.add_argument("--repeats", type=int, default=50)
    ap.add_argument("--down-dims", help="U-Net widths, e.g. 64,128,256 (default: DiffusionConfig's)")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    config = DiffusionConfig()
    if args.down_dims:
        config = dataclasses.replace(config, down_dims=tuple(int(d) for d in args.down_dims.split(",")))
    torch.manual_seed(0)
    policy = DiffusionPolicy(config)
    batch = PolicyBatch([DiffusionPolicy(config) for _ in range(4)])
    points = torch.randn(1, config.n_obs_steps, config.n_points, 3) * 0.1  # m, object frame
    state = torch.randn(1, config.n_obs_steps, config.state_dim)
    single = latencies_ms(lambda: policy.predict_action(points, state), args.repeats)
    batched = latencies_ms(lambda: batch.predict_action(points, state), args.repeats)
    median_single, median_batched = statistics.median(single), statistics.median(batched)
    print(json.dumps({
        "benchmark": "policy_latency", "median_ms_single": round(median_single, 2),
        "p90_ms_single": round(statistics.quantiles(single, n=10)[-1], 2),
        "median_ms_batched4": round(median_batched, 2),
        "target_ms_single": TARGET_MS_SINGLE, "target_ms_batched4": TARGET_MS_BATCHED4,
        "met": median_single <= TARGET_MS_SINGLE and median_batched <= TARGET_MS_BATCHED4,
        "threads": torch.get_num_threads(), "machine": platform.processor() or platform.machine(),
        "cpus": os.cpu_count(), "parameters": sum(p.numel() for p in policy.parameters()),
        "config": config.to_dict()}))


if __name__ == "__main__":
    main()
