"""`evovla compare`: study specs, the grid, the pinned worktree, resume, Ray, aggregation.

Most tests run the orchestration with a fake trainer (:data:`FAKE_TRIAL`, a small script with
`evovla train`'s flags that writes a report with seed-dependent numbers, can sleep, and can be
told to fail) at a worktree pinned from a clone of this repository's HEAD (the clone keeps the
tests off the developer's own worktree list and uncommitted changes). One test runs a real
tiny `evovla train` trial through the runner.
"""

from __future__ import annotations

import doctest
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import FAKE_TRAIN_HEAD, TINY_TRAIN
from typer.testing import CliRunner

from evovla_sb3.cli import app
from evovla_sb3.extras import MissingExtraError
from evovla_sb3.study import StudyError, expand, load_spec, run_study
from evovla_sb3.study import aggregate as aggregate_module
from evovla_sb3.study.aggregate import aggregate, steps_to_gain, t_interval
from evovla_sb3.study.grid import config_hash

REPO = Path(__file__).resolve().parents[1]
T975 = {2: 4.302652729749462, 4: 2.7764451051977934}  # scipy.stats.t.ppf(0.975, df)

FAKE_TRIAL = (
    FAKE_TRAIN_HEAD
    + r"""
# A fake `evovla train`: a report whose numbers depend on the config
cfg = json.loads(Path(a.config).read_text())
out = Path(a.out)
with open(os.environ["FAKE_LOG"], "a") as fh:  # one line per launch
    fh.write(json.dumps({"out": a.out, "resume": a.resume, "trust_pickle": a.trust_pickle,
                         "cwd": os.getcwd(),
                         "package": importlib.util.find_spec("evovla_sb3").origin}) + "\n")
bundle = out / "checkpoints" / "step_00000000"
bundle.mkdir(parents=True, exist_ok=True)
(bundle / "bundle.json").write_text("{}")
time.sleep(float(os.environ.get("FAKE_SLEEP", "0")))
if os.environ.get("FAKE_FAIL") and os.environ["FAKE_FAIL"] in a.out:
    sys.exit(3)
seed, steps = cfg["seed"], cfg["total_steps"]
level = {"ppo": 0.0, "bc_ppo": 0.2, "evovla": 0.4}[cfg["baseline"]] - 0.1 * len(cfg["ablations"])
final = round(min(1.0, level + 0.07 * seed + 0.1), 2)
bc = None if cfg["baseline"] == "ppo" else round(level + 0.05 * seed, 2)
start = 0.0 if bc is None else bc
curve = [{"step": 0, "success_rate": start, "hr": None, "kind": "periodic"},
         {"step": steps // 2, "success_rate": round((start + final) / 2, 3), "hr": 0.5,
          "kind": "periodic"},
         {"step": steps, "success_rate": final, "hr": 0.4, "kind": "final"}]
ev = lambda sr: {"success_rate": sr, "success_rate_ci95": [0.0, 1.0], "hr": 0.4, "episodes": 10}
report = {"final": ev(final), "bc_only": None if bc is None else ev(bc), "steps": steps,
          "learning_curve": curve, "wall_time_s": {"ppo": time.time()}, "config": cfg}
(out / ".report.tmp").write_text(json.dumps(report))
os.replace(out / ".report.tmp", out / "report.json")
print(json.dumps({"final": report["final"]}))
"""
)


@pytest.fixture(scope="module")
def clone(tmp_path_factory) -> Path:
    """A clone of this repository's HEAD (its worktrees and dirt are the tests' own)."""
    path = tmp_path_factory.mktemp("repo") / "repo"
    subprocess.run(["git", "clone", "-q", "--shared", str(REPO), str(path)], check=True)
    return path


