"""``egoshot run``: the whole flow on one task, from a synthetic egocentric recording to a report.

Stages, each written into ``out`` and skipped when its output is already there (so an interrupted run
resumes where it stopped; the training inside a stage resumes from its checkpoint):

1. ``recording/``  an egocentric RGB-D recording of a human hand doing the task (``synthesize``);
2. ``demo/``       the object-relative demo extracted from it, with the simulated hand detector;
3. ``bundle/``     the egocentric diffusion policy on the proliferated demo, its ensemble with the
                   pretrained policies fine-tuned on the same demo (``finetuned/``, then
                   ``bundle/ensemble``) and its SAC fine controller (``bundle/fine``);
4. ``baselines/``  a behaviour-cloning policy on the same demo (and, with the ablations, a state-only one);
5. ``results/``    every system evaluated with the paper's protocol -- 40 trials, the task's object
                   variants in turn (pull-drawer 4 x 10, open-box and pour-seasoning 2 x 20) -- on
                   seeds from ``EVAL_SEED + 1000 * seed``, never used in development or training;
                   each system's trials in parts, one per job (``results/parts/`` until all are done);
6. ``report.md``   the tables (systems and baselines as the paper's Table 1; with ``ablations``, the
                   fine controllers as its Table 2 and the ablations as its Table 3), ``plots/`` and
                   ``rollout.mp4``.

The ablations are on by default with the full preset only: they add six systems to evaluate and a
training, and a quick run is for the headline table (pour-seasoning's evaluations with them take
25 min of a 40 min run on two cores).

The stages after the demo run side by side, one per core, each once those it needs are done
(``_plan``): the baselines train beside the egocentric policy, and systems are evaluated while SAC
trains.
"""

from __future__ import annotations

import contextlib
import functools
import json
import re
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from egoshot.errors import UserError
from egoshot.io import atomic_path

EVAL_SEED = 50_000
TRIALS = 40  # the paper's: 4 objects x 10 (pull-drawer), 2 x 20 (open-box, pour-seasoning)
UNCONSTRAINED = 0.25  # m: the fine action's reach in the ablation without the 5 cm sphere


@dataclass(frozen=True)
class RunConfig:
    task: str = "pull-drawer"
    preset: str = "quick"
    seed: int = 0
    trials: int = TRIALS
    fine_steps: int = 20_000
    ablations: bool | None = None  # Tables 2 and 3 (see the module docstring); None: with the full preset only
    jobs: int = 2  # stages (trainings, systems' evaluations) at once, each in a process of its own: one per core

    def __post_init__(self):
        if self.ablations is None:
            object.__setattr__(self, "ablations", self.preset == "full")


def _stage(name: str, progress: bool) -> None:
    if progress:
        print(f"[{time.strftime('%H:%M:%S')}] {name}", flush=True)


