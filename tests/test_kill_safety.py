"""Crash safety of every phase: the real CLI SIGKILLed at a kill point, then rerun.

Each test starts ``python -m evovla_sb3.cli ...`` in a subprocess at a tiny scale, waits for a
kill point it can see on the filesystem (an episode committed, an epoch committed, a bundle
written, a video being written, a trial running), SIGKILLs it, checks that nothing the kill
left reads as complete, then reruns the command (in this process, with ``--resume`` where that
is the interface) and checks that it continues at the granularity docs/cli.md states
("Killing and resuming") and ends complete. One kill point per phase runs in the fast suite;
the others are ``slow``.
"""

from __future__ import annotations

import collections
import json
import os
import shlex
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import imageio.v2 as imageio
import numpy as np
import pytest
import torch as th
from conftest import FAKE_TRAIN_HEAD, TINY_TRAIN
from rich.console import Console
from typer.testing import CliRunner

from evovla_sb3.cli import app
from evovla_sb3.data import collect
from evovla_sb3.data.collect import BUILD_DIR, EPISODES_DIR, STAGING_DIR
from evovla_sb3.data.demos import (
    DemosError,
    Manifest,
    load_demos,
    load_ground_truth,
    read_manifest,
)
from evovla_sb3.rewards.compact import CompactEvaluator
from evovla_sb3.training.bundle import _LHM_EPISODE_BUFFERS, load_bundle
from evovla_sb3.training.checkpoints import latest_bundle

REPO = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.filterwarnings("ignore::UserWarning:minari.*")
runner = CliRunner()
PARTIAL = (".tmp-", ".old-", ".del-")  # what a killed bundle commit or pruning leaves


# ------------------------------------------------------------------------------ helpers
def _env(**extra: str) -> dict[str, str]:
    """The subprocess environment: this checkout first on PYTHONPATH, offscreen rendering."""
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"), **extra}
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(REPO), env.get("PYTHONPATH")) if p)
    return env


def evovla(*args) -> list[str]:
    return [sys.executable, "-m", "evovla_sb3.cli", *map(str, args)]


def kill_when(
    argv: list[str], ready: Callable[[], bool], log: Path, timeout: float = 240, **env: str
) -> None:
    """Run ``argv`` until ``ready()`` holds (polled every 10 ms), then SIGKILL it.

    The working directory is ``log``'s folder (not the repository: ``-m`` puts it first on
    sys.path); stdout and stderr go to ``log`` (a pipe could fill and stall the process).
    """
    t0 = time.monotonic()
    with open(log, "wb") as out:
        proc = subprocess.Popen(
            argv,
            stdin=subprocess.DEVNULL,
            stdout=out,
            stderr=subprocess.STDOUT,
            cwd=log.parent,
            env=_env(**env),
        )
    try:
        while not ready():
            if proc.poll() is not None:
                pytest.fail(f"exit {proc.returncode} before the kill point: {_tail(log)}")
            if time.monotonic() - t0 > timeout:
                pytest.fail(f"no kill point within {timeout} s: {_tail(log)}")
            time.sleep(0.01)
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.kill()
        proc.wait()
    assert proc.returncode == -signal.SIGKILL, _tail(log)


def _tail(log: Path) -> str:
    return log.read_text(errors="replace")[-2000:]


def _json_line(result) -> dict:
    lines = [line for line in result.stdout.splitlines() if line.strip()]
    return json.loads(lines[-1])


def _invoke(args: list) -> dict:
    """Run the CLI in this process; asserts exit 0 and returns its JSON line."""
    result = runner.invoke(app, [str(a) for a in args])
    assert result.exit_code == 0, result.output[-3000:]
    return _json_line(result)


