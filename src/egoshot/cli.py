"""The ``egoshot`` command: parse, call the library, print.  User errors exit with code 2."""

from __future__ import annotations

import argparse
import json
import os
import sys

from egoshot.errors import UserError

MAX_SEED = 2**32 - 1


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # one line, exit code 2 (argparse's own code, without the usage dump)
        self.exit(2, f"egoshot: error: {message} (see '{self.prog} --help')\n")


def _seed(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"invalid seed {text!r}: use an integer 0..{MAX_SEED}") from None
    if not 0 <= value <= MAX_SEED:
        raise argparse.ArgumentTypeError(f"invalid seed {value}: use an integer 0..{MAX_SEED}")
    return value


def _positive(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}")
    return value


def _size(text: str) -> tuple[int, int]:
    """'640x480' -> (height, width)."""
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"invalid size {text!r}: use WIDTHxHEIGHT, e.g. 640x480") from None
    if not (16 <= w <= 4096 and 16 <= h <= 4096):
        raise argparse.ArgumentTypeError(f"invalid size {text!r}: each side must be 16..4096 pixels")
    return h, w


def _task(text: str) -> str:
    from egoshot.sim.tasks import TASKS

    if text not in TASKS:
        raise argparse.ArgumentTypeError(f"unknown task {text!r}: choose one of {', '.join(TASKS)}")
    return text


