"""A bundle's ensemble: its egocentric policy and the policies pretrained on simulated primitives, each
with a morphology prototype, and the morphology encoder trained on all their objects.

Members: one policy per group of primitives (``PRETRAINED_GROUPS``, trained once and cached, see
``egoshot.policies.pretrained``), each fine-tuned on the demo's proliferation (``finetune_member``: the
core paper's appendix, "Simulation Data", has the primitives bootstrap a policy before it is fine-tuned
on the one demo), and the bundle's own, trained on the demo alone.  A member's prototype is the
normalised mean embedding of the objects of its prior: a pretrained member's demos' interactive objects
(the distractors and pads standing by are in its scenes, but never its observation), or the demo's
objects, one prototype each.  The encoder learns from every object in the scenes.
Saved inside the bundle as ``ensemble/`` (``ensemble.json``, ``morphology/``, ``members/<name>/``), so
that a bundle carries everything it runs with.
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from egoshot.data.demo import Demo
from egoshot.ensemble.bagging import Ensemble
from egoshot.ensemble.morphology import MorphologyConfig, MorphologyEncoder, train_morphology
from egoshot.errors import UserError
from egoshot.io import atomic_folder
from egoshot.policies.diffusion.modeling import DiffusionConfig, DiffusionPolicy
from egoshot.policies.pretrained import PretrainConfig, pretrained_folder, pretrained_policy
from egoshot.policies.training import CHECKPOINT, PRESETS, WindowDataset, train

PRETRAINED_GROUPS = {"pick-place": ("reach", "grasp", "place"), "articulated": ("pull", "rotate")}
EGOCENTRIC = "egocentric"
FOLDER = "ensemble"
FINETUNE_LR = 3e-4  # a prior adapted, not a policy learnt afresh (1e-3)


def _prototype(encoder: MorphologyEncoder, clouds: list[np.ndarray]) -> torch.Tensor:
    return F.normalize(encoder.embed(clouds).mean(dim=0), dim=0)


def member_configs(policy: DiffusionConfig, preset: str = "quick",
                   demos_per_kind: int = PretrainConfig.demos_per_kind,
                   groups: dict[str, tuple[str, ...]] = PRETRAINED_GROUPS) -> dict[str, PretrainConfig]:
    """The pretrained members of an ensemble whose egocentric policy is configured as ``policy``: they
    share its architecture, and are trained with the training ``preset``."""
    return {name: PretrainConfig(kinds=kinds, policy=policy, train=PRESETS[preset], demos_per_kind=demos_per_kind)
            for name, kinds in groups.items()}


def finetune_member(config: PretrainConfig, demo: Demo, out: str | Path, preset: str = "quick", seed: int = 0,
                    cache: Path | None = None, progress: bool = False) -> DiffusionPolicy:
    """``config``'s pretrained policy fine-tuned on ``demo``'s proliferation (the bundle's) for half the
    ``preset``'s steps, into ``out/policy``; an interrupted fine-tuning resumes from ``out/checkpoint``.
    Fed the task's states from then on, not a primitive's (see ``egoshot.ensemble.bagging``)."""
    from egoshot.data.proliferate import ProliferationConfig
    from egoshot.policies.bundle import demo_episodes

    out = Path(out)
    policy = pretrained_policy(config, cache, progress)
    _, episodes = demo_episodes(demo, ProliferationConfig(seed=seed), progress)
    data = WindowDataset(episodes, policy.config.n_obs_steps, policy.config.horizon)
    policy.fit_normalizers(data.points.reshape(-1, 3), data.state, data.action)  # the demo's ranges
    steps = PRESETS[preset].steps
    train_config = replace(PRESETS[preset], steps=steps // 2, lr=FINETUNE_LR, warmup_steps=steps // 60, seed=seed)
    torch.manual_seed(seed)
    train(policy, data, train_config, out, resume=(out / CHECKPOINT / "training.pt").is_file(), progress=progress)
    policy.save(out / "policy", overwrite=True)
    return policy


def build_ensemble(bundle, bundle_path: str | Path, cache: Path | None = None,
                   morphology: MorphologyConfig = MorphologyConfig(), progress: bool = False,
                   groups: dict[str, tuple[str, ...]] = PRETRAINED_GROUPS, preset: str = "quick",
                   demos_per_kind: int = PretrainConfig.demos_per_kind,
                   finetuned: dict[str, DiffusionPolicy] | None = None) -> Ensemble:
    """Train (or load from the cache) the pretrained members (with the training ``preset``) and the
    morphology encoder, and save the ensemble into ``bundle_path/ensemble``; a member in ``finetuned``
    (``finetune_member``'s) stands in for its pretrained policy."""
    members, member_clouds, pool = {}, {}, []
    finetuned = finetuned or {}
    for name, config in member_configs(bundle.policy.config, preset, demos_per_kind, groups).items():
        members[name] = finetuned[name] if name in finetuned else pretrained_policy(config, cache, progress)
        scenes = [Demo.load(d).clouds for d in sorted((pretrained_folder(config, cache) / "data").iterdir())]
        member_clouds[name] = [clouds["object"] for clouds in scenes]  # a primitive's one reference object
        pool += [c for clouds in scenes for c in clouds.values()]
    members[EGOCENTRIC], member_clouds[EGOCENTRIC] = bundle.policy, list(bundle.clouds.values())
    pool += member_clouds[EGOCENTRIC]
    encoder, losses = train_morphology(pool, morphology, progress=progress)
    # A pretrained member: one prototype, of its many primitive objects; the egocentric one: one per object.
    groups_of = {n: [[c] for c in member_clouds[n]] if n == EGOCENTRIC else [member_clouds[n]] for n in members}
    owners = [m for m, n in enumerate(members) for _ in groups_of[n]]
    prototypes = torch.stack([_prototype(encoder, g) for n in members for g in groups_of[n]])
    primitive = [n != EGOCENTRIC and n not in finetuned for n in members]  # fed a primitive's progress
    with atomic_folder(Path(bundle_path) / FOLDER, force=True) as tmp:
        encoder.save(tmp / "morphology")
        for name, policy in members.items():
            if name != EGOCENTRIC:
                policy.save(tmp / "members" / name)
        (tmp / "ensemble.json").write_text(json.dumps({
            "members": list(members), "prototypes": prototypes.tolist(), "owners": owners, "primitive": primitive,
            "morphology_loss": [losses[0], losses[-1]], "objects": {n: len(c) for n, c in member_clouds.items()}},
            indent=2))
    return Ensemble(list(members.values()), prototypes, encoder, names=list(members), owners=owners,
                    primitive=primitive)


def load_ensemble(bundle, bundle_path: str | Path) -> Ensemble:
    folder = Path(bundle_path) / FOLDER
    if not (folder / "ensemble.json").is_file():
        raise UserError(f"{bundle_path} has no ensemble: `egoshot run` builds one into its bundle")
    try:
        doc = json.loads((folder / "ensemble.json").read_text())
        policies = [bundle.policy if n == EGOCENTRIC else DiffusionPolicy.load(folder / "members" / n)
                    for n in doc["members"]]
        return Ensemble(policies, torch.tensor(doc["prototypes"]), MorphologyEncoder.load(folder / "morphology"),
                        names=doc["members"], owners=doc.get("owners"),
                        primitive=doc.get("primitive", [n != EGOCENTRIC for n in doc["members"]]))
    except (ValueError, KeyError, OSError) as e:
        raise UserError(f"{folder} is a corrupt ensemble ({e}): delete it, and `egoshot run` on that run "
                        "folder builds it again") from None
