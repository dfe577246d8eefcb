"""``egoshot run``: the whole flow on one task, from a synthetic egocentric recording to a report.

Stages, each written into ``out`` and skipped when its output is already there (so an interrupted run
resumes where it stopped; the training inside a stage resumes from its checkpoint):

1. ``recording/``  an egocentric RGB-D recording of a human hand doing the task (``synthesize``);
2. ``demo/``       the object-relative demo extracted from it, with the simulated hand detector;
3. ``bundle/``     the egocentric diffusion policy on the proliferated demo, its ensemble with the
                   pretrained policies (``bundle/ensemble``) and its SAC fine controller (``bundle/fine``);
4. ``baselines/``  a behaviour-cloning policy and a state-only policy on the same demo;
5. ``results/``    every system evaluated with the paper's protocol -- 40 trials, the task's object
                   variants in turn (pull-drawer 4 x 10, open-box and pour-seasoning 2 x 20) -- on
                   seeds from ``EVAL_SEED + 1000 * seed``, never used in development or training;
6. ``report.md``   the tables (systems and baselines as the paper's Table 1, the fine controllers as
                   its Table 2, the ablations as its Table 3), ``plots/`` and ``rollout.mp4``.
"""

from __future__ import annotations

import functools
import json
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
    ablations: bool = True
    jobs: int = 2  # systems evaluated at once, each in a process of its own (one per core)


def _stage(name: str, progress: bool) -> None:
    if progress:
        print(f"[{time.strftime('%H:%M:%S')}] {name}", flush=True)


def run(config: RunConfig, out: str | Path, force: bool = False, progress: bool = True) -> dict:
    """Run every stage (see the module docstring); returns the evaluation JSON of the full system with
    each baseline's under ``baselines`` and each ablation's under ``ablations``."""
    import torch

    from egoshot.control.executor import CoarseExecutor
    from egoshot.data.extract import ExtractConfig, extract, write_demo
    from egoshot.ensemble.build import build_ensemble, load_ensemble
    from egoshot.ensemble.morphology import MorphologyConfig
    from egoshot.policies.bundle import Bundle, train_bundle
    from egoshot.refine.fine import FineConfig, train_fine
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
    times = {}

    def timed(name, fn, *args):
        t = time.perf_counter()
        result = fn(*args)
        times[name] = round(time.perf_counter() - t, 1)
        return result

    rec, demo_path, bundle_path = out / "recording", out / "demo", out / "bundle"
    if not (rec / "camera.json").is_file():
        _stage("synthesising the egocentric recording", progress)
        timed("synth", lambda: synthesize(SynthConfig(task=config.task, seed=config.seed), rec, force=True,
                                          progress=progress))
    if not (demo_path / "demo.json").is_file():
        _stage("extracting the demo", progress)
        demo = timed("extract", lambda: extract(rec, ExtractConfig(hands="simulated", seed=config.seed),
                                                progress=progress))
        write_demo(demo, rec, demo_path, force=True)

    def trained(path: Path, **kwargs) -> Bundle:
        if (path / "bundle.json").is_file():
            return Bundle.load(path)
        _stage(f"training {path.relative_to(out)}", progress)
        resume = (path / "checkpoint").is_dir()
        return timed(f"train {path.name}", lambda: train_bundle(
            demo_path, path, preset=config.preset, seed=config.seed, resume=resume, force=not resume,
            progress=progress, **kwargs))

    bundle = trained(bundle_path)
    if (bundle_path / "ensemble" / "ensemble.json").is_file():
        ensemble = load_ensemble(bundle, bundle_path)
    else:
        _stage("building the ensemble (pretrained policies are trained once, then cached)", progress)
        smoke = config.preset == "smoke"
        ensemble = timed("ensemble", lambda: build_ensemble(
            bundle, bundle_path, progress=progress, preset=config.preset, demos_per_kind=2 if smoke else 20,
            morphology=MorphologyConfig(steps=20) if smoke else MorphologyConfig()))
    fine_path = bundle_path / "fine"
    if not (fine_path / "fine.json").is_file():
        _stage("training the SAC fine controller", progress)
        torch.set_num_threads(1)  # SAC's small networks: one thread is faster here
        coarse = CoarseExecutor(bundle, seed=config.seed, policy=ensemble)
        env = make(config.task, robot="panda")
        fine = timed("fine", lambda: train_fine(env, coarse, FineConfig(steps=config.fine_steps, seed=config.seed),
                                                progress=progress))
        env.close()
        fine.save(fine_path, overwrite=True)
    trained(out / "baselines" / "bc", policy_kind="bc")

    if config.ablations:
        trained(out / "baselines" / "state-only", encoder="none")
    systems = _systems(out, config)
    todo = [n for n in systems if not (out / "results" / f"{_slug(n)}.json").is_file()]
    results = {}
    if todo:
        _stage(f"evaluating {', '.join(todo)} ({config.trials} trials each, {min(config.jobs, len(todo))} at "
               "a time)", progress)
        t = time.perf_counter()
        if config.jobs > 1 and len(todo) > 1:
            import multiprocessing
            from concurrent.futures import ProcessPoolExecutor, as_completed

            from tqdm import tqdm

            # Fresh processes (spawn): a forked one would inherit the renderer's GL context and torch's threads.
            with ProcessPoolExecutor(min(config.jobs, len(todo)), multiprocessing.get_context("spawn")) as pool:
                jobs = [pool.submit(_evaluate_system, str(out), config, name, False) for name in todo]
                for job in tqdm(as_completed(jobs), total=len(jobs), desc="systems evaluated", unit="system",
                                disable=None if progress else True):
                    job.result()
        else:
            for name in todo:
                _evaluate_system(str(out), config, name, progress)
        times["eval"] = round(time.perf_counter() - t, 1)
    for name in systems:
        results[name] = json.loads((out / "results" / f"{_slug(name)}.json").read_text())
        times[f"eval {name}"] = round(results[name]["aggregated"]["eval_s"], 1)
    _stage("writing the report", progress)
    env = make(config.task, robot="panda")
    video = _rollout_video(env, systems["egoshot"][1](), config, out / "rollout.mp4")
    env.close()
    summary = {**results["egoshot"],
               "baselines": {n: r for n, r in results.items() if systems[n][0] == "baseline"},
               "fine_control": {n: r for n, r in results.items() if systems[n][0] == "fine"},
               "ablations": {n: r for n, r in results.items() if systems[n][0] == "ablation"},
               "seconds": {**times, "total": round(time.perf_counter() - t0, 1)}, "video": str(video)}
    write_report(summary, results, systems, config, out)
    with atomic_path(out / "summary.json") as tmp:
        tmp.write_text(json.dumps(summary))
    return summary