def run(config: RunConfig, out: str | Path, force: bool = False, progress: bool = True) -> dict:
    """Run every stage (see the module docstring); returns the evaluation JSON of the full system with
    each baseline's under ``baselines`` and each ablation's under ``ablations``."""
    from egoshot.data.extract import ExtractConfig, extract, write_demo
    from egoshot.sim import make
    from egoshot.sim.egocentric import SynthConfig, synthesize

    out = Path(out)
    if out.exists() and not out.is_dir():
        raise UserError(f"{out} is a file, not a run folder: choose another --out")
    if out.is_dir() and any(out.iterdir()) and not (out / "recording").is_dir() and not force:
        raise UserError(f"{out} is not empty and holds no egoshot run to resume: choose another --out, or "
                        "--force to replace it")
    if out.exists() and force:
        import shutil

        shutil.rmtree(out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    rec, demo_path = out / "recording", out / "demo"
    plan = _plan(out, config)
    synthesised, extracted = (rec / "camera.json").is_file(), (demo_path / "demo.json").is_file()
    # The stages an earlier invocation did in ``out`` (the pretrained members are kept in the cache instead)
    resumed = [s for s, done in (("synth", synthesised), ("extract", extracted)) if done]
    resumed += [s for s in plan if not s.startswith("pretrained ") and _done(out, config, s)]
    if not synthesised:
        _stage("synthesising the egocentric recording", progress)
        t = time.perf_counter()
        synthesize(SynthConfig(task=config.task, seed=config.seed), rec, force=True, progress=progress)
        _record(out, {"synth": round(time.perf_counter() - t, 1)})
    if not extracted:
        _stage("extracting the demo", progress)
        t = time.perf_counter()
        demo = extract(rec, ExtractConfig(hands="simulated", seed=config.seed), progress=progress)
        write_demo(demo, rec, demo_path, force=True)
        _record(out, {"extract": round(time.perf_counter() - t, 1)})
    _run_stages(out, config, progress)
    _join_parts(out, config)
    recorded = {s: t for s, t in _recorded(out).items() if s in plan or s in ("synth", "extract")}

    systems = _systems(out, config)
    results = {name: _read_result(out, name) for name in systems}
    _stage("writing the report", progress)
    env = make(config.task, robot="panda")
    video = _rollout_video(env, systems["egoshot"][2](), config, out / "rollout.mp4")
    env.close()
    summary = {**results["egoshot"],
               "baselines": {n: r for n, r in results.items() if systems[n][0] == "baseline"},
               "fine_control": {n: r for n, r in results.items() if systems[n][0] == "fine"},
               "ablations": {n: r for n, r in results.items() if systems[n][0] == "ablation"},
               "seconds": {**recorded, "total": round(time.perf_counter() - t0, 1)},
               "resumed": resumed, "video": str(video)}
    write_report(summary, results, systems, config, out)
    with atomic_path(out / "summary.json") as tmp:
        tmp.write_text(json.dumps(summary))
    return summary


def _recorded(out: Path) -> dict[str, float]:
    """Every stage's seconds in ``out`` so far (``_record``)."""
    try:
        return json.loads((out / "seconds.json").read_text())
    except (OSError, ValueError):  # none yet, or broken: the times are a record, not an input
        return {}


def _record(out: Path, times: dict[str, float]) -> None:
    """``times`` added to ``seconds.json``, written as each stage ends, so that a resumed run reports
    each stage's time from when it ran."""
    with atomic_path(out / "seconds.json") as tmp:
        tmp.write_text(json.dumps({**_recorded(out), **times}))


def _read_result(out: Path, name: str) -> dict:
    return _read_json(out / "results" / f"{_slug(name)}.json", name)


def _read_json(path: Path, name: str) -> dict:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise UserError(f"{path} cannot be read ({e}): delete it and run again to evaluate '{name}' anew") from None


def _plan(out: Path, config: RunConfig) -> dict[str, tuple[str, ...]]:
    """Every stage after the demo -> the stages it needs, in the order a free core takes the ready ones:
    the full system's chain first (the longest), the rest filling the other core."""
    from egoshot.ensemble.build import PRETRAINED_GROUPS

    finetuned = tuple(f"finetune {g}" for g in PRETRAINED_GROUPS)
    plan = {"policy": (), **{f"pretrained {g}": () for g in PRETRAINED_GROUPS},
            **{f"finetune {g}": (f"pretrained {g}",) for g in PRETRAINED_GROUPS}, "ensemble": ("policy", *finetuned),
            "fine": ("ensemble",), **{stage: ("fine",) for stage in _eval_stages("egoshot", config)}, "bc": ()}
    if config.ablations:
        plan["state-only"] = ()
    plan.update({stage: needs for name, (_, needs, _) in _systems(out, config).items()
                 for stage in _eval_stages(name, config)})
    return plan


def _parts(config: RunConfig) -> int:
    """How many parts each system's trials are evaluated in: one per job, so that the last systems to
    be evaluated (the full system, after SAC) keep every core busy to the end."""
    return max(1, min(config.jobs, config.trials))


def _eval_stages(name: str, config: RunConfig) -> list[str]:
    parts = _parts(config)
    return [f"eval {name}"] if parts == 1 else [f"eval {name} ({k}/{parts})" for k in range(1, parts + 1)]


def _eval_part(stage: str) -> tuple[str, int, int]:
    """An evaluation stage's system, part and number of parts (``_eval_stages``)."""
    match = re.fullmatch(r"eval (.+) \((\d+)/(\d+)\)", stage)
    return (match[1], int(match[2]), int(match[3])) if match else (stage[5:], 1, 1)


def _part_trials(config: RunConfig, part: int, parts: int) -> range:
    bounds = np.linspace(0, config.trials, parts + 1).round().astype(int)
    return range(bounds[part - 1], bounds[part])


def _part_path(out: Path, name: str, part: int, parts: int) -> Path:
    return out / "results" / "parts" / f"{_slug(name)}.{part}-of-{parts}.json"


def _done(out: Path, config: RunConfig, stage: str) -> bool:
    """Whether ``stage``'s output is in ``out`` (each stage writes its output atomically, last)."""
    if stage.startswith("pretrained "):  # needed only to fine-tune it: not again once that is done
        from egoshot.policies.pretrained import is_cached

        group = stage.split(" ", 1)[1]
        return _done(out, config, f"finetune {group}") or is_cached(_member_configs(config)[group])
    if stage.startswith("finetune "):
        return (_finetuned(out, stage.split(" ", 1)[1]) / "policy" / "config.json").is_file()
    if stage.startswith("eval "):
        name, part, parts = _eval_part(stage)
        return (out / "results" / f"{_slug(name)}.json").is_file() or _part_path(out, name, part, parts).is_file()
    return (out / {"policy": "bundle/bundle.json", "ensemble": "bundle/ensemble/ensemble.json",
                   "fine": "bundle/fine/fine.json", "bc": "baselines/bc/bundle.json",
                   "state-only": "baselines/state-only/bundle.json"}[stage]).is_file()


def _finetuned(out: Path, group: str) -> Path:
    """The pretrained member ``group`` fine-tuned on the demo (``finetune_member``'s folder)."""
    return out / "finetuned" / group


def _member_configs(config: RunConfig) -> dict:
    """The ensemble's pretrained members, as ``build_ensemble`` will ask for them."""
    from egoshot.ensemble.build import member_configs
    from egoshot.policies.bundle import bundle_policy_config

    return member_configs(bundle_policy_config(), config.preset, demos_per_kind=_demos_per_kind(config))


def _demos_per_kind(config: RunConfig) -> int:
    return 2 if config.preset == "smoke" else 20  # smoke: checks that the flow runs, learns nothing


def _run_stages(out: Path, config: RunConfig, progress: bool) -> None:
    """Run the stages not yet done, each once those it needs are, at most ``config.jobs`` at a time,
    each in a process of its own with one thread (two one-thread trainings side by side do more than
    one on two threads: x1.5 on two, measured on the diffusion policy), or, with one job, in this
    process in the plan's order.  Each stage's seconds go to ``seconds.json`` as it ends (``_record``)."""
    import multiprocessing
    import multiprocessing.connection
    import signal
    import sys

    plan = _plan(out, config)
    todo = [s for s in plan if not _done(out, config, s)]
    if not todo:
        return
    if config.jobs == 1:
        for stage in todo:
            _stage(stage, progress)
            t = time.perf_counter()
            _do(str(out), config, stage, progress)
            _record(out, {stage: round(time.perf_counter() - t, 1)})
        return
    from tqdm import tqdm

    # Fresh processes (spawn): a forked one would inherit the renderer's GL context and torch's threads.
    context = multiprocessing.get_context("spawn")
    running: dict[str, tuple] = {}
    bar = tqdm(total=len(todo), desc="stages", unit="stage", disable=None if progress else True)
    say = bar.write if progress else (lambda _: None)
    # A kill (SIGTERM) unwinds as Ctrl-C does, through the ``finally`` that stops the running stages:
    # else they would go on, orphaned, and write into ``out``.
    terminate = signal.signal(signal.SIGTERM, lambda *_: sys.exit(128 + signal.SIGTERM))
    try:
        while todo or running:
            ready = [s for s in todo if all(n not in todo and n not in running for n in plan[s])]
            while ready and len(running) < config.jobs:
                stage = ready.pop(0)
                todo.remove(stage)
                process = context.Process(target=_stage_process, args=(str(out), config, stage), name=stage)
                process.start()
                running[stage] = (process, time.perf_counter())
                say(f"[{time.strftime('%H:%M:%S')}] {stage}: started")
            multiprocessing.connection.wait([p.sentinel for p, _ in running.values()])
            for stage, (process, t) in list(running.items()):
                if process.exitcode is None:
                    continue
                del running[stage]
                if process.exitcode != 0 or not _done(out, config, stage):
                    raise UserError(f"the run's stage '{stage}' failed (exit code {process.exitcode}; its message "
                                    f"is above): delete what it names as corrupt, if anything, then run again to "
                                    f"resume {out}")
                seconds = round(time.perf_counter() - t, 1)
                _record(out, {stage: seconds})
                bar.update()
                say(f"[{time.strftime('%H:%M:%S')}] {stage}: done in {seconds:.0f} s")
    finally:
        for process, _ in running.values():  # on a failure, Ctrl-C or a kill: the others stop too
            process.terminate()
            process.join()
        signal.signal(signal.SIGTERM, terminate)
        bar.close()


def _stage_process(out: str, config: RunConfig, stage: str) -> None:
    """A stage in a process of its own: its user errors printed as the CLI prints them, exit code 2."""
    import sys

    import torch

    torch.set_num_threads(1)
    try:
        _do(out, config, stage, progress=False)
    except UserError as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)