def build_parser() -> argparse.ArgumentParser:
    from egoshot.sim.tasks import DEFAULT_TASK

    p = _Parser(prog="egoshot", description="Teach a robot a manipulation task from one egocentric RGB-D video.")
    from egoshot import __version__

    p.add_argument("--version", action="version", version=f"egoshot {__version__}")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)

    t = sub.add_parser("tasks", help="list the tasks and their subtasks")
    t.add_argument("--json", action="store_true", help="print one JSON object")

    sim = sub.add_parser("sim", help="the MuJoCo world: scripted experts, rendering")
    simsub = sim.add_subparsers(dest="sim_command", required=True, parser_class=_Parser)
    e = simsub.add_parser("experts", help="evaluate the scripted expert of a task")
    e.add_argument("--task", type=_task, default=DEFAULT_TASK)
    e.add_argument("--episodes", type=_positive, default=10)
    e.add_argument("--seed", type=_seed, default=0, help="episode i uses seed + i")
    e.add_argument("--robot", choices=("panda", "gripper"), default="panda")
    e.add_argument("--json", action="store_true", help="print the evaluation JSON as the last line")

    r = simsub.add_parser("render", help="render one scripted-expert episode to an mp4")
    r.add_argument("--task", type=_task, default=DEFAULT_TASK)
    r.add_argument("--seed", type=_seed, default=0)
    r.add_argument("--out", required=True, help="output .mp4 file")
    r.add_argument("--robot", choices=("panda", "gripper"), default="panda")
    r.add_argument("--camera", choices=("front", "side", "wrist", "all"), default="all",
                   help="camera to film with (default 'all': front, side and wrist side by side)")
    r.add_argument("--size", type=_size, default=(480, 640), help="WIDTHxHEIGHT per camera (default 640x480)")
    r.add_argument("--variant", default=None, help="object variant (default: drawn from the seed)")
    r.add_argument("--force", action="store_true", help="overwrite --out if it exists")

    y = sub.add_parser("synth", help="synthesise an egocentric RGB-D recording of a human hand doing a task")
    y.add_argument("--task", type=_task, default=DEFAULT_TASK)
    y.add_argument("--seed", type=_seed, default=0)
    y.add_argument("--out", required=True, help="output recording folder (must be new or empty)")
    y.add_argument("--camera-motion", choices=("calm", "walk", "shaky"), default="calm")
    y.add_argument("--hand", choices=("right", "left"), default="right", help="the hand that does the task")
    y.add_argument("--fps", type=_fps, default=30.0)
    y.add_argument("--size", type=_size, default=(480, 640), help="WIDTHxHEIGHT (default 640x480)")
    y.add_argument("--force", action="store_true", help="replace --out if it is not empty")
    y.add_argument("--json", action="store_true", help="print the recording's summary as one JSON line")

    x = sub.add_parser("extract", help="extract an object-relative demonstration from an egocentric recording")
    x.add_argument("recording", metavar="REC")
    x.add_argument("--out", required=True, help="output demo folder (must not exist, unless --force)")
    x.add_argument("--hands", choices=("mediapipe", "simulated"), default="mediapipe",
                   help="hand keypoint detector (simulated: synthetic recordings only, from their truth)")
    x.add_argument("--seed", type=_seed, default=0, help="seed of the simulated detector")
    x.add_argument("--force", action="store_true", help="replace --out if it exists")
    x.add_argument("--json", action="store_true", help="print a summary of the demo as one JSON line")

    sc = sub.add_parser("score-extraction", help="score a demo against its synthetic recording's ground truth")
    sc.add_argument("demo", metavar="DEMO")
    sc.add_argument("--truth", required=True, metavar="REC", help="the synthetic recording it was extracted from")
    sc.add_argument("--json", action="store_true", help="print the scores as one JSON line")

    tr = sub.add_parser("train", help="train a coarse diffusion policy from one demo (proliferated) into a bundle")
    tr.add_argument("demo", metavar="DEMO")
    tr.add_argument("--out", required=True, metavar="BUNDLE",
                    help="output bundle folder: new, or one to --resume, or to replace with --force")
    tr.add_argument("--preset", choices=("quick", "full"), default="quick")
    tr.add_argument("--encoder", choices=("dp3", "pointnet", "none"), default="dp3",
                    help="point-cloud encoder (none: state only, the ablation)")
    tr.add_argument("--seed", type=_seed, default=0)
    tr.add_argument("--resume", action="store_true", help="continue an interrupted training in --out")
    tr.add_argument("--force", action="store_true", help="start --out afresh if it exists")
    tr.add_argument("--json", action="store_true", help="print a summary as one JSON line")

    ev = sub.add_parser("eval", help="evaluate a bundle in the robot world")
    ev.add_argument("bundle", metavar="BUNDLE")
    ev.add_argument("--task", type=_task, default=None, help="default: the task of the bundle's demo")
    ev.add_argument("--episodes", type=_positive, default=10)
    ev.add_argument("--seed", type=_seed, default=1000,
                    help="episode i uses seed + i (keep them off the training seeds)")
    ev.add_argument("--json", action="store_true", help="print the evaluation JSON as the last line")

    rn = sub.add_parser("run", help="the whole flow: synthesise a demo, extract, train, evaluate, report")
    rn.add_argument("--task", type=_task, default="pull-drawer")
    rn.add_argument("--preset", choices=("quick", "full"), default="quick")
    rn.add_argument("--seed", type=_seed, default=0)
    rn.add_argument("--out", default=None, metavar="DIR", help="default: runs/<task>-<preset>-<seed>; an "
                    "existing one is resumed (its finished stages kept), or started afresh with --force")
    rn.add_argument("--trials", type=_positive, default=40, help="per system (the paper's protocol: 40)")
    rn.add_argument("--ablations", action=argparse.BooleanOptionalAction, default=None,
                    help="also the fine-control comparison (Table 2) and the ablations (Table 3): six more systems "
                    "and a training (default: with --preset full only)")
    rn.add_argument("--jobs", type=_positive, default=2, help="stages run at once (trainings, systems' "
                    "evaluations), a process each (default 2: one per core of a 2-core machine)")
    rn.add_argument("--force", action="store_true", help="start --out afresh if it exists")
    rn.add_argument("--json", action="store_true", help="print the full system's evaluation JSON, "
                    "with the baselines', as the last line")

    hd = sub.add_parser("hands", help="detect hand keypoints in photos (MediaPipe HandLandmarker, offline)")
    hd.add_argument("images", nargs="+", metavar="IMAGE")
    hd.add_argument("--json", action="store_true", help="print one JSON object with every detection")
    return p


def cmd_extract(args) -> int:
    from egoshot.data.extract import ExtractConfig, extract, write_demo
    from egoshot.io import check_output_path

    out = check_output_path(args.out, force=args.force)  # before the work, not after it
    demo = extract(args.recording, ExtractConfig(hands=args.hands, seed=args.seed))
    write_demo(demo, args.recording, out, force=args.force)
    summary = {"demo": str(out), "frames": demo.n_frames, "samples": len(demo.frames), "hand": demo.meta["hand"],
               "objects": demo.objects, "events": demo.events, "segments": demo.segments,
               "frames_per_second": demo.meta["frames_per_second"]}
    events = ", ".join(f"{e['event']}@{e['frame']}" for e in demo.events)
    print(f"wrote {out}: {len(demo.frames)} of {demo.n_frames} frames with the {demo.meta['hand']} hand, "
          f"{len(demo.events)} gripper events ({events}), {len(demo.segments)} segments; plots in {out / 'plots'}")
    if args.json:
        print(json.dumps(summary))
    return 0


