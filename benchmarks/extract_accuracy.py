"""Extraction accuracy against ground truth: synthesise, extract (simulated detector), score.

For every task x seed x camera motion: ``synthesize`` a 640x480 recording, ``extract`` it with the
simulated hand detector at its default noise, ``score_extraction`` against the truth.  Prints one
JSON line: medians and worst cases of the gripper position RMSE in the object frame, rotation error,
event and segment-boundary errors, the share of recordings whose events are right and in order,
and every recording's row.  A recording whose extraction fails counts as a failure, with its message.
Run: .venv/bin/python benchmarks/extract_accuracy.py [--tasks ...] [--seeds 0 1 2] [--motions calm walk shaky]
(the full 6 x 3 x 3 grid takes about an hour on 2 cores; --jobs 2 runs two recordings at a time).
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

from egoshot.sim import TASKS
from egoshot.sim.egocentric import CAMERA_MOTIONS


def one(task: str, seed: int, motion: str, tmp: str) -> dict:
    from egoshot.data.extract import ExtractConfig, extract
    from egoshot.errors import UserError
    from egoshot.evaluation.extraction import score_extraction
    from egoshot.sim.egocentric import SynthConfig, synthesize

    rec = Path(tmp) / f"{task}-{seed}-{motion}"
    if not (rec / "truth").is_dir():  # one kept by an earlier --keep is extracted again, not re-synthesised
        synthesize(SynthConfig(task=task, seed=seed, camera_motion=motion), rec, progress=False)
    row = {"task": task, "seed": seed, "motion": motion}
    try:
        demo = extract(rec, ExtractConfig(hands="simulated", seed=seed), progress=False)
        demo.save(rec.with_suffix(".demo"), force=True)
        s = score_extraction(rec.with_suffix(".demo"), rec)
        row.update({k: s[k] for k in ("object", "gripper_position_rmse_m", "approach_position_rmse_m",
                                       "gripper_rotation_error_deg", "events_in_order", "event_error_frames",
                                       "segment_error_frames", "keypose_position_error_m",
                                       "keypose_rotation_error_deg", "hand_detection_rate", "frames_kept_share",
                                       "demo_events", "true_event_frames")})
        row["frames_per_second"] = round(demo.meta["frames_per_second"], 1)
    except UserError as e:
        row.update({"error": str(e), "events_in_order": False})
    return row


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--tasks", nargs="*", default=list(TASKS))
    ap.add_argument("--seeds", nargs="*", type=int, default=[0, 1, 2])
    ap.add_argument("--motions", nargs="*", choices=CAMERA_MOTIONS, default=list(CAMERA_MOTIONS))
    ap.add_argument("--jobs", type=int, default=1)
    ap.add_argument("--keep", type=Path, help="keep the recordings and demos in this folder (about 100 MB each); "
                    "recordings already there are extracted again, not synthesised again")
    args = ap.parse_args()
    grid = [(t, s, m) for t in args.tasks for s in args.seeds for m in args.motions]
    with tempfile.TemporaryDirectory() as tmp, ProcessPoolExecutor(args.jobs) as pool:
        folder = args.keep or tmp
        Path(folder).mkdir(parents=True, exist_ok=True)
        rows = list(pool.map(one, *zip(*grid), [str(folder)] * len(grid)))
    ok = [r for r in rows if "error" not in r]

    def stat(key, fn):
        vals = [r[key] for r in ok if r.get(key) is not None]
        return round(fn(vals), 4) if vals else None

    print(json.dumps({
        "benchmark": "extract_accuracy", "recordings": len(rows), "extracted": len(ok),
        "median_gripper_position_rmse_m": stat("gripper_position_rmse_m", statistics.median),
        "worst_gripper_position_rmse_m": stat("gripper_position_rmse_m", max),
        "median_approach_position_rmse_m": stat("approach_position_rmse_m", statistics.median),
        "median_rotation_error_deg": stat("gripper_rotation_error_deg", statistics.median),
        "events_in_order_share": round(sum(bool(r["events_in_order"]) for r in rows) / len(rows), 3),
        "median_event_error_frames": stat("event_error_frames", statistics.median),
        "worst_event_error_frames": stat("event_error_frames", max),
        "median_segment_error_frames": stat("segment_error_frames", statistics.median),
        "worst_segment_error_frames": stat("segment_error_frames", max),
        "median_keypose_position_error_m": stat("keypose_position_error_m", statistics.median),
        "median_keypose_rotation_error_deg": stat("keypose_rotation_error_deg", statistics.median),
        "worst_keypose_rotation_error_deg": stat("keypose_rotation_error_deg", max),
        "median_hand_detection_rate": stat("hand_detection_rate", statistics.median),
        "median_frames_kept_share": stat("frames_kept_share", statistics.median),
        "rows": rows}))


if __name__ == "__main__":
    main()