@pytest.fixture
def fake(tmp_path, monkeypatch) -> tuple[list[str], Path]:
    """The fake trial command and the log of its launches."""
    script = tmp_path / "fake_train.py"
    script.write_text(FAKE_TRIAL)
    log = tmp_path / "launches.jsonl"
    monkeypatch.setenv("FAKE_LOG", str(log))
    monkeypatch.setenv("FAKE_SLEEP", "0")
    return [sys.executable, str(script)], log


def launches(log: Path) -> list[dict]:
    return [json.loads(line) for line in log.read_text().splitlines()] if log.exists() else []


def write_spec(path: Path, **changes) -> Path:
    spec = {
        "name": "toy",
        "tasks": ["stack"],
        "seeds": [0, 1],
        "base": {"total_steps": 100, "ppo": {"n_steps": 16}},
        "methods": {"bc_ppo": {"baseline": "bc_ppo"}, "evovla": {"baseline": "evovla"}},
        **changes,
    }
    path.write_text(json.dumps(spec))
    return path


def study(tmp: Path, spec: Path, command, clone: Path, tag="a", results=None, **kw) -> dict:
    """A local-backend study in ``study-<tag>`` with ``results-<results or tag>``."""
    return run_study(
        spec,
        tmp / f"study-{tag}",
        tmp / f"results-{results or tag}",
        repo=clone,
        backend="local",
        trial_command=command,
        **kw,
    )


# ------------------------------------------------------------------------------ spec and grid
@pytest.mark.parametrize(
    ("table", "needle"),
    [
        ('[methods.m]\nbaseline = "evovla"\nbogus_key = 1\n', "bogus_key"),
        ('[methods.m]\nbaseline = "evovla"\nseed = 3\n', "methods.m.seed"),
        ('[base]\nppo = { nope = 1 }\n[methods.m]\nbaseline = "ppo"\n', "nope"),
        ('[methods.m]\nbaseline = "ppo"\nablations = ["no_memory"]\n', "ablations"),
        ('[methods.m]\nbaseline = "evovla"\nseeds = [1, 1]\n', "repeats a seed"),
        ('colour = "red"\n[methods.m]\nbaseline = "ppo"\n', "colour"),
    ],
)
def test_bad_spec_names_file_and_key(tmp_path, table, needle):
    path = tmp_path / "bad.toml"
    path.write_text(f'name = "s"\ntasks = ["stack"]\nseeds = [0]\n{table}')
    with pytest.raises(StudyError) as err:
        expand(load_spec(path))
    assert str(path) in str(err.value) and needle in str(err.value)
    result = CliRunner().invoke(app, ["compare", str(path), "--backend", "local"])
    assert result.exit_code == 2
    assert len(result.output.strip().splitlines()) == 1 and needle in result.output


def test_grid_expands_methods_seeds_tasks(tmp_path):
    spec = load_spec(
        write_spec(
            tmp_path / "s.json",
            tasks=["stack", "jujube_cup"],
            seeds=[0, 1, 2],
            methods={
                "ppo": {"baseline": "ppo", "seeds": [0, 1], "ppo": {"batch_size": 32}},
                "evovla_no_hn": {"baseline": "evovla", "ablations": ["no_hard_negatives"]},
            },
        )
    )
    trials = expand(spec)
    # seed-major: a study cut short holds both methods of its first seeds
    assert [t.trial_id for t in trials] == [
        f"{task}/{m}/seed{s}"
        for task in ("stack", "jujube_cup")
        for s in (0, 1, 2)
        for m in ("ppo", "evovla_no_hn")
        if not (m == "ppo" and s == 2)
    ]
    ppo = trials[0].config
    assert ppo["task"] == "stack" and ppo["seed"] == 0 and ppo["total_steps"] == 100
    assert ppo["ppo"]["n_steps"] == 16 and ppo["ppo"]["batch_size"] == 32  # merged tables
    assert trials[1].config["ablations"] == ["no_hard_negatives"]
    assert trials[1].config["ppo"]["batch_size"] == 256  # the default: only ppo changed it
    assert config_hash(trials[0].config) != config_hash(trials[2].config)


