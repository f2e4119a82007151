"""Running a study: a pinned git worktree, one ``evovla train`` subprocess per trial, resume.

Layout of a study folder (``evovla compare --study-dir``)::

    study.json                  name, pinned commit, the spec, every trial's config hash
    code/                       git worktree of the pinned commit (``git worktree add --detach``)
    ray/                        Ray Tune's own storage (one experiment per invocation)
    trials/<task>/<method>/seed<k>/
        trial.json              commit, config_hash, config, status, attempts, figures
        config.json             the resolved TrainConfig the trial trains (``--config``)
        train.log               the subprocess's stdout and stderr, every attempt appended
        run/                    ``evovla train --out``: checkpoints/, final/, report.json

Trials run ``python -m evovla_sb3.cli train`` with ``PYTHONPATH=<worktree>`` and the trial folder
as working directory, so the worktree's ``evovla_sb3`` is imported ahead of the editable
install (the path of the package the pinned code imports is checked before any trial). Configs
are resolved by the pinned code too: a commit whose TrainConfig lacks a field of the installed
one still gets configs it can read, and the hashes are of what it trains.

Resume does not rely on Ray's restore: every invocation plans each trial from its own records.
A trial is skipped when its ``trial.json`` says finished with the same config hash and commit
(or the results folder holds its report with both), resumed with ``--resume`` when its run
folder has a complete checkpoint bundle of the same config, and otherwise started afresh.
"""

from __future__ import annotations

import contextlib
import ctypes
import fcntl
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from evovla_sb3.extras import require
from evovla_sb3.fileio import atomic_write_text
from evovla_sb3.study.grid import StudyError, Trial, config_hash

__all__ = ["default_command", "pin_commit", "plan_trials", "run_jobs", "run_trial", "write_json"]

STATUS_FINISHED, STATUS_FAILED, STATUS_RUNNING = "finished", "failed", "running"
DELETING = ".deleting-"  # a run folder being deleted (renamed first, then removed)
# PR_SET_PDEATHSIG from <sys/prctl.h>; libc is loaded now because a preexec_fn must not load
# libraries (it runs between fork and exec, possibly in a multi-threaded Ray worker)
_PR_SET_PDEATHSIG = 1
_LIBC = ctypes.CDLL(None) if sys.platform.startswith("linux") else None


def default_command() -> list[str]:
    """The trial command before its flags: this interpreter running ``evovla train``."""
    return [sys.executable, "-m", "evovla_sb3.cli", "train"]


def write_json(path: Path, data: Any) -> None:
    # default=str: a TOML spec may hold dates, which the records keep as text
    atomic_write_text(path, json.dumps(data, indent=1, sort_keys=True, default=str) + "\n")


def read_json(path: Path) -> dict | None:
    """The JSON object in ``path``, or None when it is missing or unreadable (a crash mid-write
    cannot leave half a file, since every record is written atomically)."""
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) else None


# ------------------------------------------------------------------------------ git pinning
def _git(repo: Path, *args: str) -> str:
    proc = subprocess.run(["git", "-C", str(repo), *args], capture_output=True, text=True)
    if proc.returncode != 0:
        raise StudyError(f"git {' '.join(args)} in {repo} failed: {proc.stderr.strip()}")
    return proc.stdout.strip()


def repo_root(repo: str | Path | None) -> Path:
    """The top of the git repository at ``repo`` (None: the one holding the running package)."""
    if repo is None:
        repo = Path(__file__).resolve().parents[1]
    if not Path(repo).is_dir():
        raise StudyError(f"--repo {repo} is not a folder")
    proc = subprocess.run(
        ["git", "-C", str(repo), "rev-parse", "--show-toplevel"], capture_output=True, text=True
    )
    if proc.returncode != 0:
        raise StudyError(f"{repo} is not in a git repository; pass --repo of the project's clone")
    return Path(proc.stdout.strip())


def pin_commit(
    root: Path, commit: str | None, recorded: str | None, allow_dirty: bool, repin: bool, console
) -> tuple[str, bool]:
    """The commit the study runs, and whether the tree was dirty when HEAD was pinned.

    ``commit`` None: the study's recorded commit when it has one (a re-run continues it), else
    HEAD, refused on a dirty tree unless ``allow_dirty``. A commit other than the recorded one
    is refused unless ``repin``.
    """
    if commit is None and recorded is not None and not repin:
        return recorded, False
    ref = commit or "HEAD"
    sha = _git(root, "rev-parse", "--verify", "--quiet", f"{ref}^{{commit}}")
    dirty = False
    if commit is None:
        changes = _git(root, "status", "--porcelain").splitlines()
        dirty = bool(changes)
        if dirty and not allow_dirty:
            raise StudyError(
                f"{root} has {len(changes)} uncommitted change(s); commit them, pass --commit "
                "REF, or --allow-dirty to pin HEAD without them"
            )
        if dirty:
            console.print(
                f"warning: pinning HEAD {sha[:12]}; the {len(changes)} uncommitted change(s) in "
                f"{root} are NOT in the study",
                highlight=False,
            )
    if recorded is not None and recorded != sha and not repin:
        raise StudyError(
            f"the study is pinned to {recorded[:12]}, not {sha[:12]}; pass --repin to rerun "
            "it at the new commit (every trial starts afresh)"
        )
    return sha, dirty


