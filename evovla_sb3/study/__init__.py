"""Studies: grids of ``evovla train`` trials at a pinned commit, resumable, aggregated.

* :mod:`~evovla_sb3.study.grid`: the study spec (TOML) and its expansion into trials;
* :mod:`~evovla_sb3.study.runner`: the pinned git worktree, one subprocess per trial, the
  ``local`` and ``ray`` backends and the records that make a killed study resumable;
* :mod:`~evovla_sb3.study.aggregate`: results.json / results.md / PNGs from the results folder.

:func:`run_study` is what ``evovla compare`` runs; docs/results.md describes a study end to end.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from evovla_sb3.extras import require
from evovla_sb3.study.grid import StudyError, StudySpec, Trial, config_hash, expand, load_spec

__all__ = [
    "StudyError",
    "StudySpec",
    "Trial",
    "config_hash",
    "expand",
    "load_spec",
    "run_study",
    "summary_line",
]


def pick_reference(spec: StudySpec, reference: str | None) -> str:
    """``reference``, else the spec's, else ``bc_ppo`` when it is a method, else the first."""
    ref = reference or spec.reference or ("bc_ppo" if "bc_ppo" in spec.methods else None)
    ref = ref or next(iter(spec.methods))
    if ref not in spec.methods:
        raise StudyError(
            f"--reference {ref!r} is not a method; choose one of {', '.join(spec.methods)}"
        )
    return ref


def _study_meta(spec: StudySpec, trials: list[Trial], sha: str, reference: str) -> dict:
    return {
        "name": spec.name,
        "commit": sha,
        "reference": reference,
        "tasks": spec.tasks,
        "methods": list(spec.methods),
        "spec": spec.raw,
        "trials": [
            {
                "trial_id": t.trial_id,
                "task": t.task,
                "method": t.method,
                "seed": t.seed,
                "config_hash": config_hash(t.config),
            }
            for t in trials
        ],
    }


def run_study(
    spec_path: str | Path,
    study_dir: str | Path | None = None,
    results_dir: str | Path | None = None,
    *,
    commit: str | None = None,
    repo: str | Path | None = None,
    allow_dirty: bool = False,
    repin: bool = False,
    backend: str = "ray",
    address: str | None = None,
    cpus_per_trial: float = 1,
    max_concurrent: int = 1,
    cache: str | Path | None = None,
    reference: str | None = None,
    trial_command: list[str] | None = None,
    trust_pickle: bool = False,
    console=None,
) -> dict[str, Any]:
    """Run (or continue) the study of ``spec_path``; aggregate; return a summary.

    Every input is checked before any trial starts (:class:`StudyError`, CLI exit 2). The
    summary's ``failed`` lists the trials that did not finish (CLI exit 1 when not empty).
    ``trial_command`` replaces ``python -m evovla_sb3.cli train`` (tests use a fake trainer).
    ``trust_pickle``: trials resume from bundles written before safe bundles (``evovla train
    --resume --trust-pickle``); without it such a trial fails and names ``evovla bundle upgrade``.
    """
    from rich.console import Console

    from evovla_sb3.study import aggregate, runner

    console = console or Console(stderr=True)
    spec = load_spec(spec_path)
    trials = expand(spec)  # validated by the installed code: fast errors naming the key
    ref = pick_reference(spec, reference)
    study_dir = Path(study_dir or Path("runs/compare") / spec.name).resolve()
    results_dir = Path(results_dir or Path("results") / spec.name).resolve()
    if backend not in ("ray", "local"):
        raise StudyError(f"--backend {backend!r}; choose ray or local")
    if backend == "ray":
        # refused before the study folder is made
        require("ray.tune", extra="ray", feature="the ray backend (--backend local needs none)")
    # cache_root of the training pipeline, without importing it; absolute so that every trial
    # (and every Ray worker) shares one cache
    cache = Path(cache or os.environ.get("EVOVLA_CACHE") or Path.home() / ".cache" / "evovla")
    with runner.study_lock(study_dir):
        record = runner.read_json(study_dir / "study.json")
        if record and record.get("name") != spec.name:
            raise StudyError(f"{study_dir} holds study {record.get('name')!r}, not {spec.name!r}")
        if not record:
            # continued on another machine or checkout: the results folder carries the pin
            record = runner.read_json(results_dir / "study.json")
            if record and record.get("name") != spec.name:
                raise StudyError(
                    f"{results_dir} holds results of study {record.get('name')!r}, not "
                    f"{spec.name!r}; pass --results with this study's folder"
                )
        root = runner.repo_root(repo)
        recorded = record.get("commit") if record else None
        sha, dirty = runner.pin_commit(root, commit, recorded, allow_dirty, repin, console)
        worktree = runner.ensure_worktree(root, study_dir / "code", sha)
        runner.resolve_pinned(worktree, trials, study_dir, sha)  # the configs the pin trains
        meta = _study_meta(spec, trials, sha, ref)
        runner.write_json(
            study_dir / "study.json",
            {**meta, "repo": str(root), "spec_file": str(spec_path), "dirty_at_pin": dirty},
        )
        results_dir.mkdir(parents=True, exist_ok=True)
        runner.write_json(results_dir / "study.json", meta)  # portable: no local paths
        command = trial_command or runner.default_command()
        jobs = runner.plan_trials(
            trials, study_dir, results_dir, sha, command, cache.resolve(), trust_pickle
        )
        counts = {a: sum(j["action"] == a for j in jobs) for a in ("skip", "resume", "fresh")}
        console.print(
            f"study {spec.name} at {sha[:12]}: {len(jobs)} trial(s); {counts['skip']} finished, "
            f"{counts['resume']} to resume, {counts['fresh']} to start",
            highlight=False,
        )
        records = runner.run_jobs(
            jobs, backend, study_dir, console, address, cpus_per_trial, max_concurrent
        )
        results = aggregate.aggregate(results_dir, ref, copy_to=study_dir)
    # a skipped trial is finished (its record, or its report in the results folder, says so)
    failed = [
        j["trial_id"]
        for j, r in zip(jobs, records, strict=True)
        if j["action"] != "skip" and r.get("status") != "finished"
    ]
    return {
        "name": spec.name,
        "commit": sha,
        "study_dir": str(study_dir),
        "results_dir": str(results_dir),
        "trials": len(jobs),
        "skipped": counts["skip"],
        "resumed": counts["resume"],
        "started": counts["fresh"],
        "failed": failed,
        "results": results,
    }


def summary_line(summary: dict) -> str:
    """The ``--json`` line of ``evovla compare``: the summary without the full aggregate."""
    results = summary["results"]
    brief = {
        task: {
            m: {
                "n": s["n"],
                "final_sr": s["final_sr"]["mean"],
                "bc_only_sr": s["bc_only_sr"]["mean"],
            }
            for m, s in block["methods"].items()
        }
        for task, block in results["tasks"].items()
    }
    out = {k: v for k, v in summary.items() if k != "results"}
    return json.dumps({**out, "reference": results["reference"], "summary": brief})