# ------------------------------------------------------------------------------ resume
# (a killed study resumed: test_kill_safety.py)
def test_a_pinned_worktree_whose_checkout_was_cut_short_is_checked_out_again(tmp_path, clone):
    from evovla_sb3.study.runner import ensure_worktree

    sha = subprocess.run(
        ["git", "-C", str(clone), "rev-parse", "HEAD"], capture_output=True, text=True, check=True
    ).stdout.strip()
    code = ensure_worktree(clone, tmp_path / "code", sha)
    (code / "evovla_sb3" / "fileio.py").unlink()  # what a kill during the checkout leaves
    gitdir = Path((code / ".git").read_text().split(":", 1)[1].strip())
    (gitdir / "index").unlink()
    assert ensure_worktree(clone, code, sha) == code
    assert (code / "evovla_sb3" / "fileio.py").is_file()
    status = ["git", "-C", str(code), "status", "--porcelain", "-uno"]
    assert subprocess.run(status, capture_output=True, text=True, check=True).stdout == ""


def test_changed_config_reruns_finished_trials_and_failures_exit_1(
    tmp_path, fake, clone, monkeypatch
):
    command, log = fake
    spec = write_spec(tmp_path / "s.json", methods={"bc_ppo": {"baseline": "bc_ppo"}})
    first = study(tmp_path, spec, command, clone)
    assert first["started"] == 2 and len(launches(log)) == 2
    old = json.loads((tmp_path / "study-a/trials/stack/bc_ppo/seed0/trial.json").read_text())

    write_spec(tmp_path / "s.json", methods={"bc_ppo": {"baseline": "bc_ppo", "demos": 7}})
    second = study(tmp_path, spec, command, clone)
    assert second["started"] == 2 and second["skipped"] == 0
    assert [r["resume"] for r in launches(log)[2:]] == [False, False]  # fresh: a new config
    new = json.loads((tmp_path / "study-a/trials/stack/bc_ppo/seed0/trial.json").read_text())
    assert new["config_hash"] != old["config_hash"] and new["config"]["demos"] == 7
    assert new["commit"] == old["commit"] and new["status"] == "finished"
    published = json.loads((tmp_path / "results-a/stack/bc_ppo/seed0.json").read_text())
    assert published["study_trial"]["config_hash"] == new["config_hash"]

    # a failing trial: exit 1, the others still run, one JSON line last on stdout
    write_spec(tmp_path / "s.json", methods={"bc_ppo": {"baseline": "bc_ppo", "demos": 8}})
    monkeypatch.setenv("FAKE_FAIL", "seed0")
    result = CliRunner().invoke(
        app,
        [
            "compare",
            str(spec),
            "--study-dir",
            str(tmp_path / "study-a"),
            "--results",
            str(tmp_path / "results-a"),
            "--backend",
            "local",
            "--repo",
            str(clone),
            "--trial-command",
            " ".join(command),
            "--json",
        ],
    )
    assert result.exit_code == 1, result.output
    (line,) = [json.loads(text) for text in result.stdout.strip().splitlines()]
    assert line["failed"] == ["stack/bc_ppo/seed0"] and line["summary"]["stack"]["bc_ppo"]["n"] == 1
    record = json.loads((tmp_path / "study-a/trials/stack/bc_ppo/seed0/trial.json").read_text())
    assert record["status"] == "failed" and record["returncode"] == 3


