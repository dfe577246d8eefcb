"""The run's report: the paper's tables, honest verdicts, the plot."""

from egoshot.evaluation.run import RunConfig, write_report


def _result(name, group, counts, success, length):
    return {"policy": name, "group": group, "episodes": 10, "subtasks": dict(zip(("Grab", "Place"), counts)),
            "final_success_rate": success, "average_length": length}


def test_report_has_the_tables_and_says_what_helps(tmp_path):
    results = {"egoshot": _result("egoshot", "system", (9, 7), 0.7, 1.6),
               "classical control": _result("classical control", "baseline", (9, 8), 0.8, 1.7),
               "behaviour cloning": _result("behaviour cloning", "baseline", (5, 2), 0.2, 0.7),
               "fine: none": _result("fine: none", "fine", (8, 5), 0.5, 1.3),
               "w/o bagging": _result("w/o bagging", "ablation", (9, 6), 0.6, 1.5),
               "w/o point cloud": _result("w/o point cloud", "ablation", (4, 1), 0.1, 0.5),
               "w/o keyframes": _result("w/o keyframes", "ablation", (9, 8), 0.8, 1.7)}
    systems = {n: (r["group"], None) for n, r in results.items()}
    summary = {**results["egoshot"], "seconds": {"total": 12.0}}
    text = write_report(summary, results, systems, RunConfig(task="scale-grape", trials=10), tmp_path).read_text()
    assert "| egoshot | 9 | 7 | 1.60 | 0.70 |" in text and "| classical control | 9 | 8 | 1.70 | 0.80 |" in text
    assert "does **not** beat: classical control" in text
    # A difference of one trial in ten is not called help; one of six in ten is.
    assert ("- bagging: success 0.60 without it vs 0.70 with it: it is not shown to help (0.10 better with it, "
            "within the trials' noise: two standard errors of the difference, 0.42)") in text
    assert "- point cloud: success 0.10 without it vs 0.70 with it: it helps." in text
    assert "- keyframes: success 0.80 without it vs 0.70 with it: it does not help here" in text
    assert "were not run" not in text
    assert (tmp_path / "plots" / "success.png").stat().st_size > 1000


def test_a_win_within_the_noise_is_said_to_be(tmp_path):
    results = {"egoshot": _result("egoshot", "system", (9, 7), 0.7, 1.6),
               "single egocentric DP": _result("single egocentric DP", "baseline", (9, 6), 0.6, 1.5),
               "classical control": _result("classical control", "baseline", (2, 0), 0.0, 0.2)}
    systems = {n: (r["group"], None) for n, r in results.items()}
    summary = {**results["egoshot"], "seconds": {"total": 12.0}}
    text = write_report(summary, results, systems, RunConfig(task="scale-grape", trials=10), tmp_path).read_text()
    assert "The full system beats every baseline." in text
    assert "were not run: `egoshot run --ablations` adds them" in text  # this report has no Table 2 or 3
    assert "Its margin over single egocentric DP, 0.10, is within the trials' noise" in text
