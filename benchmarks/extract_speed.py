"""Extraction speed at 640x480 with the MediaPipe backend.

MediaPipe does not find the simple rendered hand of a synthetic recording, so this benchmark runs
the real HandLandmarker (video mode) on every frame -- its time counts in full -- and hands the
simulated detection of the same frame to the rest of the pipeline (lifting, segmentation, tracking,
events), so that every stage does its real work.  The detector runs where extract runs it, in the
thread that reads the frames ahead of the tracking.  Prints one JSON line: frames per second of the
whole extraction with MediaPipe, of the same with the simulated detector alone, and of MediaPipe's
own calls (during the extraction), each the median of --repeat interleaved runs.
Run: OMP_NUM_THREADS=1 .venv/bin/python benchmarks/extract_speed.py [--task pull-drawer] [--seed 0]
     [--rec REC] [--repeat 3]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import tempfile
import time
from pathlib import Path

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--task", default="pull-drawer")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--rec", help="an existing synthetic recording (default: synthesise one)")
    ap.add_argument("--repeat", type=int, default=3, help="runs of each; the medians are printed")
    args = ap.parse_args()

    import egoshot.data.extract as ex
    from egoshot.perception.hands import SimulatedHandDetector
    from egoshot.perception.mediapipe_hands import MediaPipeHandDetector
    from egoshot.recording import Recording
    from egoshot.sim.egocentric import SynthConfig, synthesize

    with tempfile.TemporaryDirectory() as tmp:
        rec = Path(args.rec) if args.rec else Path(tmp) / "rec"
        if not args.rec:
            synthesize(SynthConfig(task=args.task, seed=args.seed), rec, progress=False)
        n = len(Recording(rec))
        simulated = SimulatedHandDetector.from_recording(rec, seed=args.seed).detect_all()
        config = ex.ExtractConfig(hands="simulated", seed=args.seed)
        real_detector = ex._detector
        fps_simulated, fps_mediapipe, fps_mp_alone = [], [], []
        for _ in range(args.repeat):  # interleaved, so that the machine's drift falls on both alike
            ex._detector = real_detector
            t0 = time.perf_counter()
            ex.extract(rec, config, progress=False)
            fps_simulated.append(n / (time.perf_counter() - t0))

            mp = MediaPipeHandDetector(video=True)  # a fresh one: video mode needs rising timestamps
            mp_time = [0.0]

            def detect_with_mediapipe(i, rgb, mp=mp, mp_time=mp_time):
                t = time.perf_counter()
                mp.detect(rgb, timestamp_ms=round(1000 * i / 30))
                mp_time[0] += time.perf_counter() - t
                return [] if simulated[i] is None else [simulated[i]]

            ex._detector = lambda rec_, config_, detect=detect_with_mediapipe: contextlib.nullcontext(detect)
            t0 = time.perf_counter()
            ex.extract(rec, config, progress=False)
            fps_mediapipe.append(n / (time.perf_counter() - t0))
            fps_mp_alone.append(n / mp_time[0])
            mp.close()
    print(json.dumps({"benchmark": "extract_speed", "size": "640x480", "frames": n, "task": args.task,
                      "repeats": args.repeat, "fps_with_mediapipe": round(float(np.median(fps_mediapipe)), 1),
                      "fps_with_simulated": round(float(np.median(fps_simulated)), 1),
                      "fps_mediapipe_alone": round(float(np.median(fps_mp_alone)), 1),
                      "fps_with_mediapipe_runs": [round(f, 1) for f in fps_mediapipe],
                      "cpu_cores": os.cpu_count()}))


if __name__ == "__main__":
    main()