def test_trust_pickle_reaches_only_the_resumed_trials(tmp_path, fake, clone, monkeypatch):
    """`compare --trust-pickle`: a trial resumed from its bundle gets `train --resume
    --trust-pickle` (for bundles written before safe bundles); a fresh one does not."""
    command, log = fake
    spec = write_spec(tmp_path / "s.json", methods={"bc_ppo": {"baseline": "bc_ppo"}})
    monkeypatch.setenv("FAKE_FAIL", "seed0")  # fails after writing its bundle
    study(tmp_path, spec, command, clone)
    monkeypatch.delenv("FAKE_FAIL")
    second = study(tmp_path, spec, command, clone, trust_pickle=True)
    assert second["failed"] == []
    rerun = launches(log)[2:]
    assert [(Path(r["out"]).parent.name, r["resume"], r["trust_pickle"]) for r in rerun] == [
        ("seed0", True, True)
    ]
    assert not any(r["trust_pickle"] for r in launches(log)[:2])


# ------------------------------------------------------------------------------ pinning
def test_trials_import_the_pinned_worktree_and_commits_are_guarded(tmp_path, fake, clone):
    command, log = fake
    spec = write_spec(tmp_path / "s.json", seeds=[0], methods={"ppo": {"baseline": "ppo"}})
    head = subprocess.run(
        ["git", "-C", str(clone), "rev-parse", "HEAD"], capture_output=True, text=True
    ).stdout.strip()
    summary = study(tmp_path, spec, command, clone)
    code = tmp_path / "study-a" / "code"
    (run,) = launches(log)
    assert Path(run["package"]).resolve() == (code / "evovla_sb3" / "__init__.py").resolve()
    assert Path(run["cwd"]) == tmp_path / "study-a/trials/stack/ppo/seed0"
    assert summary["commit"] == head
    assert json.loads((tmp_path / "study-a/study.json").read_text())["commit"] == head
    record = json.loads((tmp_path / "study-a/trials/stack/ppo/seed0/trial.json").read_text())
    assert record["commit"] == head

    # another commit is refused without --repin; with it, the trials rerun there
    with pytest.raises(StudyError, match="--repin"):
        study(tmp_path, spec, command, clone, commit="HEAD~1")
    moved = study(tmp_path, spec, command, clone, commit="HEAD~1", repin=True)
    assert moved["commit"] != head and moved["started"] == 1
    assert json.loads((code / ".." / "study.json").read_text())["commit"] == moved["commit"]
    # continued from the results folder alone (another checkout, HEAD elsewhere): its pin holds
    elsewhere = study(tmp_path, spec, command, clone, tag="elsewhere", results="a")
    assert elsewhere["commit"] == moved["commit"] != head
    assert elsewhere["skipped"] == 1 and elsewhere["started"] == 0
    with pytest.raises(StudyError, match="holds results of study 'toy'"):
        other = write_spec(tmp_path / "other.json", name="other", seeds=[0])
        study(tmp_path, other, command, clone, tag="other", results="a")

    # a dirty tree is refused for a new study unless --allow-dirty (which pins HEAD)
    readme = clone / "README.md"
    readme.write_text(readme.read_text() + "\nuncommitted\n")
    try:
        with pytest.raises(StudyError, match="uncommitted"):
            study(tmp_path, spec, command, clone, tag="dirty")
        dirty = study(tmp_path, spec, command, clone, tag="dirty", allow_dirty=True)
        assert dirty["commit"] == head
        assert "uncommitted" not in (tmp_path / "study-dirty/code/README.md").read_text()
    finally:
        subprocess.run(["git", "-C", str(clone), "checkout", "--", "README.md"], check=True)


# ------------------------------------------------------------------------------ ray
def two_ray_trials(tmp_path: Path, fake, clone: Path, **kw) -> dict:
    """A two-seed, one-method study on the ray backend with the fake trial command."""
    command, log = fake
    spec = write_spec(tmp_path / "s.json", methods={"bc_ppo": {"baseline": "bc_ppo"}})
    summary = run_study(spec, tmp_path / "study", tmp_path / "results", repo=clone,
                        backend="ray", max_concurrent=2, trial_command=command, **kw)  # fmt: skip
    assert summary["failed"] == [] and summary["started"] == 2 and len(launches(log)) == 2
    return summary