def _slug(name: str) -> str:
    return "".join(c if c.isalnum() else "-" for c in name.lower()).strip("-")


@functools.lru_cache(maxsize=1)  # a worker evaluating several systems loads them once
def _systems(out: Path, config: RunConfig) -> dict:
    """name -> (group, executor factory): the full system, the baselines, the fine controllers
    compared and the ablations, from what the stages saved in ``out``."""
    from egoshot.control.executor import CoarseExecutor
    from egoshot.ensemble.build import load_ensemble
    from egoshot.policies.bundle import Bundle
    from egoshot.policies.keypose import KeyposePolicy
    from egoshot.refine.fine import FineController, ProportionalFine

    bundle_path = out / "bundle"
    bundle = Bundle.load(bundle_path)
    ensemble, fine = load_ensemble(bundle, bundle_path), FineController.load(bundle_path / "fine")
    bc = Bundle.load(out / "baselines" / "bc")
    seed = config.seed
    systems = {
        "egoshot": ("system", lambda: CoarseExecutor(bundle, seed=seed, policy=ensemble, fine=fine)),
        "single egocentric DP": ("baseline", lambda: CoarseExecutor(bundle, seed=seed)),
        "behaviour cloning": ("baseline", lambda: CoarseExecutor(bc, seed=seed)),
        "classical control": ("baseline", lambda: CoarseExecutor(bundle, policy=KeyposePolicy(bundle))),
        "fine: none": ("fine", lambda: CoarseExecutor(bundle, seed=seed, policy=ensemble)),
        "fine: classical": ("fine", lambda: CoarseExecutor(bundle, seed=seed, policy=ensemble,
                                                           fine=ProportionalFine())),
    }
    if config.ablations:
        state_only = Bundle.load(out / "baselines" / "state-only")
        wide = FineController(fine.model, fine.config, radius=UNCONSTRAINED)
        systems.update({
            "w/o point cloud": ("ablation", lambda: CoarseExecutor(state_only, seed=seed, fine=fine)),
            "w/o bagging": ("ablation", lambda: CoarseExecutor(bundle, seed=seed, fine=fine)),
            "w/o keyframes": ("ablation", lambda: CoarseExecutor(bundle, seed=seed, policy=ensemble, fine=fine,
                                                                 keyframes=False)),
            "w/o action-space constraint": ("ablation", lambda: CoarseExecutor(bundle, seed=seed, policy=ensemble,
                                                                               fine=wide)),
        })
    return systems


def _evaluate_system(out: str, config: RunConfig, name: str, progress: bool) -> None:
    """Evaluate one system over the protocol's trials into ``results/<name>.json``; in a worker
    process of its own, or in the run's."""
    import torch

    from egoshot.evaluation import evaluate
    from egoshot.sim import make

    torch.set_num_threads(1)  # one trial's small batches: one thread each, a process per core
    group, factory = _systems(Path(out), config)[name]
    env = make(config.task, robot="panda")
    summary = evaluate(env, factory(), config.trials, EVAL_SEED + 1000 * config.seed, progress=progress,
                       variants=list(env.task.variants))
    env.close()
    path = Path(out) / "results" / f"{_slug(name)}.json"
    path.parent.mkdir(exist_ok=True)
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps({**summary, "policy": name, "group": group}))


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
    lines = [f"# egoshot run: {config.task}", "",
             f"One synthetic egocentric demo (seed {config.seed}), preset {config.preset}; each system over "
             f"{config.trials} trials (the task's variants in turn) on seeds from "
             f"{EVAL_SEED + 1000 * config.seed}. Counts are trials that completed each subtask in order.", "",
             "## Full system and baselines (as the paper's Table 1)", "", *table(group("system") + group("baseline")),
             "", ("The full system beats every baseline." if not beaten else
                  f"The full system does **not** beat: {', '.join(beaten)}."), ""]
    if group("fine"):
        lines += ["## Fine control (as the paper's Table 2): the ensemble's coarse actions refined by", "",
                  *table(group("fine") + ["egoshot"]), ""]
    if group("ablation"):
        lines += ["## Ablations (as the paper's Table 3): the full system without one component", "",
                  *table(["egoshot"] + group("ablation")), ""]
        for n in group("ablation"):
            delta = results[n]["final_success_rate"] - full
            verdict = "helps" if delta < 0 else "does not help here (removing it does not lower success)"
            lines.append(f"- {n[4:]}: success {results[n]['final_success_rate']:.2f} without it vs {full:.2f} "
                         f"with it: it {verdict}.")
        lines.append("")
    lines += ["## Time", "", *[f"- {k}: {v} s" for k, v in summary["seconds"].items()], "",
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
