"""`evovla deploy --robot sim` on a tiny trained bundle: SR, videos, the intervention log, the tag
watchdog, the unseen-task fine-tuning protocol (Stack -> StackReversed), and input errors."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from conftest import TINY_TRAIN, malicious_copy
from typer.testing import CliRunner

from evovla_sb3.cli import app
from evovla_sb3.deploy.robot import SimRobot

runner = CliRunner()


class ArmWithoutDemos(SimRobot):
    """Stands for a real arm's adapter (any Robot subclass other than 'sim')."""


def _json_line(result) -> dict:
    lines = [line for line in result.stdout.splitlines() if line.strip()]
    return json.loads(lines[-1])


@pytest.fixture(scope="module")
def tiny_bundle(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("deploy")
    config = tmp / "tiny.json"
    config.write_text(json.dumps(TINY_TRAIN))
    args = ["train", "--config", str(config), "--out", str(tmp / "run"), "--cache"]
    result = runner.invoke(app, [*args, str(tmp / "cache")])
    assert result.exit_code == 0, result.output
    return tmp, config, tmp / "run" / "final"


def test_deploy_reports_sr_and_records_videos_and_interventions(tiny_bundle):
    tmp, _, bundle = tiny_bundle
    record = tmp / "record"
    args = ["deploy", "--checkpoint", str(bundle), "--task", "stack", "--episodes", "2"]
    result = runner.invoke(app, [*args, "--record", str(record), "--json"])
    assert result.exit_code == 0, result.output
    out = _json_line(result)
    assert out["episodes"] == 2 and 0.0 <= out["success_rate"] <= 1.0
    assert out["num_stages"] == 18 and len(out["stage_progress"]) == 18
    assert out["robot"] == "sim" and out["tags"] is True
    assert out["tag_detections"] > 0  # POE and the watchdog read the tag camera
    videos = sorted(Path(v).name for v in out["videos"])
    assert videos == [f"episode_{k:03d}_{c}.mp4" for k in (0, 1) for c in ("third_person", "wrist")]
    assert all((record / "videos" / v).stat().st_size > 1000 for v in videos)
    log = record / "interventions.jsonl"
    entries = [json.loads(line) for line in log.read_text().splitlines()] if log.exists() else []
    counts = {}
    for entry in entries:
        counts[entry["kind"]] = counts.get(entry["kind"], 0) + 1
        assert entry["episode"] in (0, 1) and entry["reason"]
    assert counts == out["interventions"]


def test_occluded_tags_stop_every_episode_safely(tiny_bundle):
    tmp, _, bundle = tiny_bundle
    safety = tmp / "safety.toml"
    safety.write_text("max_lost_tag_steps = 10\n")  # the tiny run's episodes are 40 steps
    args = ["deploy", "--checkpoint", str(bundle), "--task", "stack", "--episodes", "2"]
    result = runner.invoke(
        app, [*args, "--occlude-tags-at", "5", "--safety", str(safety), "--json"]
    )
    assert result.exit_code == 0, result.output
    out = _json_line(result)
    assert out["stop_counts"] == {"stop_lost_tags": 2}
    assert out["episode_lengths"] == [15, 15]  # lost from step 5 on, stopped on the 10th
    assert out["success_rate"] == 0.0


def test_unseen_task_protocol_reports_before_and_after(tiny_bundle):
    tmp, config, bundle = tiny_bundle
    out_dir = tmp / "finetune"
    args = ["deploy", "--checkpoint", str(bundle), "--task", "stack_reversed"]
    args += ["--episodes", "1", "--finetune-steps", "32", "--config", str(config)]
    result = runner.invoke(
        app, [*args, "--out", str(out_dir), "--cache", str(tmp / "cache"), "--json"]
    )
    assert result.exit_code == 0, result.output
    out = _json_line(result)
    assert out["task"] == "stack_reversed" and out["steps"] == 32
    assert out["before"]["checkpoint_task"] == "stack"
    assert out["before"]["episodes"] == out["after"]["episodes"] == 1
    report = json.loads((out_dir / "report.json").read_text())
    assert report["task"] == "stack_reversed" and report["steps"] >= 32
    assert report["config"]["n_envs"] == 1  # one robot
    assert (out_dir / "final").is_dir()
    assert Path(out["figure"]).stat().st_size > 1000  # before/after stage progress
    # the new task got its own dictionary and evaluator, from its own demos, rendered in the
    # robot's scene (its tags on the cubes)
    folder = tmp / "cache" / "stack_reversed"
    assert list(folder.glob("*.dictionary.json")) and list(folder.glob("*.pt"))
    from evovla_sb3.data.demos import read_manifest

    (demos,) = [p for p in folder.iterdir() if p.is_dir()]
    assert read_manifest(demos).scene.startswith("TagScene(")


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--robot", "no_such_module:Arm"], "importable"),
        (["--robot", "evovla_sb3.deploy.safety:SafetyMonitor"], "not a subclass"),
        (["--no-tags", "--occlude-tags-at", "3"], "needs tags"),
        (["--safety", "{tmp}/safety_bad.toml"], "workspace: unknown key"),
        (["--safety", "{tmp}/safety_range.toml"], "max_step_translation"),
        (["--safety", "{tmp}/missing.toml"], "does not exist"),
    ],
)
def test_bad_input_exits_2(tiny_bundle, extra, message):
    tmp, _, bundle = tiny_bundle
    (tmp / "safety_bad.toml").write_text("workspace = [0, 0, 0]\n")
    (tmp / "safety_range.toml").write_text("max_step_translation = -1.0\n")
    extra = [e.format(tmp=tmp) for e in extra]
    args = ["deploy", "--checkpoint", str(bundle), "--task", "stack", *extra]
    result = runner.invoke(app, args)
    assert result.exit_code == 2, result.output
    assert message in result.output