def test_ray_backend_runs_a_two_trial_grid(tmp_path, fake, clone):
    ray = pytest.importorskip("ray")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        summary = two_ray_trials(tmp_path, fake, clone)
    finally:
        ray.shutdown()
    assert summary["results"]["tasks"]["stack"]["methods"]["bc_ppo"]["n"] == 2
    assert any((tmp_path / "study" / "ray").iterdir())  # Ray's own storage stays in the study


def test_ray_backend_joins_a_running_cluster_with_address(tmp_path, fake, clone):
    """`--address`: the trials run on a Ray cluster started apart from this process (a head
    node on this machine, as `ray start --head` on a cluster's first machine)."""
    pytest.importorskip("ray")
    import shutil
    import socket
    import tempfile

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    # Ray's unix sockets live under --temp-dir: keep it short (paths are limited to 107 bytes)
    ray_tmp = Path(tempfile.mkdtemp(prefix="ray", dir="/tmp"))
    ray_cli = Path(sys.executable).with_name("ray")
    head = subprocess.Popen(
        [str(ray_cli), "start", "--head", "--block", f"--port={port}", "--num-cpus=2",
         "--include-dashboard=false", f"--temp-dir={ray_tmp}", "--disable-usage-stats"],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True,
    )  # fmt: skip
    try:
        deadline = time.monotonic() + 60
        while True:  # the head takes a few seconds to listen
            assert head.poll() is None, "ray start --head exited"
            try:
                socket.create_connection(("127.0.0.1", port), timeout=1).close()
                break
            except OSError:
                assert time.monotonic() < deadline, "the Ray head did not listen within 60 s"
                time.sleep(0.5)
        two_ray_trials(tmp_path, fake, clone, address=f"127.0.0.1:{port}")
        assert any(ray_tmp.glob("session_*"))  # the cluster we started ran them
    finally:
        os.killpg(head.pid, signal.SIGKILL)  # SIGTERM drains for 30 s
        head.wait(timeout=60)
        shutil.rmtree(ray_tmp, ignore_errors=True)


