"""`evovla train` end to end on tiny sizes, `evovla eval --policy BUNDLE`, input errors, resume.

One module-scoped run (32x32 images, 2 demos, 64 PPO steps, 40-step episodes) in a temporary
cache feeds the tests of its outputs (SIGKILL and --resume of every phase: test_kill_safety.py).
Images are 32 px, not 16: Minari stores 16x16 uint8 frames as ragged object arrays (measured
here), which the demo loaders cannot read back.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import TINY_TRAIN, legacy_copy, malicious_copy
from typer.testing import CliRunner

from evovla_sb3.cli import app
from evovla_sb3.stages.offline import discovery_fingerprint
from evovla_sb3.training.bundle import load_bundle
from evovla_sb3.training.checkpoints import latest_bundle

runner = CliRunner()

TINY = TINY_TRAIN


def _json_line(result) -> dict:
    lines = [line for line in result.stdout.splitlines() if line.strip()]
    return json.loads(lines[-1])


def _config(tmp: Path, name: str, **changes) -> Path:
    path = tmp / f"{name}.json"
    path.write_text(json.dumps({**TINY, **changes}))
    return path


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("train")
    cache, out = tmp / "cache", tmp / "run"
    args = ["train", "--config", str(_config(tmp, "tiny")), "--out", str(out), "--cache"]
    result = runner.invoke(app, [*args, str(cache), "--json"])
    assert result.exit_code == 0, result.output
    return tmp, cache, out, _json_line(result)


def test_train_writes_report_figures_and_bundles(tiny_run):
    _, cache, out, printed = tiny_run
    report = json.loads((out / "report.json").read_text())
    assert report["steps"] >= 64 and printed["steps"] == report["steps"]
    assert report["final"]["episodes"] == 2
    lo, hi = report["final"]["success_rate_ci95"]
    assert 0 <= lo <= report["final"]["success_rate"] <= hi <= 1
    assert report["bc_only"]["episodes"] == 2  # evaluated right after BC, before PPO
    assert report["final"]["hr_evaluator"] == "run"  # the default: the run's own evaluator
    assert report["learning_curve"][0]["step"] == 0
    assert [r["step"] for r in report["reward_terms"]] == [32, 64]
    assert {"reward_stage", "reward_curiosity", "reward_intrinsic"} <= set(
        report["reward_terms"][0]
    )
    assert set(report["wall_time_s"]) >= {"prepare_demos", "bc", "ppo", "eval"}
    assert report["sample_efficiency"]["steps"] is not None or (
        report["sample_efficiency"]["text"] == f"not reached by {report['steps']}"
    )
    # the same terms per tracker stage: every PPO step counted in exactly one stage
    by_stage = report["reward_terms_by_stage"]
    assert sum(row["steps"] for row in by_stage.values()) == report["steps"]
    assert all("reward_stage" in row for row in by_stage.values())
    assert isinstance(report["reward_warnings"], list)
    names = ("learning_curve.png", "reward_terms.png", "reward_terms_by_stage.png", "wall_time.png")
    for name in names:
        assert (out / name).stat().st_size > 1000
    assert any((out / "tb").rglob("events.out.tfevents.*"))
    # the periodic evaluations in SB3 EvalCallback's layout (rl-zoo3's plots read it)
    with np.load(out / "evaluations.npz") as ev:
        steps, returns, successes = ev["timesteps"], ev["results"], ev["successes"]
        assert list(steps) == [e["step"] for e in report["learning_curve"]]
        assert returns.shape == successes.shape == ev["ep_lengths"].shape == (len(steps), 2)
        assert 0 < ev["ep_lengths"].min() and ev["ep_lengths"].max() <= TINY["max_episode_steps"]
        # the sparse task reward: 1.0 exactly for the successful episodes
        np.testing.assert_array_equal(returns, successes.astype(float))
        np.testing.assert_array_equal(
            successes.mean(1), [e["success_rate"] for e in report["learning_curve"]]
        )
    bundle = load_bundle(out / "final")
    assert bundle.step == report["steps"] and bundle.task == "stack"
    assert latest_bundle(out / "checkpoints").name == f"step_{report['steps']:08d}"
    # the cache holds the prepared inputs for the next run
    assert len(list((cache / "stack").glob("*.evaluator-*.pt"))) == 1
    (dictionary,) = (cache / "stack").glob("*.dictionary.json")
    # keyed by the discovery's sources: changed event detection or wording rediscovers
    assert f"discovery{discovery_fingerprint()}" in dictionary.name


def test_eval_records_videos_of_a_bundle(tiny_run, tmp_path):
    _, _, out, _ = tiny_run
    args = ["eval", "--policy", str(out / "final"), "--task", "stack", "--episodes", "2"]
    result = runner.invoke(app, [*args, "--seed", "5", "--video", str(tmp_path), "--json"])
    assert result.exit_code == 0, result.output
    got = _json_line(result)
    names = sorted(Path(p).name for p in got["videos"])
    assert names == [f"episode_seed{s}_{c}.mp4" for s in (5, 6) for c in ("third_person", "wrist")]
    import imageio.v2 as imageio

    for path in got["videos"]:
        frames = imageio.mimread(path)
        episode = 0 if "seed5" in path else 1
        # the reset frame and one per step, but the last (the env reset on it)
        assert len(frames) == got["episode_lengths"][episode]
        assert frames[0].shape == (256, 256, 3)


def test_eval_with_the_bundle(tiny_run):
    _, _, out, _ = tiny_run
    args = ["eval", "--policy", str(out / "final"), "--task", "stack", "--episodes", "2"]
    result = runner.invoke(app, [*args, "--seed", "3", "--json"])
    assert result.exit_code == 0, result.output
    got = _json_line(result)
    assert got["episodes"] == 2 and got["num_stages"] == 18
    assert len(got["stage_progress"]) == 18 and all(0 <= p <= 1 for p in got["stage_progress"])
    assert got["hr_stage_map"] in ("iou", "identity")
    assert got["hr"] is None or 0 <= got["hr"] <= 1
    assert got["hr_steps"] == sum(got["episode_lengths"])
    assert "text" in got["sample_efficiency"]
    assert all(n <= 40 for n in got["episode_lengths"])  # the bundle's episode cap is rebuilt


def test_eval_bundle_of_another_task_exits_2(tiny_run):
    _, _, out, _ = tiny_run
    args = ["eval", "--policy", str(out / "final"), "--task", "jujube_cup", "--json"]
    result = runner.invoke(app, args)
    assert result.exit_code == 2
    assert "checkpoint for task 'stack', not 'jujube_cup'" in result.stderr
    assert result.stdout.strip() == ""


@pytest.mark.parametrize("target", ["rng.pt", "shaping_state.pt", "model.zip"])
def test_eval_refuses_a_bundle_that_needs_unpickling_and_runs_nothing(tiny_run, tmp_path, target):
    _, _, out, _ = tiny_run
    marker = tmp_path / "written_by_the_pickle"
    bad = malicious_copy(out / "final", tmp_path / "bad", target, marker)
    result = runner.invoke(app, ["eval", "--policy", str(bad), "--task", "stack", "--json"])
    assert result.exit_code == 2, result.output
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and str(bad / target) in lines[0]
    assert "--trust-pickle" in lines[0] and "evovla bundle upgrade" in lines[0]
    assert result.stdout.strip() == "" and not marker.exists()


def test_old_bundles_eval_with_trust_pickle_and_bundle_upgrade_converts_them(tiny_run, tmp_path):
    _, _, out, _ = tiny_run
    old = legacy_copy(out / "final", tmp_path / "old")
    args = ["eval", "--task", "stack", "--episodes", "1", "--seed", "4", "--json", "--policy"]
    result = runner.invoke(app, [*args, str(old)])
    assert result.exit_code == 2 and "written before safe bundles" in result.stderr
    assert f"evovla bundle upgrade {old}" in result.stderr
    result = runner.invoke(app, [*args, str(old), "--trust-pickle"])
    assert result.exit_code == 0, result.output
    assert "warning: --trust-pickle" in result.stderr
    trusted = _json_line(result)
    new = tmp_path / "new"
    result = runner.invoke(app, ["bundle", "upgrade", str(old), "--out", str(new), "--json"])
    assert result.exit_code == 0, result.output
    assert "you trust this bundle by running this command" in result.stderr
    assert _json_line(result)["bundles"] == [
        {"bundle": str(new), "upgraded": True, "from": str(old)}
    ]
    result = runner.invoke(app, [*args, str(new)])
    assert result.exit_code == 0, result.output
    assert "warning" not in result.stderr
    got = _json_line(result)
    assert got["episode_returns"] == trusted["episode_returns"]
    assert got["episode_lengths"] == trusted["episode_lengths"]
    result = runner.invoke(app, ["bundle", "upgrade", str(new)])
    assert result.exit_code == 0 and "already a safe bundle" in result.stderr


def test_resume_of_a_run_with_old_bundles_after_bundle_upgrade(tiny_run, tmp_path):
    tmp, cache, out, report = tiny_run
    run = tmp_path / "run"
    latest = latest_bundle(out / "checkpoints")
    legacy_copy(latest, run / "checkpoints" / latest.name)
    args = ["train", "--config", str(_config(tmp, "tiny")), "--out", str(run), "--cache"]
    args += [str(cache), "--resume", "--json"]
    result = runner.invoke(app, args)
    assert result.exit_code == 2 and "evovla bundle upgrade" in result.stderr, result.output
    result = runner.invoke(app, ["bundle", "upgrade", str(run)])  # a run folder: its bundles
    assert result.exit_code == 0, result.output
    assert not load_bundle(run / "checkpoints" / latest.name).unpickled
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    assert _json_line(result)["steps"] == report["steps"]


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"n_step": 3}, "unknown key(s) ['n_step']"),
        ({"demos": 0}, "demos = 0 is out of range"),
        ({"demos_dir": "/nonexistent/demos"}, "does not exist"),
    ],
)
def test_bad_input_exits_2_before_any_work(tmp_path, changes, message):
    cache, out = tmp_path / "cache", tmp_path / "run"
    config = _config(tmp_path, "bad", **changes)
    args = ["train", "--config", str(config), "--out", str(out), "--cache", str(cache)]
    started = time.perf_counter()
    result = runner.invoke(app, args)
    assert result.exit_code == 2, result.output
    assert message in result.stderr
    assert not cache.exists() and not out.exists()  # nothing was prepared or written
    assert time.perf_counter() - started < 10


def test_resume_errors_exit_2(tiny_run, tmp_path):
    tmp, cache, out, _ = tiny_run
    nothing = ["train", "--config", str(_config(tmp, "tiny")), "--out", str(tmp_path / "new")]
    result = runner.invoke(app, [*nothing, "--cache", str(cache), "--resume"])
    assert result.exit_code == 2 and "holds no complete checkpoint bundle" in result.stderr
    other = _config(tmp_path, "other", image_size=48)
    args = ["train", "--config", str(other), "--out", str(out), "--cache", str(cache), "--resume"]
    result = runner.invoke(app, args)
    assert result.exit_code == 2 and "image_size: bundle 32 vs requested 48" in result.stderr
    args = ["train", "--config", str(_config(tmp, "tiny")), "--out", str(out)]
    result = runner.invoke(app, [*args, "--cache", str(cache), "--task", "jujube_cup", "--resume"])
    assert (
        result.exit_code == 2 and "task: bundle 'stack' vs requested 'jujube_cup'" in result.stderr
    )
    result = runner.invoke(app, [*args, "--cache", str(cache)])  # no --resume on a used --out
    assert result.exit_code == 2 and "already holds a run" in result.stderr


def test_track_wandb_writes_an_offline_run_with_the_config_and_figures(tmp_path, monkeypatch):
    pytest.importorskip("wandb")
    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.setenv("WANDB_SILENT", "true")
    out = tmp_path / "run"
    args = ["train", "--config", str(_config(tmp_path, "tiny")), "--out", str(out)]
    result = runner.invoke(app, [*args, "--cache", str(tmp_path / "cache"), "--track", "wandb"])
    assert result.exit_code == 0, result.output
    (run_dir,) = (out / "wandb").glob("offline-run-*")
    # offline, the run is one record log for `wandb sync`: the config, SB3's TensorBoard
    # scalars (mirrored) and the report's summary are in it
    (log,) = run_dir.glob("*.wandb")
    records = log.read_bytes()
    for key in (b"learning_rate", b"time/fps", b"train/", b"final/success_rate"):
        assert key in records, key


def test_track_wandb_without_the_extra_is_refused_before_any_work(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "wandb", None)
    out = tmp_path / "run"
    args = ["train", "--config", str(_config(tmp_path, "tiny")), "--out", str(out)]
    result = runner.invoke(app, [*args, "--track", "wandb"])
    assert result.exit_code == 2
    assert 'pip install "evovla-sb3[track]"' in result.output and "Traceback" not in result.output
    assert not out.exists()


def test_train_with_subprocess_envs_and_dagger(tmp_path):
    """`--set vec_env=subproc`: PPO's envs in subprocesses, DAgger on an in-process twin."""
    out = tmp_path / "run"
    config = _config(tmp_path, "sub", dagger_rounds=1, dagger_episodes=2, total_steps=32)
    args = ["train", "--config", str(config), "--out", str(out), "--cache", str(tmp_path / "c")]
    result = runner.invoke(app, [*args, "--set", "vec_env=subproc", "--json"])
    assert result.exit_code == 0, result.output
    report = json.loads((out / "report.json").read_text())
    assert report["config"]["vec_env"] == "subproc" and report["steps"] >= 32
    assert report["bc"]["dagger"][0]["episodes"] == 2
    assert sum(row["steps"] for row in report["reward_terms_by_stage"].values()) == report["steps"]