def ensure_worktree(root: Path, path: Path, sha: str) -> Path:
    """A detached git worktree of ``sha`` at ``path`` (made, reused, or moved to ``sha``).

    A reused worktree whose tracked files differ from its commit (a checkout that a kill
    interrupted: files or the index missing) is checked out again: the trials run the pinned
    commit exactly.
    """
    if path.exists():
        if not (path / ".git").exists():
            raise StudyError(f"{path} exists and is not a git worktree; remove it")
        proc = subprocess.run(
            ["git", "-C", str(path), "rev-parse", "HEAD"], capture_output=True, text=True
        )
        if proc.returncode != 0:  # e.g. a study folder copied from another machine
            raise StudyError(f"{path} is a broken git worktree ({proc.stderr.strip()}); remove it")
        if proc.stdout.strip() != sha or _git(path, "status", "--porcelain", "-uno"):
            _git(path, "checkout", "--quiet", "--force", "--detach", sha)
        return path
    path.parent.mkdir(parents=True, exist_ok=True)
    _git(root, "worktree", "prune")  # forget worktrees whose folders were deleted
    _git(root, "worktree", "add", "--quiet", "--detach", str(path), sha)
    return path


def pinned_env(worktree: Path, extra: dict[str, str] | None = None) -> dict[str, str]:
    """The environment of a pinned subprocess: the worktree first on ``PYTHONPATH``."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(worktree), env.get("PYTHONPATH")) if p)
    env.update(extra or {})
    return env


# the pinned code resolves the configs and says where it imports evovla_sb3 from
_RESOLVE = """
import dataclasses, json, sys
import evovla_sb3
from evovla_sb3.errors import EvoVLAError
from evovla_sb3.training.config import config_from_dict
out = {"package": evovla_sb3.__file__, "configs": [], "error": None}
for item in json.loads(sys.stdin.read()):
    try:
        out["configs"].append(config_from_dict(item["data"], item["source"]).to_dict())
    except EvoVLAError as err:
        out["error"] = str(err)
        break
print(json.dumps(out))
"""


def resolve_pinned(worktree: Path, trials: list[Trial], cwd: Path, sha: str) -> None:
    """Fill ``trial.config`` with the pinned code's resolved config; check it is what runs."""
    payload = json.dumps([{"data": t.overrides, "source": t.source} for t in trials])
    proc = subprocess.run(
        [sys.executable, "-c", _RESOLVE],
        input=payload,
        capture_output=True,
        text=True,
        cwd=cwd,
        env=pinned_env(worktree),
    )
    lines = proc.stdout.strip().splitlines()
    if proc.returncode != 0 or not lines:
        tail = (proc.stderr.strip().splitlines() or ["no output"])[-1]
        raise StudyError(f"the pinned code ({sha[:12]}) cannot resolve the configs: {tail}")
    out = json.loads(lines[-1])
    package = Path(out["package"]).resolve()
    if not package.is_relative_to(worktree.resolve()):
        raise StudyError(
            f"trials would import evovla_sb3 from {package}, not from the pinned worktree "
            f"{worktree}; check PYTHONPATH and .pth files of this environment"
        )
    if out["error"]:
        raise StudyError(f"{out['error']} (at the pinned commit {sha[:12]})")
    for trial, config in zip(trials, out["configs"], strict=True):
        trial.config = config


# ------------------------------------------------------------------------------ planning
def has_bundle(run_dir: Path) -> bool:
    """Whether ``run_dir/checkpoints`` holds a complete bundle (as ``latest_bundle`` sees it:
    a ``step_N`` folder with its ``bundle.json``, which is written last)."""
    folder = run_dir / "checkpoints"
    return folder.is_dir() and any(
        c.name.startswith("step_") and (c / "bundle.json").is_file() for c in folder.iterdir()
    )


def published_path(results_dir: Path, trial: Trial) -> Path:
    """Where the results folder keeps a trial's report: ``<task>/<method>/seed<k>.json``."""
    return results_dir / trial.task / trial.method / f"seed{trial.seed}.json"