def _do(out: str, config: RunConfig, stage: str, progress: bool) -> None:
    """Run one stage of the plan into ``out``; a training resumes from its checkpoint."""
    from egoshot.policies.bundle import Bundle, train_bundle

    out = Path(out)
    trained = {"policy": ("bundle", {}), "bc": ("baselines/bc", {"policy_kind": "bc"}),
               "state-only": ("baselines/state-only", {"encoder": "none"})}
    if stage in trained:
        path, kwargs = out / trained[stage][0], trained[stage][1]
        resume = (path / "checkpoint").is_dir()
        train_bundle(out / "demo", path, preset=config.preset, seed=config.seed, resume=resume, force=not resume,
                     progress=progress, **kwargs)
    elif stage.startswith("pretrained "):
        from egoshot.policies.pretrained import pretrained_policy

        pretrained_policy(_member_configs(config)[stage.split(" ", 1)[1]], progress=progress)
    elif stage.startswith("finetune "):
        from egoshot.data.demo import Demo
        from egoshot.ensemble.build import finetune_member

        group = stage.split(" ", 1)[1]
        finetune_member(_member_configs(config)[group], Demo.load(out / "demo"), _finetuned(out, group),
                        preset=config.preset, seed=config.seed, progress=progress)
    elif stage == "ensemble":
        from egoshot.ensemble.build import PRETRAINED_GROUPS, build_ensemble
        from egoshot.ensemble.morphology import MorphologyConfig
        from egoshot.policies.diffusion.modeling import DiffusionPolicy

        build_ensemble(Bundle.load(out / "bundle"), out / "bundle", progress=progress, preset=config.preset,
                       demos_per_kind=_demos_per_kind(config),
                       morphology=MorphologyConfig(steps=20) if config.preset == "smoke" else MorphologyConfig(),
                       finetuned={g: DiffusionPolicy.load(_finetuned(out, g) / "policy") for g in PRETRAINED_GROUPS})
    elif stage == "fine":
        from egoshot.control.executor import CoarseExecutor
        from egoshot.ensemble.build import load_ensemble
        from egoshot.refine.fine import FineConfig, train_fine
        from egoshot.sim import make

        with _one_thread():  # SAC's small networks: one thread is faster here
            bundle = Bundle.load(out / "bundle")
            coarse = CoarseExecutor(bundle, seed=config.seed, policy=load_ensemble(bundle, out / "bundle"))
            env = make(config.task, robot="panda")
            fine = train_fine(env, coarse, FineConfig(steps=config.fine_steps, seed=config.seed), progress=progress)
            env.close()
        fine.save(out / "bundle" / "fine", overwrite=True)
    elif stage.startswith("eval "):
        _evaluate_system(str(out), config, *_eval_part(stage), progress=progress)
    else:
        raise ValueError(f"no stage {stage!r}")