def test_ray_backend_without_ray_is_a_one_line_error(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # as if not installed: import raises
    spec = write_spec(tmp_path / "s.json")
    with pytest.raises(MissingExtraError, match=r'pip install "evovla-sb3\[ray\]"'):
        run_study(spec, tmp_path / "study", tmp_path / "results", backend="ray")
    assert not (tmp_path / "study").exists()  # refused before anything was made


# ------------------------------------------------------------------------------ aggregation
def _report(bc, final, curve, steps=300, hr=0.5):
    ev = lambda sr: {"success_rate": sr, "hr": hr, "episodes": 10}  # noqa: E731
    points = [{"step": s, "success_rate": v} for s, v in curve]
    return {
        "final": ev(final),
        "bc_only": None if bc is None else ev(bc),
        "steps": steps,
        "learning_curve": points,
        "config": {"total_steps": steps},
    }


def test_aggregation_matches_hand_computed_values(tmp_path):
    reports = {
        # method a: 3 seeds; b: 3 seeds (the reference); c: 5 seeds without BC (IQM)
        ("a", 0): _report(0.5, 0.7, [(0, 0.5), (100, 0.55), (200, 0.6), (300, 0.7)]),
        ("a", 1): _report(0.4, 0.4, [(0, 0.4), (100, 0.45), (300, 0.4)]),
        ("a", 2): _report(0.2, 0.6, [(0, 0.2), (100, 0.3), (300, 0.6)]),
        ("b", 0): _report(0.5, 0.5, [(0, 0.5), (300, 0.5)], hr=None),
        ("b", 1): _report(0.4, 0.2, [(0, 0.4), (300, 0.2)], hr=0.9),
        ("b", 2): _report(0.2, 0.3, [(0, 0.2), (300, 0.3)], hr=0.7),
    }
    for seed, final in enumerate([0.0, 0.1, 0.2, 0.3, 0.9]):
        reports[("c", seed)] = _report(None, final, [(0, 0.0), (300, final)])
    # episode-level pairs of two of a's runs (evovla train's final_vs_bc_only)
    reports[("a", 0)]["final_vs_bc_only"] = {"episodes": 10, "gained": 3, "lost": 1}
    reports[("a", 2)]["final_vs_bc_only"] = {"episodes": 10, "gained": 4, "lost": 0}
    for (method, seed), report in reports.items():
        path = tmp_path / "stack" / method / f"seed{seed}.json"
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(report))
    out = aggregate(tmp_path, reference="b")
    block = out["tasks"]["stack"]
    # paired differences a - b on seeds 0, 1, 2: 0.2, 0.2, 0.3
    diff = block["paired_vs_reference"]["a"]
    mean, sd = 0.7 / 3, np.std([0.2, 0.2, 0.3], ddof=1)
    assert diff["seeds"] == [0, 1, 2] and diff["mean"] == pytest.approx(mean)
    half = T975[2] * sd / np.sqrt(3)
    assert diff["ci95"] == pytest.approx([mean - half, mean + half])
    # c ran seeds 0-4: it pairs with b on the seeds both ran (0.0-0.5, 0.1-0.2, 0.2-0.3)
    assert block["paired_vs_reference"]["c"]["seeds"] == [0, 1, 2]
    assert block["paired_vs_reference"]["c"]["mean"] == pytest.approx(-0.7 / 3)
    assert out["reference"] == "b"
    # a's gain over its own BC-only SR: 0.2, 0.0, 0.4
    a = block["methods"]["a"]
    assert a["gain_over_bc_only"]["mean"] == pytest.approx(0.2)
    assert a["bc_only_sr"]["mean"] == pytest.approx(1.1 / 3)
    # steps to start + 10 points: seed 0 at 200 (0.6 >= 0.5 + 0.1), seed 1 never (> 300),
    # seed 2 at 100 (0.3 >= 0.2 + 0.1); median of 100, 200, inf = 200
    steps = a["steps_to_start_plus_10"]
    assert [r["text"] for r in steps["per_seed"]] == ["200", "> 300", "100"]
    assert steps["reached"] == 2 and steps["median"] == "200"
    assert block["methods"]["b"]["steps_to_start_plus_10"]["median"] == "> 300"
    # pooled over a's two paired runs: +7 / -1, two-sided exact p = 2 * 9 / 256
    assert a["episodes_vs_bc_only"] == {"runs": 2, "gained": 7, "lost": 1,
                                        "p_value": pytest.approx(18 / 256)}  # fmt: skip
    assert block["methods"]["b"]["episodes_vs_bc_only"]["runs"] == 0
    # steps to 50% SR (the paper's): seed 0 started at 50%, so it does not count; seed 1 never
    # (> 300); seed 2 at 300 (0.6); median of 300 and inf is inf: "> 300"
    to_half = a["steps_to_50"]
    assert [r["text"] for r in to_half["per_seed"]] == ["> 300", "300"]
    assert (to_half["applicable"], to_half["reached"], to_half["median"]) == (2, 1, "> 300")
    assert block["methods"]["b"]["hr"] == {"mean": pytest.approx(0.8), "n": 2}
    # IQM only with >= 5 seeds; c's start SR is its step-0 evaluation (no BC)
    assert a["iqm_final_sr"]["note"] == "n<5: not computed"
    c = block["methods"]["c"]
    assert c["iqm_final_sr"]["iqm"] == pytest.approx(0.2)  # trim 25%: mean of 0.1, 0.2, 0.3
    lo, hi = c["iqm_final_sr"]["ci95"]
    assert 0.0 <= lo <= 0.2 <= hi <= 0.9
    assert c["bc_only_sr"]["mean"] is None and c["steps_to_start_plus_10"]["reached"] == 4
    assert c["final_sr"]["ci95"][1] - c["final_sr"]["mean"] == pytest.approx(
        T975[4] * np.std([0.0, 0.1, 0.2, 0.3, 0.9], ddof=1) / np.sqrt(5)
    )
    first = (tmp_path / "results.json").read_bytes()
    aggregate(tmp_path, reference="b")
    assert (tmp_path / "results.json").read_bytes() == first  # seeded bootstrap
    md = (tmp_path / "results.md").read_text()
    assert "| a | 3 |" in md and "n<5: not computed" in md and "+7 / -1; p = 0.07" in md
    assert "learning_curves_stack.png" in md
    for name in out["figures"]:
        assert (tmp_path / name).stat().st_size > 1000
    assert t_interval([0.5])["ci95"] is None
    assert steps_to_gain(reports[("a", 1)])["censored_at"] == 300
    assert doctest.testmod(aggregate_module).failed == 0


