"""Extraction speed at 640x480 with the MediaPipe backend.

MediaPipe does not find the simple rendered hand of a synthetic recording, so this benchmark runs
the real HandLandmarker (video mode) on every frame -- its time counts in full -- and hands the
simulated detection of the same frame to the rest of the pipeline (lifting, segmentation, tracking,
events), so that every stage does its real work.  Prints one JSON line: frames per second of the
whole extraction with MediaPipe, of the same with the simulated detector alone, and of MediaPipe
alone.
Run: .venv/bin/python benchmarks/extract_speed.py [--task scale-grape] [--seed 0] [--rec REC]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import tempfile
import time
from pathlib import Path

def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--task", default="pull-drawer")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--rec", help="an existing synthetic recording (default: synthesise one)")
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

        t0 = time.perf_counter()
        ex.extract(rec, config, progress=False)
        fps_simulated = n / (time.perf_counter() - t0)

        mp = MediaPipeHandDetector(video=True)
        mp_time = [0.0]

        def detect_with_mediapipe(i, rgb):
            t = time.perf_counter()
            mp.detect(rgb, timestamp_ms=round(1000 * i / 30))
            mp_time[0] += time.perf_counter() - t
            return [] if simulated[i] is None else [simulated[i]]

        ex._detector = lambda rec_, config_: contextlib.nullcontext(detect_with_mediapipe)
        t0 = time.perf_counter()
        ex.extract(rec, config, progress=False)
        fps_mediapipe = n / (time.perf_counter() - t0)
        mp.close()
    print(json.dumps({"benchmark": "extract_speed", "size": "640x480", "frames": n, "task": args.task,
                      "fps_with_mediapipe": round(fps_mediapipe, 1), "fps_with_simulated": round(fps_simulated, 1),
                      "fps_mediapipe_alone": round(n / mp_time[0], 1), "cpu_cores": os.cpu_count()}))

if __name__ == "__main__":
    main()