@contextlib.contextmanager
def _one_thread():
    """torch on one thread inside, as many as before after (a run with one job trains on all cores)."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)


def _slug(name: str) -> str:
    return "".join(c if c.isalnum() else "-" for c in name.lower()).strip("-")


def _systems(out: Path, config: RunConfig) -> dict:
    """name -> (group, the stages it needs, executor factory): the full system, the baselines, the fine
    controllers compared and the ablations (those two with ``config.ablations``), loading what the stages
    saved in ``out`` when made."""
    from egoshot.control.executor import CoarseExecutor
    from egoshot.policies.keypose import KeyposePolicy
    from egoshot.refine.fine import ProportionalFine

    @functools.cache
    def load(what: str):
        from egoshot.ensemble.build import load_ensemble
        from egoshot.policies.bundle import Bundle
        from egoshot.refine.fine import FineController

        if what == "ensemble":
            return load_ensemble(load("bundle"), out / "bundle")
        if what == "fine":
            return FineController.load(out / "bundle" / "fine")
        if what == "wide":
            fine = load("fine")
            return FineController(fine.model, fine.config, radius=UNCONSTRAINED)
        return Bundle.load(out / {"bundle": "bundle", "bc": "baselines/bc", "state-only": "baselines/state-only"}[what])

    seed = config.seed
    systems = {
        "egoshot": ("system", ("fine",), lambda: CoarseExecutor(load("bundle"), seed=seed, policy=load("ensemble"),
                                                                fine=load("fine"))),
        # The baselines in the order a free core takes them, the weakest (whose trials run to the step
        # limit) not last: simulated on pour-seasoning's stage times, last it ran alone at the end, 25 min
        # in all instead of 23.5.
        "single egocentric DP": ("baseline", ("policy",), lambda: CoarseExecutor(load("bundle"), seed=seed)),
        "classical control": ("baseline", ("policy",),
                              lambda: CoarseExecutor(load("bundle"), policy=KeyposePolicy(load("bundle")))),
        "behaviour cloning": ("baseline", ("bc",), lambda: CoarseExecutor(load("bc"), seed=seed)),
    }
    if config.ablations:
        systems.update({
            "fine: none": ("fine", ("ensemble",), lambda: CoarseExecutor(load("bundle"), seed=seed,
                                                                        policy=load("ensemble"))),
            "fine: classical": ("fine", ("ensemble",), lambda: CoarseExecutor(
                load("bundle"), seed=seed, policy=load("ensemble"), fine=ProportionalFine())),
            "w/o point cloud": ("ablation", ("state-only", "fine"),
                                lambda: CoarseExecutor(load("state-only"), seed=seed, fine=load("fine"))),
            "w/o bagging": ("ablation", ("fine",),
                            lambda: CoarseExecutor(load("bundle"), seed=seed, fine=load("fine"))),
            "w/o keyframes": ("ablation", ("fine",), lambda: CoarseExecutor(
                load("bundle"), seed=seed, policy=load("ensemble"), fine=load("fine"), keyframes=False)),
            "w/o action-space constraint": ("ablation", ("fine",), lambda: CoarseExecutor(
                load("bundle"), seed=seed, policy=load("ensemble"), fine=load("wide"))),
        })
    return systems


def _evaluate_system(out: str, config: RunConfig, name: str, part: int = 1, parts: int = 1,
                     progress: bool = False) -> None:
    """Evaluate one system over the protocol's trials (or part ``part`` of ``parts`` of them) into
    ``results/<name>.json`` (``results/parts/``, joined by ``_join_parts`` once all are there)."""
    from egoshot.evaluation import evaluate
    from egoshot.sim import make

    group, _, factory = _systems(Path(out), config)[name]
    trials = _part_trials(config, part, parts)
    with _one_thread():  # one trial's small batches: one thread is faster
        env = make(config.task, robot="panda")
        summary = evaluate(env, factory(), len(trials), EVAL_SEED + 1000 * config.seed, progress=progress,
                           variants=list(env.task.variants), first=trials.start)
        env.close()
    path = Path(out) / "results" / f"{_slug(name)}.json" if parts == 1 else _part_path(Path(out), name, part, parts)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps({**summary, "policy": name, "group": group}))


def _join_parts(out: Path, config: RunConfig) -> None:
    """Each system evaluated in parts: its ``results/<name>.json`` over all its trials, as one
    evaluation in one go would have written it (the trials' noise does not depend on which ran before)."""
    from egoshot.evaluation.metrics import EpisodeResult, summarize
    from egoshot.sim.tasks import task_class

    parts = _parts(config)
    for name in _systems(out, config):
        path = out / "results" / f"{_slug(name)}.json"
        if parts == 1 or path.is_file():
            continue
        docs = [_read_json(_part_path(out, name, k, parts), name) for k in range(1, parts + 1)]
        episodes = [EpisodeResult(**e) for doc in docs for e in doc["per_episode"]]
        summary = summarize(episodes, task_class(config.task).subtasks,
                            eval_s=sum(doc["aggregated"]["eval_s"] for doc in docs),
                            **{k: docs[0][k] for k in ("task", "robot", "policy", "seed")})
        with atomic_path(path) as tmp:
            tmp.write_text(json.dumps({**summary, "group": docs[0]["group"]}))
        for k in range(1, parts + 1):
            _part_path(out, name, k, parts).unlink()


def _rollout_video(env, executor, config: RunConfig, path: Path) -> Path:
    """One trial of the full system from the front camera, the seed after the evaluation's, and a plot
    of its end-effector path (``plots/trajectory.png``)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from egoshot.evaluation import rollout
    from egoshot.video import write_mp4

    frames, ee = [], []

    def grab(e):
        frames.append(e.render_rgb("front"))
        ee.append(e.ee_T()[:3, 3].copy())

    result = rollout(env, executor, EVAL_SEED + 1000 * config.seed + config.trials, on_step=grab)
    write_mp4(path, frames, fps=env.metadata["render_fps"])
    ee = np.array(ee)
    fig, (top, side) = plt.subplots(1, 2, figsize=(9, 4))
    top.plot(ee[:, 1], ee[:, 0])
    for name, T in env.object_poses().items():  # the truth, for the picture only
        top.plot(T[1, 3], T[0, 3], "o", label=name)
    top.set(xlabel="y (m)", ylabel="x (m)", title="end effector, from above")
    top.invert_xaxis()
    top.legend(fontsize=7)
    side.plot(np.arange(len(ee)) * env.control_dt, ee[:, 2])
    side.set(xlabel="time (s)", ylabel="height (m)",
             title=f"{result.length}/{len(env.task.subtasks)} subtasks ({result.variant})")
    fig.tight_layout()
    (path.parent / "plots").mkdir(exist_ok=True)
    with atomic_path(path.parent / "plots" / "trajectory.png") as tmp:
        fig.savefig(tmp, format="png", dpi=120)
    plt.close(fig)
    return path


def _noise(a: dict, b: dict) -> float:
    """Two standard errors of the difference of two results' success rates (binomial trials): a smaller
    difference may be the trials' luck."""
    p, q = a["final_success_rate"], b["final_success_rate"]
    return 2 * float(np.sqrt(p * (1 - p) / a["episodes"] + q * (1 - q) / b["episodes"]))


def write_report(summary: dict, results: dict, systems: dict, config: RunConfig, out: Path) -> Path:
    """``report.md`` and ``plots/success.png``: the systems side by side, per subtask."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    subtasks = list(summary["subtasks"])

    def table(names: list[str]) -> list[str]:
        rows = ["| | " + " | ".join(subtasks) + " | Ave. Len. | Succ. Rate |",
                "|---" * (len(subtasks) + 3) + "|"]
        for n in names:
            r = results[n]
            rows.append(f"| {n} | " + " | ".join(str(r["subtasks"][s]) for s in subtasks)
                        + f" | {r['average_length']:.2f} | {r['final_success_rate']:.2f} |")
        return rows

    group = lambda g: [n for n in results if systems[n][0] == g]  # noqa: E731
    full = results["egoshot"]["final_success_rate"]
    beaten = [n for n in group("baseline") if results[n]["final_success_rate"] >= full]
    verdict = (f"The full system does **not** beat: {', '.join(beaten)}." if beaten
               else "The full system beats every baseline.")
    closest = max(group("baseline"), key=lambda n: results[n]["final_success_rate"], default=None)
    if closest and not beaten:
        margin, noise = full - results[closest]["final_success_rate"], _noise(results["egoshot"], results[closest])
        if margin <= noise:
            verdict += (f"\nIts margin over {closest}, {margin:.2f}, is within the trials' noise (two standard "
                        f"errors of the difference, {noise:.2f}).")
    lines = [f"# egoshot run: {config.task}", "",
             f"One synthetic egocentric demo (seed {config.seed}), preset {config.preset}; each system over "
             f"{config.trials} trials (the task's variants in turn) on seeds from "
             f"{EVAL_SEED + 1000 * config.seed}. Counts are trials that completed each subtask in order.", "",
             "## Full system and baselines (as the paper's Table 1)", "", *table(group("system") + group("baseline")),
             "", verdict, ""]
    if not group("fine") and not group("ablation"):
        lines += ["The fine-control comparison (the paper's Table 2) and the ablations (its Table 3) were not run: "
                  "`egoshot run --ablations` adds them (the full preset has them by default).", ""]
    if group("fine"):
        lines += ["## Fine control (as the paper's Table 2): the ensemble's coarse actions refined by", "",
                  *table(group("fine") + ["egoshot"]), ""]
    if group("ablation"):
        lines += ["## Ablations (as the paper's Table 3): the full system without one component", "",
                  *table(["egoshot"] + group("ablation")), ""]
        for n in group("ablation"):
            delta, noise = results[n]["final_success_rate"] - full, _noise(results[n], results["egoshot"])
            verdict = ("does not help here (removing it does not lower success)" if delta >= 0 else "helps"
                       if -delta > noise else f"is not shown to help ({-delta:.2f} better with it, within the "
                       f"trials' noise: two standard errors of the difference, {noise:.2f})")
            lines.append(f"- {n[4:]}: success {results[n]['final_success_rate']:.2f} without it vs {full:.2f} "
                         f"with it: it {verdict}.")
        lines.append("")
    resumed = summary.get("resumed")
    lines += ["## Time", "", *[f"- {k}: {v} s" for k, v in summary["seconds"].items()], "",
              *([f"The total is this invocation's: it resumed a run in which {len(resumed)} stages were done "
                 "(their times, where recorded, are from when they ran).", ""] if resumed else []),
              "![success per subtask](plots/success.png)", "", "![a rollout's path](plots/trajectory.png)", "",
              "That rollout of the full system: `rollout.mp4`.", ""]
    (out / "plots").mkdir(exist_ok=True)
    fig, ax = plt.subplots(figsize=(2 + 1.2 * len(subtasks), 4))
    width = 0.8 / len(results)
    for i, (n, r) in enumerate(results.items()):
        ax.bar(np.arange(len(subtasks)) + i * width, [r["subtasks"][s] / r["episodes"] for s in subtasks], width,
               label=n)
    ax.set_xticks(np.arange(len(subtasks)) + 0.4 - width / 2, subtasks)
    ax.set_ylabel("share of trials")
    ax.set_ylim(0, 1)
    ax.legend(fontsize=6, ncol=2)
    ax.set_title(f"{config.task}: subtasks completed in order")
    fig.tight_layout()
    with atomic_path(out / "plots" / "success.png") as tmp:
        fig.savefig(tmp, format="png", dpi=120)
    plt.close(fig)
    path = out / "report.md"
    with atomic_path(path) as tmp:
        tmp.write_text("\n".join(lines))
    return path