def cmd_score_extraction(args) -> int:
    from egoshot.evaluation.extraction import score_extraction

    scores = score_extraction(args.demo, args.truth)
    rate = scores["hand_detection_rate"]
    found = "? (a demo from an older egoshot)" if rate is None else f"{100 * rate:.0f}%"
    print(f"gripper position RMSE {100 * scores['gripper_position_rmse_m']:.2f} cm (object frame: "
          f"{scores['object']}), rotation {scores['gripper_rotation_error_deg']:.1f} deg, events in order: "
          f"{scores['events_in_order']} (error {scores['event_error_frames']} frames), segment starts error "
          f"{scores['segment_error_frames']} frames, hand found in {found} of frames, "
          f"kept in {100 * scores['frames_kept_share']:.0f}%")
    if args.json:
        print(json.dumps(scores))
    return 0


def cmd_train(args) -> int:
    from egoshot.policies.bundle import train_bundle

    bundle = train_bundle(args.demo, args.out, preset=args.preset, seed=args.seed, resume=args.resume,
                          force=args.force, encoder=args.encoder)
    m = bundle.meta
    print(f"wrote {args.out}: {m['episodes']} proliferated episodes ({m['samples']} samples), "
          f"{m['train']['steps']} steps in {m['train_seconds']:.0f} s, final loss {m['loss'][-1][1]:.4f}")
    if args.json:
        print(json.dumps({"bundle": str(args.out), **{k: m[k] for k in ("episodes", "samples", "train_seconds")},
                          "final_loss": m["loss"][-1][1], "references": bundle.references}))
    return 0


def cmd_eval(args) -> int:
    from egoshot.control.executor import CoarseExecutor
    from egoshot.policies.bundle import Bundle
    from egoshot.sim import make

    bundle = Bundle.load(args.bundle)
    args.task = args.task or bundle.meta.get("task")
    if args.task is None:
        raise UserError(f"{args.bundle} does not say which task its demo shows: pass --task")
    try:
        _task(args.task)
    except argparse.ArgumentTypeError as e:
        raise UserError(f"{args.bundle}: {e}") from None
    env = make(args.task, robot="panda")
    return _evaluate_and_report(env, CoarseExecutor(bundle, seed=args.seed), args,
                                f"{args.task}: bundle {args.bundle}", variants=list(env.task.variants))


def _evaluate_and_report(env, policy, args, title: str, variants: list[str] | None = None) -> int:
    """Evaluate ``policy`` for args.episodes from args.seed, print the table (and with --json the JSON)."""
    from egoshot.evaluation import evaluate
    from egoshot.evaluation.metrics import format_table

    try:
        summary = evaluate(env, policy, args.episodes, args.seed, progress=True, variants=variants)
    finally:
        env.close()
    print(f"{title}, {args.episodes} episodes from seed {args.seed}")
    print(format_table(summary))
    if args.json:
        print(json.dumps(summary))
    return 0


def cmd_run(args) -> int:
    from egoshot.evaluation.metrics import format_table
    from egoshot.evaluation.run import RunConfig, run

    out = args.out or f"runs/{args.task}-{args.preset}-{args.seed}"
    config = RunConfig(task=args.task, preset=args.preset, seed=args.seed, trials=args.trials,
                       ablations=args.ablations, jobs=args.jobs)
    summary = run(config, out, force=args.force, progress=True)
    print(f"{args.task}: egoshot over {summary['episodes']} trials")
    print(format_table(summary))
    for name, r in summary["baselines"].items():
        print(f"{name}: success {r['final_success_rate']:.2f}, average length {r['average_length']:.2f}")
    print(f"report: {out}/report.md")
    if args.json:
        print(json.dumps(summary))
    return 0


def cmd_hands(args) -> int:
    import numpy as np
    from PIL import Image, UnidentifiedImageError

    from egoshot.perception.mediapipe_hands import MediaPipeHandDetector

    images = []
    for path in args.images:
        try:
            with Image.open(path) as im:
                images.append(np.asarray(im.convert("RGB")))
        except FileNotFoundError:
            raise UserError(f"{path}: no such image") from None
        except (UnidentifiedImageError, OSError) as e:
            raise UserError(f"{path}: not a readable image ({e})") from None
    detector = MediaPipeHandDetector()
    out = []
    try:
        for path, rgb in zip(args.images, images):
            hands = detector.detect(rgb)
            out.append({"image": path, "width": rgb.shape[1], "height": rgb.shape[0], "hands": [
                {"handedness": h.handedness, "score": round(h.score, 4),
                 "keypoints": np.round(h.keypoints, 2).tolist()} for h in hands]})
            found = ", ".join(f"{h.handedness} hand ({h.score:.2f})" for h in hands) or "no hand"
            print(f"{path}: {found}")
    finally:
        detector.close()
    print(f"hands found in {sum(bool(o['hands']) for o in out)} of {len(out)} images")
    if args.json:
        print(json.dumps({"backend": "mediapipe", "images": out}))
    return 0