def _matches(meta: dict | None, chash: str, sha: str) -> bool:
    return bool(meta) and meta.get("config_hash") == chash and meta.get("commit") == sha


def plan_trials(
    trials: list[Trial],
    study_dir: Path,
    results_dir: Path,
    sha: str,
    command: list[str],
    cache,
    trust_pickle: bool = False,
) -> list[dict]:
    """One job per trial (plain data, so Ray can ship it) with its ``action``: ``skip``,
    ``resume`` or ``fresh``; ``publish`` marks finished ones whose report is not yet copied;
    ``trust_pickle`` resumes trials from bundles that need unpickling (``--trust-pickle``)."""
    jobs = []
    for trial in trials:
        trial_dir = study_dir / "trials" / trial.trial_id
        chash = config_hash(trial.config)
        record = read_json(trial_dir / "trial.json")
        copy = read_json(published_path(results_dir, trial))
        same = _matches(record, chash, sha)
        done = same and record.get("status") == STATUS_FINISHED
        done = done and (trial_dir / "run" / "report.json").is_file()
        published = _matches((copy or {}).get("study_trial"), chash, sha)
        if done or published:
            action = "skip"
        elif same and has_bundle(trial_dir / "run"):
            action = "resume"
        else:
            action = "fresh"
        jobs.append(
            {
                "trial_id": trial.trial_id,
                "task": trial.task,
                "method": trial.method,
                "seed": trial.seed,
                "trial_dir": str(trial_dir),
                "results_dir": str(results_dir),
                "config": trial.config,
                "config_hash": chash,
                "commit": sha,
                "worktree": str(study_dir / "code"),
                "cache": str(cache),
                "command": list(command),
                "env": {},
                "action": action,
                "publish": done and not published,
                "trust_pickle": trust_pickle,
            }
        )
    return jobs


# ------------------------------------------------------------------------------ one trial
def _die_with_parent() -> None:
    # a trial outliving a killed runner would keep writing into the run folder that the next
    # invocation resumes; the kernel kills it when the thread that started it exits
    if _LIBC is not None:
        _LIBC.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL)


def publish(job: dict, report: dict) -> Path:
    """Copy a finished trial's report into the results folder, with the trial's identity."""
    trial = Trial(job["task"], job["method"], job["seed"], {}, "")
    study_trial = {k: job[k] for k in ("trial_id", "commit", "config_hash")}
    path = published_path(Path(job["results_dir"]), trial)
    write_json(path, {**report, "study_trial": study_trial})
    return path


def _summary(report: dict) -> dict:
    final, bc = report.get("final") or {}, report.get("bc_only") or {}
    return {"final_sr": final.get("success_rate"), "bc_only_sr": bc.get("success_rate")}


def run_trial(job: dict) -> dict:
    """Run (or resume) one trial to its end; returns its ``trial.json`` record.

    Never raises for a failed training run: the record says ``failed`` with the exit code and
    the log's last line, so one bad trial does not stop the others.
    """
    trial_dir, run_dir = Path(job["trial_dir"]), Path(job["trial_dir"]) / "run"
    record = read_json(trial_dir / "trial.json") or {}
    if job["action"] == "skip":
        if job["publish"]:
            publish(job, json.loads((run_dir / "report.json").read_text()))
        return record
    resume = job["action"] == "resume"
    for trash in trial_dir.glob(f"{DELETING}*"):  # a deletion a kill interrupted
        shutil.rmtree(trash, ignore_errors=True)
    if not resume and run_dir.exists():  # another config or commit, or no bundle to continue
        # renamed first: a kill during the deletion leaves no half-deleted run folder whose
        # bundles the next invocation would try to resume
        trash = trial_dir / f"{DELETING}run-{os.getpid()}"
        os.replace(run_dir, trash)
        shutil.rmtree(trash)
    trial_dir.mkdir(parents=True, exist_ok=True)
    write_json(trial_dir / "config.json", job["config"])
    same = _matches(record, job["config_hash"], job["commit"])
    attempts = record.get("attempts", 0) if same else 0
    record = {
        **{k: job[k] for k in ("trial_id", "task", "method", "seed", "commit", "config_hash")},
        "config": job["config"],
        "status": STATUS_RUNNING,
        "attempts": attempts + 1,
        "resumed": resume,
    }
    write_json(trial_dir / "trial.json", record)
    argv = [*job["command"], "--config", str(trial_dir / "config.json"), "--out", str(run_dir)]
    argv += ["--cache", job["cache"], "--json"] + (["--resume"] if resume else [])
    if resume and job.get("trust_pickle"):
        argv.append("--trust-pickle")
    t0 = time.time()
    with open(trial_dir / "train.log", "a") as log:
        log.write(f"### attempt {record['attempts']}: {' '.join(argv)}\n")
        log.flush()
        proc = subprocess.run(
            argv,
            stdin=subprocess.DEVNULL,
            stdout=log,
            stderr=subprocess.STDOUT,
            cwd=trial_dir,  # not the repository: `python -m` puts the cwd first on sys.path
            env=pinned_env(Path(job["worktree"]), job["env"]),
            preexec_fn=_die_with_parent if _LIBC is not None else None,
        )
    report = read_json(run_dir / "report.json")
    record.update(returncode=proc.returncode, wall_s=round(time.time() - t0, 1))
    if proc.returncode == 0 and report is not None:
        record.update(status=STATUS_FINISHED, **_summary(report))
        publish(job, report)
    else:
        lines = [ln for ln in (trial_dir / "train.log").read_text().splitlines() if ln.strip()]
        record.update(status=STATUS_FAILED, error=lines[-1] if lines else "no output")
    write_json(trial_dir / "trial.json", record)
    return record