def test_aggregate_only_excludes_stale_reports(tmp_path, fake, clone):
    command, _ = fake
    spec = write_spec(tmp_path / "s.json", methods={"bc_ppo": {"baseline": "bc_ppo"}})
    study(tmp_path, spec, command, clone)
    results = tmp_path / "results-a"
    stale = json.loads((results / "stack/bc_ppo/seed1.json").read_text())
    stale["study_trial"]["config_hash"] = "0" * 64
    (results / "stack/bc_ppo/seed1.json").write_text(json.dumps(stale))
    result = CliRunner().invoke(app, ["compare", "--aggregate-only", "--results", str(results)])
    assert result.exit_code == 0, result.output
    out = json.loads((results / "results.json").read_text())
    assert out["excluded"] == ["stack/bc_ppo/seed1.json"]
    assert out["trials"]["missing"] == ["stack/bc_ppo/seed1"]
    assert out["tasks"]["stack"]["methods"]["bc_ppo"]["seeds"] == [0]


# ------------------------------------------------------------------------------ a real trial
def test_a_real_evovla_train_trial_runs_through_the_runner(tmp_path, clone):
    """A tiny real trial (about 20 s on the 2-core machine): demos, dictionary, evaluator, BC,
    PPO and the final evaluation, at the pinned worktree, into a fresh cache."""
    tiny = {k: v for k, v in TINY_TRAIN.items() if k not in ("task",)}
    tiny.update(n_envs=1, eval_episodes=1, bc_eval_episodes=1, periodic_eval_episodes=1)
    tiny.update(bc_epochs=1, max_episode_steps=16, eval_every=0, checkpoint_every=0)
    methods = {"bc_ppo": {"baseline": "bc_ppo"}}
    spec = write_spec(tmp_path / "s.json", seeds=[0], base=tiny, methods=methods)
    summary = run_study(
        spec,
        tmp_path / "study",
        tmp_path / "results",
        repo=clone,
        backend="local",
        cache=tmp_path / "cache",
    )
    log = tmp_path / "study/trials/stack/bc_ppo/seed0/train.log"
    assert summary["failed"] == [], log.read_text()[-3000:]
    report = json.loads((tmp_path / "results/stack/bc_ppo/seed0.json").read_text())
    assert report["steps"] >= 64 and report["bc_only"]["episodes"] == 1
    assert summary["results"]["tasks"]["stack"]["methods"]["bc_ppo"]["n"] == 1


@pytest.mark.parametrize(
    "path", sorted((Path(__file__).parents[1] / "configs" / "studies").glob("*.toml"))
)
def test_shipped_study_specs_expand_into_valid_trials(path):
    from evovla_sb3.study import expand, load_spec

    spec = load_spec(path)
    trials = expand(spec)
    assert trials and len({t.trial_id for t in trials}) == len(trials)
    assert all(t.config["eval_episodes"] == 50 == t.config["bc_eval_episodes"] for t in trials)