def _fps(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        value = -1.0
    if not 5.0 <= value <= 120.0:
        raise argparse.ArgumentTypeError(f"invalid fps {text!r}: use a number from 5 to 120")
    return value


def cmd_synth(args) -> int:
    from egoshot.recording.format import prepare_output_folder
    from egoshot.sim.egocentric import SynthConfig, SynthesisError, synthesize

    h, w = args.size
    if not (64 <= w <= 1920 and 48 <= h <= 1080):
        raise UserError(f"invalid --size {w}x{h}: recordings are 64x48 to 1920x1080")
    prepare_output_folder(args.out, force=args.force)
    cfg = SynthConfig(task=args.task, seed=args.seed, camera_motion=args.camera_motion, hand=args.hand,
                      fps=args.fps, width=w, height=h)
    try:
        summary = synthesize(cfg, args.out, force=args.force)
    except SynthesisError as e:
        print(f"egoshot: {e}", file=sys.stderr)
        return 1
    print(f"wrote {args.out}: {summary['frames']} frames ({summary['duration_s']:.1f} s), hand seen in "
          f"{100 * summary['hand_visible_share']:.0f}% of frames, camera path {summary['camera_path_span_m']:.2f} m / "
          f"{summary['camera_path_span_deg']:.0f} deg, contact sheet {args.out}/contact_sheet.png")
    if args.json:
        print(json.dumps(summary))
    return 0


def cmd_tasks(args) -> int:
    from egoshot.sim.tasks import TASKS, task_class

    info = {name: {"subtasks": list(task_class(name).subtasks), "variants": list(task_class(name).variants),
                   "description": task_class(name).description} for name in TASKS}
    if args.json:
        print(json.dumps(info))
    else:
        for name, d in info.items():
            print(f"{name:16s} {' > '.join(d['subtasks'])}")
            print(f"{'':16s} variants: {', '.join(d['variants'])}")
    return 0


def cmd_sim_experts(args) -> int:
    from egoshot.sim import make
    from egoshot.sim.expert import ScriptedExpert

    env = make(args.task, robot=args.robot)
    return _evaluate_and_report(env, ScriptedExpert(), args, f"{args.task} scripted expert, robot {args.robot}")


def cmd_sim_render(args) -> int:
    import numpy as np

    from egoshot.evaluation import rollout
    from egoshot.io import check_output_path
    from egoshot.sim import make
    from egoshot.sim.expert import ScriptedExpert
    from egoshot.video import write_mp4

    out = check_output_path(args.out, force=args.force)
    if out.suffix.lower() != ".mp4":
        raise UserError(f"--out must end in .mp4, got {out.name}")
    env = make(args.task, robot=args.robot, camera_size=args.size)
    if args.variant is not None and args.variant not in env.task.variants:
        raise UserError(f"unknown variant {args.variant!r} for {args.task}: one of {', '.join(env.task.variants)}")
    cams = env.cameras if args.camera == "all" else (args.camera,)
    frames = []

    def grab(e):
        frames.append(np.concatenate([e.render_rgb(c) for c in cams], axis=1))

    from tqdm import tqdm

    with tqdm(desc=f"rendering {args.task}", unit="frame", leave=False, disable=None) as bar:
        def on_step(e):
            grab(e)
            bar.update(1)

        try:
            result = rollout(env, ScriptedExpert(), args.seed, variant=args.variant, on_step=on_step)
        finally:
            env.close()
    n = write_mp4(out, frames, fps=env.metadata["render_fps"])
    print(f"wrote {out} ({n} frames, variant {result.variant}, {result.length}/{len(env.task.subtasks)} "
          f"subtasks, {'success' if result.success else 'failure'})")
    return 0


def main(argv: list[str] | None = None) -> int:
    os.environ.setdefault("MUJOCO_GL", "egl")
    args = build_parser().parse_args(argv)
    handlers = {"tasks": cmd_tasks, ("sim", "experts"): cmd_sim_experts, ("sim", "render"): cmd_sim_render,
                "synth": cmd_synth, "hands": cmd_hands, "extract": cmd_extract,
                "score-extraction": cmd_score_extraction, "train": cmd_train, "eval": cmd_eval, "run": cmd_run}
    key = args.command if args.command != "sim" else ("sim", args.sim_command)
    try:
        return handlers[key](args)
    except UserError as e:
        print(f"egoshot: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("egoshot: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
