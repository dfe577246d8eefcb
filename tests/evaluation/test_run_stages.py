"""``egoshot run``'s stages: side by side, each after what it needs, resumed where a run stopped."""

import json

import pytest

from egoshot.errors import UserError
from egoshot.evaluation.run import RunConfig, _plan, _systems, run


@pytest.mark.parametrize("ablations", [True, False])
def test_plan_runs_each_stage_after_what_it_needs(tmp_path, ablations):
    config = RunConfig(ablations=ablations)
    plan = _plan(tmp_path, config)
    order = list(plan)
    for stage, needs in plan.items():
        for need in needs:  # so one job, running the plan in its order, has what each stage needs
            assert order.index(need) < order.index(stage), (stage, need)
    # Each system's trials in two parts, one per job, so that both cores evaluate the last one.
    assert {f"eval {name} ({k}/2)" for name in _systems(tmp_path, config) for k in (1, 2)} <= set(plan)
    assert ("state-only" in plan) == ablations
    groups = {group for group, _, _ in _systems(tmp_path, config).values()}
    assert groups == ({"system", "baseline", "fine", "ablation"} if ablations else {"system", "baseline"})
    # The full system's chain, the longest, is taken first; the baselines fill the other core.
    assert order.index("eval egoshot (2/2)") < order.index("bc")


def test_the_ablations_come_with_the_full_preset_unless_asked():
    assert not RunConfig(preset="quick").ablations and RunConfig(preset="full").ablations
    assert RunConfig(preset="quick", ablations=True).ablations
    assert not RunConfig(preset="full", ablations=False).ablations


def test_a_run_resumes_only_what_is_missing(tmp_path, monkeypatch):
    monkeypatch.setenv("EGOSHOT_CACHE", str(tmp_path / "cache"))  # the smoke members, apart from real ones
    config = RunConfig(task="scale-grape", preset="smoke", trials=1, fine_steps=200, ablations=True, jobs=2)
    out = tmp_path / "run"
    first = run(config, out, progress=False)
    stages = set(_plan(out, config))
    assert stages <= set(first["seconds"])  # every stage ran, each in a process of its own
    assert (out / "report.md").is_file() and (out / "rollout.mp4").stat().st_size > 1000
    assert set(first["ablations"]) == {n for n, (g, _, _) in _systems(out, config).items() if g == "ablation"}
    # The pretrained members joined fine-tuned on the demo, so they are fed the task's progress.
    ensemble = json.loads((out / "bundle" / "ensemble" / "ensemble.json").read_text())
    assert ensemble["members"] == ["pick-place", "articulated", "egocentric"] and not any(ensemble["primitive"])

    assert first["resumed"] == []
    (out / "results" / "behaviour-cloning.json").unlink()
    # The pretrained members are not trained again once fine-tuned, even where the cache lost them.
    monkeypatch.setenv("EGOSHOT_CACHE", str(tmp_path / "empty"))
    again = run(config, out, progress=False)
    assert set(stages) - set(again["resumed"]) == {"eval behaviour cloning", "pretrained pick-place",
                                                   "pretrained articulated"}
    assert not (tmp_path / "empty").exists() or not any((tmp_path / "empty").iterdir())
    assert again["baselines"]["behaviour cloning"]["episodes"] == 1
    # The report keeps each stage's time from when it ran, and says the run was resumed.
    assert again["seconds"]["policy"] == first["seconds"]["policy"]
    assert "it resumed a run in which" in (out / "report.md").read_text()

    # A result the user broke is named, with what to do, instead of a traceback.
    (out / "results" / "behaviour-cloning.json").write_text("{bad")
    with pytest.raises(UserError, match="behaviour-cloning.json cannot be read.*delete it"):
        run(config, out, progress=False)

    # A stage that fails stops the run with its name, and keeps what is done for the next try.
    (out / "results" / "behaviour-cloning.json").unlink()
    (out / "baselines" / "bc" / "bundle.json").write_text("{not json")
    with pytest.raises(UserError, match="stage 'eval behaviour cloning' failed"):
        run(config, out, progress=False)
    assert json.loads((out / "results" / "egoshot.json").read_text())["episodes"] == 1
