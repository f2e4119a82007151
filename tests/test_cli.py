"""`evovla eval`: JSON contract on stdout, progress/table on stderr, exit codes, videos."""

from __future__ import annotations

import json

from typer.testing import CliRunner

from evovla_sb3.cli import app

runner = CliRunner()


def _json_line(result) -> dict:
    lines = [line for line in result.stdout.splitlines() if line.strip()]
    return json.loads(lines[-1])


def test_eval_expert_json_contract():
    result = runner.invoke(
        app,
        [
            "eval",
            "--task",
            "stack",
            "--policy",
            "expert",
            "--episodes",
            "2",
            "--seed",
            "5",
            "--json",
        ],
    )
    assert result.exit_code == 0, result.output
    out = _json_line(result)
    assert out["success_rate"] == 1.0
    assert out["num_stages"] == 18
    assert out["stages_completed"] == [18, 18]
    assert len(out["episode_lengths"]) == 2 and all(n <= 400 for n in out["episode_lengths"])
    assert [e["seed"] for e in out["per_episode"]] == [5, 6]
    assert "success rate" in result.stderr  # the summary table goes to stderr


def test_eval_idle_completes_nothing():
    result = runner.invoke(
        app, ["eval", "--task", "stack", "--policy", "idle", "--episodes", "1", "--json"]
    )
    assert result.exit_code == 0, result.output
    out = _json_line(result)
    assert out["success_rate"] == 0.0
    assert out["episode_lengths"] == [400] and out["stages_completed"] == [0]


def test_eval_same_seed_same_result():
    args = ["eval", "--task", "stack", "--policy", "random", "--episodes", "1", "--json"]
    first, second = runner.invoke(app, args), runner.invoke(app, args)
    assert _json_line(first)["per_episode"] == _json_line(second)["per_episode"]


def test_eval_writes_videos(tmp_path):
    result = runner.invoke(
        app,
        [
            "eval",
            "--task",
            "stack",
            "--policy",
            "expert",
            "--episodes",
            "1",
            "--video",
            str(tmp_path),
            "--json",
        ],
    )
    assert result.exit_code == 0, result.output
    videos = sorted(p.name for p in tmp_path.glob("*.mp4"))
    assert videos == ["stack_expert_seed0_third_person.mp4", "stack_expert_seed0_wrist.mp4"]
    assert all(p.stat().st_size > 1000 for p in tmp_path.glob("*.mp4"))


def test_bad_input_exit_code_2():
    unknown = runner.invoke(app, ["eval", "--task", "stacking"])
    assert unknown.exit_code == 2
    assert "stack" in unknown.output and "block_bridge" in unknown.output
    bad_policy = runner.invoke(app, ["eval", "--task", "stack", "--policy", "ppo"])
    assert bad_policy.exit_code == 2 and "expert" in bad_policy.output
    zero = runner.invoke(app, ["eval", "--task", "stack", "--episodes", "0"])
    assert zero.exit_code == 2


def test_version_and_help():
    assert runner.invoke(app, ["--version"]).exit_code == 0
    help_result = runner.invoke(app, ["--help"])
    assert help_result.exit_code == 0 and "eval" in help_result.output
