"""The policy bundle: what ``egoshot train`` writes and ``egoshot eval`` runs.

    BUNDLE/
      bundle.json        phases' reference objects, keyposes, coarse step, configs, training log
      objects/NAME.npy   each object's demo cloud in its own frame (found again at execution)
      policy/            config.json + model.safetensors (EMA weights)
      checkpoint/        the latest training state (resume from it with --resume)
      plots/loss.png

The training folder is the bundle itself: checkpoints land in it as training goes, ``bundle.json``
and ``policy/`` only at the end (atomically), so a bundle without ``bundle.json`` is unfinished.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import torch

from egoshot.data.demo import Demo
from egoshot.data.proliferate import COARSE_DT, ProliferationConfig, demo_phases, proliferate
from egoshot.errors import UserError
from egoshot.io import atomic_path, check_writable_folder
from egoshot.policies.bc import BCPolicy
from egoshot.policies.diffusion.configuration import DiffusionConfig
from egoshot.policies.diffusion.modeling import DiffusionPolicy
from egoshot.policies.training import CHECKPOINT, PRESETS, TrainConfig, WindowDataset, train

BUNDLE_FILE = "bundle.json"
POLICY_KINDS = {"diffusion": DiffusionPolicy, "bc": BCPolicy}  # bundle.json's "policy_kind" -> its class


@dataclass
class Bundle:
    policy: DiffusionPolicy
    references: list[str]  # per phase: the object the gripper moves relative to
    clouds: dict[str, np.ndarray]  # name -> (P, 3) in its own frame
    facing: dict[str, np.ndarray] = field(default_factory=dict)  # name -> unit (x, y) toward the hand's start
    keyposes: list[np.ndarray] = field(default_factory=list)  # per event: the gripper's pose then, in the
    #                                                            frame of the phase it ends (references[k])
    coarse_dt: float = COARSE_DT
    meta: dict = field(default_factory=dict)

    @property
    def n_events(self) -> int:
        return len(self.references) - 1

    def references_by_size(self) -> list[str]:
        """The reference objects, largest first (they are found first, so small ones cannot take their place)."""
        names = list(dict.fromkeys(self.references))
        return sorted(names, key=lambda n: -np.ptp(self.clouds[n][:, :2], axis=0).max())

    def save(self, out: Path) -> None:
        out = Path(out)
        (out / "objects").mkdir(parents=True, exist_ok=True)
        for name, cloud in self.clouds.items():
            with atomic_path(out / "objects" / f"{name}.npy") as tmp:
                np.save(tmp, cloud.astype(np.float32))
        self.policy.save(out / "policy", overwrite=True)
        doc = {"format": "egoshot-bundle", "version": 1, "references": self.references,
               "facing": {k: v.tolist() for k, v in self.facing.items()}, "coarse_dt": self.coarse_dt,
               "keyposes": [T.tolist() for T in self.keyposes], **self.meta}
        with atomic_path(out / BUNDLE_FILE) as tmp:
            tmp.write_text(json.dumps(doc, indent=2))

    @classmethod
    def load(cls, path: str | Path) -> "Bundle":
        path = Path(path)
        if not (path / BUNDLE_FILE).is_file():
            unfinished = (path / CHECKPOINT).is_dir()
            what = "an unfinished training (resume it with --resume)" if unfinished else "not a bundle"
            raise UserError(f"{path} is {what}: it has no {BUNDLE_FILE}")
        try:
            doc = json.loads((path / BUNDLE_FILE).read_text())
            if doc.get("format") != "egoshot-bundle" or doc.get("version") != 1:
                raise ValueError(f"format {doc.get('format')!r} version {doc.get('version')!r}")
            clouds = {n: np.load(path / "objects" / f"{n}.npy") for n in dict.fromkeys(doc["references"])}
            keyposes = [np.asarray(T, float).reshape(4, 4) for T in doc["keyposes"]]
            if len(keyposes) != len(doc["references"]) - 1:
                raise ValueError(f"{len(keyposes)} keyposes for {len(doc['references'])} phases")
            facing = {k: np.asarray(v, float) for k, v in doc["facing"].items()}
            coarse_dt = float(doc["coarse_dt"])
        except (ValueError, KeyError, TypeError, AttributeError, OSError) as e:
            raise UserError(f"{path} is a corrupt bundle ({e}): train it again") from None
        meta = {k: v for k, v in doc.items() if k not in ("references", "facing", "coarse_dt", "keyposes")}
        kind = POLICY_KINDS.get(doc.get("policy_kind", "diffusion"))
        if kind is None:
            raise UserError(f"{path} is a corrupt bundle (unknown policy_kind {doc['policy_kind']!r}): "
                            "train it again")
        return cls(policy=kind.load(path / "policy"), references=doc["references"], clouds=clouds,
                   facing=facing, coarse_dt=coarse_dt, keyposes=keyposes, meta=meta)


def bundle_policy_config(encoder: str = "dp3", proliferation: ProliferationConfig | None = None,
                         policy_config: DiffusionConfig | None = None) -> DiffusionConfig:
    """The configuration ``train_bundle`` gives its policy (known before training it)."""
    n_points = (proliferation or ProliferationConfig()).n_points
    return replace(policy_config or DiffusionConfig(), encoder=encoder, n_points=n_points)


def train_bundle(demo_path: str | Path, out: str | Path, preset: str = "quick", seed: int = 0,
                 resume: bool = False, force: bool = False, encoder: str = "dp3",
                 proliferation: ProliferationConfig | None = None, train_config: TrainConfig | None = None,
                 policy_config: DiffusionConfig | None = None, progress: bool = True,
                 policy_kind: str = "diffusion") -> Bundle:
    """Proliferate the demo, train a diffusion policy on it, and write the bundle into ``out``."""
    import shutil

    if preset not in PRESETS:
        raise UserError(f"unknown preset {preset!r}: use one of {', '.join(PRESETS)}")
    out = Path(out)
    if out.exists() and not resume and not force:
        raise UserError(f"{out} already exists: choose another --out, pass --resume to continue its "
                        "training, or --force to start it afresh")
    if resume and not (out / CHECKPOINT).is_dir():
        raise UserError(f"nothing to resume in {out}: it has no {CHECKPOINT}/ (train without --resume)")
    t0 = time.perf_counter()
    demo = Demo.load(demo_path)  # before touching out: a wrong demo path must not cost the old bundle
    prolif = proliferation or ProliferationConfig(seed=seed)
    train_config = replace(train_config or PRESETS[preset], seed=seed)
    phases, episodes = demo_episodes(demo, prolif, progress)
    if out.exists() and not resume:
        if not out.is_dir():
            raise UserError(f"{out} is a file, not a bundle folder: choose another --out")
        shutil.rmtree(out)
    check_writable_folder(out)
    torch.manual_seed(seed)
    policy = POLICY_KINDS[policy_kind](bundle_policy_config(encoder, prolif, policy_config))
    data = WindowDataset(episodes, policy.config.n_obs_steps, policy.config.horizon)
    policy.fit_normalizers(data.points.reshape(-1, 3), data.state, data.action)
    log = train(policy, data, train_config, out, resume=resume, progress=progress)
    bundle = Bundle(policy=policy, references=phases.references, clouds=phases.clouds,
                    facing=phases.facing, coarse_dt=prolif.dt, keyposes=phases.keyposes(),
                    meta={"demo": str(Path(demo_path).resolve()), "policy_kind": policy_kind, "preset": preset,
                          "seed": seed, "task": demo.camera.get("task"), "episodes": len(episodes),
                          "samples": len(data),
                          "proliferation": asdict(prolif), "train": asdict(train_config),
                          "train_seconds": log["seconds"], "total_seconds": time.perf_counter() - t0,
                          "loss": log["loss"]})
    bundle.save(out)
    _plot_loss(log["loss"], out / "plots" / "loss.png")
    return bundle


def demo_episodes(demo: Demo, proliferation: ProliferationConfig, progress: bool = True):
    """The demo's phases and the robot episodes proliferated from it: what a bundle's policy learns."""
    phases = demo_phases(demo, proliferation.dt, proliferation.dwell)
    return phases, proliferate(demo, proliferation, progress=progress, phases=phases)


def _plot_loss(loss: list, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path.parent.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(figsize=(5, 3))
    steps, values = zip(*loss) if loss else ((), ())
    ax.semilogy(steps, values)
    ax.set(xlabel="step", ylabel="loss (EMA of batches)", title="diffusion training")
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=100)
    plt.close(fig)