@pytest.mark.parametrize("target", ["rng.pt", "shaping_state.pt", "model.zip"])
def test_a_bundle_that_needs_unpickling_is_refused_and_runs_nothing(tiny_bundle, tmp_path, target):
    _, _, bundle = tiny_bundle
    marker = tmp_path / "written_by_the_pickle"
    bad = malicious_copy(bundle, tmp_path / "bad", target, marker)
    for extra in ([], ["--finetune-steps", "8", "--out", str(tmp_path / "ft")]):
        args = ["deploy", "--checkpoint", str(bad), "--task", "stack", "--episodes", "1"]
        result = runner.invoke(app, [*args, *extra])
        assert result.exit_code == 2, result.output
        lines = result.stderr.strip().splitlines()
        assert len(lines) == 1 and str(bad / target) in lines[0], result.stderr
        assert "--trust-pickle" in lines[0] and "evovla bundle upgrade" in lines[0]
        assert not marker.exists() and not (tmp_path / "ft").exists()


def test_not_a_bundle_and_an_occupied_out_exit_2(tiny_bundle, tmp_path):
    tmp, _, bundle = tiny_bundle
    result = runner.invoke(app, ["deploy", "--checkpoint", str(tmp_path), "--task", "stack"])
    assert result.exit_code == 2, result.output
    args = ["deploy", "--checkpoint", str(bundle), "--task", "stack", "--finetune-steps", "8"]
    result = runner.invoke(app, [*args, "--out", str(tmp / "run")])  # holds the training run
    assert result.exit_code == 2 and "--resume" in result.output, result.output


def test_init_from_a_policy_of_another_shape_is_refused_before_any_work(tiny_bundle, tmp_path):
    from evovla_sb3.training.config import config_from_dict
    from evovla_sb3.training.pipeline import TrainInputError, run_training

    tmp, _, bundle = tiny_bundle
    config = config_from_dict({**TINY_TRAIN, "features_dim": 64}, "test")
    with pytest.raises(TrainInputError, match="features_dim = 32"):
        run_training(config, tmp_path / "run", tmp / "cache", init_from=bundle)
    assert not (tmp_path / "run").exists()


def test_without_tags_poe_reads_the_simulator(tiny_bundle):
    _, _, bundle = tiny_bundle
    args = ["deploy", "--checkpoint", str(bundle), "--task", "stack", "--episodes", "1"]
    result = runner.invoke(app, [*args, "--no-tags", "--json"])
    assert result.exit_code == 0, result.output
    out = _json_line(result)
    assert out["tags"] is False and out["tag_detections"] == 0 and out["episodes"] == 1
    assert out["intervention_log"] is None and "stop_lost_tags" not in out["stop_counts"]


def test_finetuning_another_robot_needs_its_own_demos(tiny_bundle, tmp_path):
    _, _, bundle = tiny_bundle
    args = ["deploy", "--checkpoint", str(bundle), "--task", "stack_reversed"]
    args += ["--robot", "test_deploy_cli:ArmWithoutDemos", "--finetune-steps", "8"]
    result = runner.invoke(app, [*args, "--out", str(tmp_path / "ft")])
    assert result.exit_code == 2, result.output
    assert "--demos DIR" in result.output and not (tmp_path / "ft").exists()