# ------------------------------------------------------------------------------ backends
@contextlib.contextmanager
def study_lock(study_dir: Path) -> Iterator[None]:
    """Refuse a second ``evovla compare`` on the same study folder while one runs (the lock
    goes with the process, SIGKILL included; trial subprocesses do not inherit it)."""
    study_dir.mkdir(parents=True, exist_ok=True)
    with open(study_dir / ".lock", "w") as fh:
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError as err:
            raise StudyError(f"another evovla compare is running on {study_dir}") from err
        yield


def run_jobs(
    jobs: list[dict],
    backend: str,
    study_dir: Path,
    console,
    address: str | None = None,
    cpus_per_trial: float = 1,
    max_concurrent: int = 1,
) -> list[dict]:
    """Run the jobs that are not ``skip`` with ``backend`` (``local`` or ``ray``); returns the
    trials' records in the jobs' order."""
    pending = [j for j in jobs if j["action"] != "skip"]
    for job in jobs:
        if job["action"] == "skip":
            run_trial(job)  # publishes a report the results folder lacks
    if max_concurrent > 1 and "OMP_NUM_THREADS" not in os.environ:
        # concurrent trials each spawning one thread per core would oversubscribe the machine
        for job in pending:
            job["env"]["OMP_NUM_THREADS"] = str(max(1, int(cpus_per_trial)))
    if backend == "local":
        for k, job in enumerate(pending, 1):
            console.print(
                f"[{k}/{len(pending)}] {job['trial_id']}: {job['action']}", highlight=False
            )
            record = run_trial(job)
            console.print(f"    {record['status']} in {record['wall_s']} s", highlight=False)
    elif backend == "ray":
        _run_ray(pending, study_dir, console, address, cpus_per_trial, max_concurrent)
    else:
        raise StudyError(f"backend {backend!r}; choose ray or local")
    return [read_json(Path(j["trial_dir"]) / "trial.json") or {} for j in jobs]


def _tune_trainable(config: dict) -> None:
    """Ray Tune's function trainable: one trial as a subprocess, then its final figures."""
    from ray import tune

    record = run_trial(config["job"])
    metrics = {k: record.get(k) for k in ("final_sr", "bc_only_sr", "returncode")}
    tune.report({k: v for k, v in metrics.items() if v is not None} | {"done": 1})


def _run_ray(pending, study_dir, console, address, cpus_per_trial, max_concurrent) -> None:
    tune = require("ray.tune", extra="ray", feature="evovla compare's ray backend")
    import ray

    if not pending:
        return
    started = not ray.is_initialized()
    if started:  # a running cluster with --address, else a local one on this machine
        ray.init(address=address, include_dashboard=False, log_to_driver=False)
    storage = study_dir / "ray"
    storage.mkdir(parents=True, exist_ok=True)
    # one Ray experiment per invocation: our records decide what runs, not Ray's restore
    name = f"attempt-{sum(1 for p in storage.iterdir() if p.is_dir()) + 1:03d}"
    tuner = tune.Tuner(
        tune.with_resources(_tune_trainable, {"cpu": cpus_per_trial}),
        param_space={"job": tune.grid_search(pending)},
        tune_config=tune.TuneConfig(
            max_concurrent_trials=max_concurrent,
            trial_dirname_creator=lambda t: t.trial_id,
        ),
        run_config=tune.RunConfig(name=name, storage_path=str(storage.resolve()), verbose=0),
    )
    console.print(
        f"ray: {len(pending)} trial(s), {max_concurrent} at a time, {cpus_per_trial} CPU each",
        highlight=False,
    )
    try:
        with contextlib.redirect_stdout(sys.stderr):  # stdout carries --json only
            tuner.fit()
    finally:
        if started:
            ray.shutdown()