def _rerun(args: list, cwd: Path) -> dict:
    """Run the CLI in a fresh process, as a user's rerun is; asserts exit 0 and returns its
    JSON line. For results compared bit for bit with the killed run's: this process's torch
    settings (thread counts set by other test modules) cannot differ from the killed one's."""
    proc = subprocess.run(
        evovla(*args), capture_output=True, text=True, cwd=cwd, env=_env(), timeout=600
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    return _json_line(proc)


def _leftovers(folder: Path) -> list[str]:
    return [p.name for p in folder.iterdir() if p.name.startswith(PARTIAL)]


def _has_bundle(folder: Path, name: str | None = None) -> bool:
    if name is not None:
        return (folder / name / "bundle.json").is_file()
    return folder.is_dir() and any((p / "bundle.json").is_file() for p in folder.iterdir())


@pytest.fixture(scope="module")
def prepared(tmp_path_factory):
    """A cache with the tiny config's demos (2 at 32 px), dictionary and evaluator."""
    from evovla_sb3.training.config import config_from_dict
    from evovla_sb3.training.preparation import prepare

    cache = tmp_path_factory.mktemp("kill") / "cache"
    phases = collections.defaultdict(float)
    got = prepare(config_from_dict(TINY_TRAIN), cache, Console(stderr=True, quiet=True), phases)
    (dictionary,) = (cache / "stack").glob("*.dictionary.json")
    return cache, got.demos_dir, dictionary


def _train_config(folder: Path, **changes) -> Path:
    path = folder / "train.json"
    path.write_text(json.dumps({**TINY_TRAIN, **changes}))
    return path


# ------------------------------------------------------------------------------ demos collect
DEMO_ARGS = ("--task", "stack", "--episodes", 3, "--seed", 3, "--image-size", 32)
DEMO_KILL_POINTS = {
    # an episode committed into .episodes/: the rerun collects only the others
    "episode committed": lambda out: any((out / EPISODES_DIR).glob("episode_*")),
    # the second episode being staged (half written in .staging/): it is staged again
    "episode staging": lambda out: (out / STAGING_DIR / "episode_0001").is_dir(),
    # every episode committed, the Minari dataset being built: nothing is recollected
    "dataset build": lambda out: (out / BUILD_DIR).is_dir(),
}


@pytest.fixture(scope="module")
def demo_reference(tmp_path_factory) -> Path:
    """The collection of DEMO_ARGS, never killed."""
    out = tmp_path_factory.mktemp("demos") / "reference"
    _invoke(["demos", "collect", *DEMO_ARGS, "--out", out, "--json"])
    return out


@pytest.mark.parametrize(
    "point",
    [
        "episode committed",
        pytest.param("episode staging", marks=pytest.mark.slow),
        pytest.param("dataset build", marks=pytest.mark.slow),
    ],
)
def test_demos_collect_killed_resumes_at_the_next_episode(
    tmp_path, monkeypatch, demo_reference, point
):
    out = tmp_path / "demos"
    ready = DEMO_KILL_POINTS[point]
    kill_when(
        evovla("demos", "collect", *DEMO_ARGS, "--out", out),
        lambda: ready(out),
        tmp_path / "collect.log",
    )
    # what survives: the committed episodes, each complete; the folder reads as unfinished
    manifest = Manifest.read(out)
    assert manifest is not None and not manifest.complete
    with pytest.raises(DemosError, match="unfinished collection"):
        load_demos(out)
    committed = sorted(int(p.name[-4:]) for p in (out / EPISODES_DIR).glob("episode_*"))
    assert committed == list(range(len(committed))) and 1 <= len(committed) <= 3
    for i in committed:
        names = {p.name for p in (out / EPISODES_DIR / f"episode_{i:04d}").iterdir()}
        assert names == {"episode.npz", "eval_only.npz", "third_person.mp4", "wrist.mp4"}

    rolled = []  # the rerun (the same command) rolls out only the episodes not committed
    rollout = collect._rollout
    monkeypatch.setattr(
        collect,
        "_rollout",
        lambda env, ex, seed, pacing: rolled.append(seed) or rollout(env, ex, seed, pacing),
    )
    got = _invoke(["demos", "collect", *DEMO_ARGS, "--out", out, "--json"])
    assert rolled == [3 + i for i in range(3) if i not in committed]
    assert got["episodes"] == 3 and read_manifest(out).complete
    assert not any((out / sub).exists() for sub in (EPISODES_DIR, STAGING_DIR, BUILD_DIR))
    # the same demonstrations as the collection that was never killed
    demos, reference = load_demos(out), load_demos(demo_reference)
    assert [d.seed for d in demos] == [d.seed for d in reference] == [3, 4, 5]
    for a, b in zip(demos, reference, strict=True):
        np.testing.assert_array_equal(a.actions, b.actions)
        for key in b.observations:
            np.testing.assert_array_equal(a.observations[key], b.observations[key], err_msg=key)
    for a, b in zip(load_ground_truth(out), load_ground_truth(demo_reference), strict=True):
        np.testing.assert_array_equal(a.stage_gt, b.stage_gt)


# ------------------------------------------------------------------------------ calibrate
def _committed_epochs(partial: Path) -> int:
    if not partial.is_file():
        return 0
    return len(th.load(partial, weights_only=True)["history"])


@pytest.mark.parametrize(
    ("killed_at", "epochs", "straight"),
    [(2, 8, False), pytest.param(20, 40, True, marks=pytest.mark.slow)],
)
def test_calibrate_killed_continues_after_the_last_committed_epoch(
    prepared, tmp_path, killed_at, epochs, straight
):
    _, demos, dictionary = prepared
    out = tmp_path / "evaluator.pt"
    partial = out.with_name(out.name + ".partial")
    inputs = ["calibrate", "--task", "stack", "--demos", demos, "--dictionary", dictionary]
    settings = ["--epochs", epochs, "--no-hard-negatives"]
    args = [*inputs, "--out", out, *settings]
    kill_when(
        evovla(*args), lambda: _committed_epochs(partial) >= killed_at, tmp_path / "calibrate.log"
    )
    assert not out.exists()  # no checkpoint, not even a partial one under its name
    done = _committed_epochs(partial)  # it loads: an epoch's commit is atomic
    assert killed_at <= done < epochs
    history = th.load(partial, weights_only=True)["history"]

    got = _rerun([*args, "--json"], tmp_path)  # the same command
    assert got["resumed_at_epoch"] >= done and got["epochs"] == epochs
    evaluator = CompactEvaluator.load(out)
    losses = evaluator.metadata["loss_history"]
    assert len(losses) == epochs and losses[:done] == history  # those epochs were not redone
    assert not partial.exists()  # removed once the checkpoint is written
    if straight:  # the same weights as a calibration that was never killed
        _rerun([*inputs, "--out", tmp_path / "straight.pt", *settings, "--json"], tmp_path)
        a = CompactEvaluator.load(tmp_path / "straight.pt").tower.state_dict()
        b = evaluator.tower.state_dict()
        assert all(th.equal(a[k], b[k]) for k in a)


# ------------------------------------------------------------------------------ BC
def test_bc_killed_leaves_no_bundle_and_the_rerun_trains_from_the_cache(prepared, tmp_path):
    cache, _, _ = prepared
    # one DAgger round: its rollouts are committed mid-warm-start, before its BC refit; one
    # PPO rollout, no periodic evaluation
    config = _train_config(
        tmp_path,
        dagger_rounds=1,
        dagger_episodes=1,
        dagger_epochs=10,
        total_steps=32,
        eval_every=0,
    )
    out = tmp_path / "run"
    args = ["train", "--config", config, "--out", out, "--cache", cache]
    kill_when(
        evovla(*args), lambda: (out / "dagger" / "round_1.npz").is_file(), tmp_path / "train.log"
    )
    # what survives: the cache and the DAgger round; no bundle, no report, no final/
    assert latest_bundle(out / "checkpoints") is None, "killed after the warm start"
    assert not (out / "report.json").exists() and not (out / "final").exists()
    result = runner.invoke(app, [str(a) for a in [*args, "--resume"]])
    assert result.exit_code == 2 and "holds no complete checkpoint bundle" in result.stderr

    report = _invoke([*args, "--json"])  # the same command starts the run again
    full = json.loads((out / "report.json").read_text())
    assert report["steps"] == 32 and not full["resumed"]
    assert [r["round"] for r in full["bc"]["dagger"]] == [1]
    assert full["bc_only"]["episodes"] == TINY_TRAIN["bc_eval_episodes"]
    assert full["wall_time_s"]["prepare_demos"] < 5  # the cache's demos were reused
    assert load_bundle(out / "final").step == report["steps"]


# ------------------------------------------------------------------------------ PPO
PPO_KILL_POINTS = {
    # a periodic bundle committed: PPO is running the rollouts after it
    "periodic bundle": lambda out: _has_bundle(out / "checkpoints", "step_00000032"),
    # a periodic bundle half written (its temporary folder, without bundle.json)
    "bundle being written": lambda out: (
        (out / "checkpoints").is_dir()
        and any(p.name.startswith(".tmp-step_00000064") for p in (out / "checkpoints").iterdir())
    ),
}


@pytest.mark.parametrize(
    "point", ["periodic bundle", pytest.param("bundle being written", marks=pytest.mark.slow)]
)
def test_ppo_killed_resumes_from_the_latest_bundle(prepared, tmp_path, point):
    cache, _, _ = prepared
    total = 96
    config = _train_config(tmp_path, total_steps=total, eval_every=64, checkpoint_every=32)
    out = tmp_path / "run"
    args = ["train", "--config", config, "--out", out, "--cache", cache]
    ready = PPO_KILL_POINTS[point]
    kill_when(evovla(*args), lambda: ready(out), tmp_path / "train.log")
    killed_at = load_bundle(latest_bundle(out / "checkpoints")).step  # complete, loads
    assert killed_at < total
    assert not (out / "report.json").exists() and not (out / "final").exists()

    report = _invoke([*args, "--resume", "--json"])
    assert report["steps"] >= total
    full = json.loads((out / "report.json").read_text())
    assert full["resumed"] is True
    steps = [r["step"] for r in full["reward_terms"]]  # no rollout lost, none repeated
    assert steps == sorted(set(steps)) and steps[0] == 32 and steps[-1] >= total
    assert [e["step"] for e in full["learning_curve"]][:2] == [0, 64]
    checkpoints = out / "checkpoints"
    assert not _leftovers(checkpoints) and not _leftovers(out)
    names = sorted(p.name for p in checkpoints.iterdir())
    assert names[0] == "step_00000000" and all(n.startswith("step_") for n in names)
    for name in names:
        assert load_bundle(checkpoints / name).step <= report["steps"]
    final, first = load_bundle(out / "final"), load_bundle(checkpoints / names[0])
    assert final.step == report["steps"]
    # across the kill the anchor is still the clone, and the frozen LHM memory never moved
    anchor, clone = final.anchor_state(), first.anchor_state()
    assert anchor is not None and all(th.equal(anchor[k], clone[k]) for k in anchor)
    policy = final.load_model().policy.state_dict()
    assert not all(th.equal(policy[k], anchor[k]) for k in anchor)  # PPO moved the policy
    lhm_a, lhm_b = (b.shaping_state()["lhm"]["module"] for b in (final, first))
    weights = [k for k in lhm_a if k.split(".")[-1] not in _LHM_EPISODE_BUFFERS]
    assert weights and all(th.equal(lhm_a[k], lhm_b[k]) for k in weights)


# ------------------------------------------------------------------------------ evaluation
def _decodes(path: Path) -> int:
    return len(imageio.mimread(path, memtest=False))


def test_eval_killed_while_writing_a_video_leaves_no_truncated_video(tmp_path):
    videos = tmp_path / "videos"
    args = ["eval", "--task", "stack", "--policy", "expert", "--episodes", 1, "--seed", 2]
    args += ["--video", videos]
    # the kill lands while the first episode's video is being written
    kill_when(
        evovla(*args), lambda: videos.is_dir() and any(videos.iterdir()), tmp_path / "eval.log"
    )
    time.sleep(0.5)  # an ffmpeg writer outliving the kill ends its file on its closed input
    # the videos under their own names (none: the kill came first; a truncated video would
    # still decode, with fewer frames)
    survived = {p.name: _decodes(p) for p in videos.glob("*.mp4") if not p.name.startswith(".")}
    got = _invoke([*args, "--json"])  # the same command: episodes are seeded, the same result
    assert got["episodes"] == 1 and len(got["videos"]) == 2
    frames = {Path(p).name: _decodes(Path(p)) for p in got["videos"]}
    assert set(frames.values()) == {got["episode_lengths"][0] + 1}  # the reset frame too
    assert all(survived[name] == frames[name] for name in survived), (survived, frames)


def _clone_unevaluated(out: Path) -> bool:
    try:  # the step-0 bundle may be being replaced (renamed aside) right now
        history = json.loads((out / "checkpoints/step_00000000/history.json").read_text())
    except (OSError, ValueError):
        return False
    return _has_bundle(out / "checkpoints", "step_00000000") and not history["evals"]


TRAIN_EVAL_KILL_POINTS = {
    # the clone committed (step 0, no evaluation in its history): its BC-only evaluation runs
    "BC-only evaluation": _clone_unevaluated,
    # the last periodic bundle committed: the final evaluation runs
    "final evaluation": lambda out: _has_bundle(out / "checkpoints", "step_00000064"),
    # the final bundle half written: report.json must not exist yet
    "final bundle": lambda out: any(p.name.startswith(".tmp-final") for p in out.iterdir()),
}


@pytest.mark.slow
@pytest.mark.parametrize("point", list(TRAIN_EVAL_KILL_POINTS))
def test_train_killed_during_an_evaluation_resumes_without_redoing_training(
    prepared, tmp_path, point
):
    cache, _, _ = prepared
    config = _train_config(tmp_path, bc_eval_episodes=4, eval_episodes=4)
    out = tmp_path / "run"
    args = ["train", "--config", config, "--out", out, "--cache", cache]
    ready = TRAIN_EVAL_KILL_POINTS[point]
    kill_when(evovla(*args), lambda: out.is_dir() and ready(out), tmp_path / "train.log")
    assert not (out / "report.json").exists()  # written last: only a finished run has one
    latest = load_bundle(latest_bundle(out / "checkpoints"))
    rollouts = [r["step"] for r in latest.history["rollouts"]]

    _invoke([*args, "--resume", "--json"])
    full = json.loads((out / "report.json").read_text())
    assert full["resumed"] is True and full["bc_only"]["episodes"] == 4
    assert full["final"]["episodes"] == 4 and load_bundle(out / "final").step == full["steps"]
    steps = [r["step"] for r in full["reward_terms"]]
    assert steps[: len(rollouts)] == rollouts and steps == sorted(set(steps))
    if point == "BC-only evaluation":  # the clone was not trained again
        assert full["bc"]["losses"] == latest.history["bc"]["losses"]
    else:  # no PPO step was redone
        assert steps == rollouts
    assert not _leftovers(out) and not _leftovers(out / "checkpoints")


# ------------------------------------------------------------------------------ compare
FAKE_TRAIN = (
    FAKE_TRAIN_HEAD
    + r"""
# A stand-in for `evovla train`: a bundle at once, a report after FAKE_SLEEP s
with open(os.environ["FAKE_LOG"], "a") as fh:
    fh.write(json.dumps({"out": a.out, "resume": a.resume}) + "\n")
cfg = json.loads(Path(a.config).read_text())
bundle = Path(a.out) / "checkpoints" / "step_00000000"
bundle.mkdir(parents=True, exist_ok=True)
(bundle / "bundle.json").write_text("{}")
time.sleep(float(os.environ["FAKE_SLEEP"]))
sr = round(0.2 + 0.1 * cfg["seed"], 2)
ev = {"success_rate": sr, "success_rate_ci95": [0.0, 1.0], "hr": 0.4, "episodes": 10}
report = {"final": ev, "bc_only": ev, "steps": cfg["total_steps"], "config": cfg,
          "learning_curve": [{"step": 0, "success_rate": sr, "hr": 0.4, "kind": "final"}]}
(Path(a.out) / ".report.tmp").write_text(json.dumps(report))
os.replace(Path(a.out) / ".report.tmp", Path(a.out) / "report.json")
"""
)


@pytest.fixture(scope="module")
def clone(tmp_path_factory) -> Path:
    """A clone of this repository's HEAD (the study pins it; the tests' own worktrees)."""
    path = tmp_path_factory.mktemp("repo") / "repo"
    subprocess.run(["git", "clone", "-q", "--shared", str(REPO), str(path)], check=True)
    return path


def _launches(log: Path) -> list[dict]:
    return [json.loads(line) for line in log.read_text().splitlines()] if log.exists() else []


def test_compare_killed_skips_finished_trials_and_resumes_the_running_one(
    tmp_path, clone, monkeypatch
):
    script, log = tmp_path / "fake_train.py", tmp_path / "launches.jsonl"
    script.write_text(FAKE_TRAIN)
    spec = tmp_path / "spec.json"
    spec.write_text(
        json.dumps(
            {
                "name": "kill",
                "tasks": ["stack"],
                "seeds": [0, 1],
                "base": {"total_steps": 64},
                "methods": {"evovla": {}},
            }
        )
    )
    command = shlex.join([sys.executable, str(script)])

    def compare(tag: str) -> list:
        args = ["compare", spec, "--study-dir", tmp_path / f"study-{tag}", "--results"]
        args += [tmp_path / f"results-{tag}", "--backend", "local", "--repo", clone]
        return [*args, "--trial-command", command]

    trials = tmp_path / "study-a" / "trials" / "stack" / "evovla"
    first, second = trials / "seed0", trials / "seed1"

    def ready() -> bool:  # the first trial finished, the second one running
        record = first / "trial.json"
        return (
            record.is_file()
            and '"finished"' in record.read_text()
            and _has_bundle(second / "run" / "checkpoints")
        )

    env = {"FAKE_LOG": str(log), "FAKE_SLEEP": "1.5"}
    kill_when(evovla(*compare("a")), ready, tmp_path / "compare.log", **env)
    time.sleep(0.5)  # the runner's trial died with it (PR_SET_PDEATHSIG)
    assert json.loads((second / "trial.json").read_text())["status"] == "running"
    assert not (second / "run" / "report.json").exists()
    assert not (tmp_path / "results-a" / "stack" / "evovla" / "seed1.json").exists()

    monkeypatch.setenv("FAKE_LOG", str(log))
    monkeypatch.setenv("FAKE_SLEEP", "0")
    got = _invoke([*compare("a"), "--json"])  # the same command
    assert got["skipped"] == 1 and got["resumed"] == 1 and got["failed"] == []
    runs = _launches(log)
    assert [Path(r["out"]).parent.name for r in runs] == ["seed0", "seed1", "seed1"]
    assert [r["resume"] for r in runs] == [False, False, True]
    assert got["summary"]["stack"]["evovla"]["n"] == 2
    # the same results as a study that was never killed, byte for byte
    straight = _invoke([*compare("b"), "--json"])
    assert straight["started"] == 2
    a, b = (tmp_path / f"results-{t}" / "results.json" for t in "ab")
    assert a.read_bytes() == b.read_bytes()


@pytest.mark.slow
def test_compare_of_real_trials_killed_mid_trial_resumes_it_with_resume(prepared, tmp_path, clone):
    cache, _, _ = prepared
    spec = tmp_path / "spec.json"
    base = {k: v for k, v in TINY_TRAIN.items() if k != "task"}
    spec.write_text(
        json.dumps(
            {
                "name": "real",
                "tasks": ["stack"],
                "seeds": [0],
                "base": {**base, "total_steps": 96, "eval_every": 64},
                "methods": {"evovla": {}, "bc_ppo": {"baseline": "bc_ppo"}},
            }
        )
    )
    args = ["compare", spec, "--study-dir", tmp_path / "study", "--results", tmp_path / "res"]
    args += ["--backend", "local", "--repo", clone, "--cache", cache]
    trials = tmp_path / "study" / "trials" / "stack"

    def records() -> list[dict]:
        return [json.loads(p.read_text()) for p in trials.glob("*/seed0/trial.json")]

    def ready() -> bool:  # one trial finished, the other in PPO after its step-32 bundle
        done = [r for r in records() if r["status"] == "finished"]
        running = [r for r in records() if r["status"] == "running"]
        return (
            len(done) == 1
            and len(running) == 1
            and _has_bundle(
                trials / running[0]["method"] / "seed0" / "run" / "checkpoints", "step_00000032"
            )
        )

    kill_when(evovla(*args), ready, tmp_path / "compare.log", timeout=400)
    time.sleep(0.5)
    (running,) = [r for r in records() if r["status"] == "running"]
    run = trials / running["method"] / "seed0" / "run"
    assert not (run / "report.json").exists() and latest_bundle(run / "checkpoints") is not None

    got = _invoke([*args, "--json"])
    assert got["skipped"] == 1 and got["resumed"] == 1 and got["failed"] == []
    report = json.loads((run / "report.json").read_text())
    assert report["resumed"] is True and report["steps"] >= 96
    assert "--resume" in (run.parent / "train.log").read_text().split("### attempt 2:")[1]
    assert {m: v["n"] for m, v in got["summary"]["stack"].items()} == {"evovla": 1, "bc_ppo": 1}
