"""The command-line contract: subcommands, JSON output, exit code 2 with one line on user errors."""

import json
import subprocess
import sys

import pytest

from egoshot.cli import main
from egoshot.sim import TASKS
from egoshot.video import read_mp4


def run(*args):
    return subprocess.run([sys.executable, "-m", "egoshot.cli", *args], capture_output=True, text=True,
                          timeout=300)


def test_tasks_lists_all_six_with_subtasks(capsys):
    assert main(["tasks", "--json"]) == 0
    info = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert list(info) == list(TASKS)
    assert info["pull-drawer"]["subtasks"] == ["Reach", "Pull", "Leave", "Grab", "Place"]
    assert info["pour-seasoning"]["subtasks"] == ["Grab", "Move", "Pour", "Place"]


@pytest.mark.parametrize("args, message", [
    (["sim", "experts", "--task", "fly-to-moon"], "unknown task"),
    (["sim", "experts", "--task", "scale-grape", "--seed", "-1"], "invalid seed"),
    (["sim", "experts", "--task", "scale-grape", "--seed", "abc"], "invalid seed"),
    (["sim", "experts", "--task", "scale-grape", "--episodes", "0"], "positive integer"),
    (["sim", "render", "--task", "scale-grape", "--out", "/proc/nope/x.mp4"], "cannot"),
])
def test_user_errors_exit_2_with_one_line(args, message):
    r = run(*args)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0] and "Traceback" not in r.stderr


def test_sim_experts_json_follows_the_contract():
    r = run("sim", "experts", "--task", "scale-grape", "--episodes", "2", "--seed", "7", "--robot", "gripper",
            "--json")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout.strip().splitlines()[-1])
    assert out["episodes"] == 2 and len(out["per_episode"]) == 2
    assert list(out["subtasks"]) == ["Pick", "Place"]
    assert 0.0 <= out["final_success_rate"] <= 1.0 and 0.0 <= out["average_length"] <= 2.0
    assert out["aggregated"]["pc_success"] == pytest.approx(100 * out["final_success_rate"])
    assert [e["seed"] for e in out["per_episode"]] == [7, 8]


def test_sim_render_writes_a_video_and_refuses_to_overwrite(tmp_path, capsys):
    out = tmp_path / "clip.mp4"
    assert main(["sim", "render", "--task", "scale-grape", "--seed", "0", "--robot", "gripper",
                 "--size", "160x120", "--out", str(out)]) == 0
    frames = read_mp4(out)
    assert frames.shape[1:] == (120, 3 * 160, 3) and len(frames) > 20  # front | side | wrist
    assert frames.std() > 5  # not a blank image
    assert main(["sim", "render", "--task", "scale-grape", "--seed", "0", "--out", str(out)]) == 2
    assert "--force" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["clip.mp4"]  # no temp files left behind


def test_hands_reports_missing_and_corrupt_images(tmp_path):
    bad = tmp_path / "bad.jpg"
    bad.write_text("not an image")
    for args, message in (([str(tmp_path / "none.jpg")], "no such image"), ([str(bad)], "not a readable image")):
        r = run("hands", *args)
        assert r.returncode == 2 and message in r.stderr.strip().splitlines()[-1]


def test_run_refuses_a_file_and_a_folder_that_is_not_a_run(tmp_path, capsys):
    (tmp_path / "file").write_text("x")
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("the user's")
    for out, message in (("file", "is a file"), ("mine", "holds no egoshot run")):
        assert main(["run", "--task", "scale-grape", "--out", str(tmp_path / out)]) == 2
        assert message in capsys.readouterr().err
    assert (tmp_path / "mine" / "notes.txt").read_text() == "the user's"
