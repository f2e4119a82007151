"""Aggregating a study from its results folder: results.json, results.md and PNGs.

The input is only the results folder (``evovla compare --results``): ``study.json`` (the grid
and each trial's config hash) and one report per finished trial, ``<task>/<method>/seed<k>.json``
(the trial's ``report.json`` plus ``study_trial``). A report whose config hash or commit is not
the study's is left out and listed under ``excluded``.

Per task and method, over seeds: BC-only and final success rate, mean with a 95% t-interval
(``mean +- t_{0.975, n-1} s / sqrt(n)``, not clipped to [0, 1]; none for n = 1); the mean
hallucination rate (over seeds where it is defined); the paired gain of the final SR over the
same seed's BC-only SR; the environment steps until the SR of the learning curve first reaches
the start SR plus 10 points (the start SR is the BC-only SR, or the step-0 evaluation for
methods without BC), censored as ``> N`` when it never does; and the IQM of the final SR with
rliable's stratified-bootstrap 95% interval when there are at least 5 seeds. Against the
reference method: paired per-seed differences of the final SR (method minus reference, on the
seeds both ran), mean with a 95% t-interval.

Everything is a function of the reports alone and the bootstrap is seeded, so a study that was
interrupted and resumed aggregates to the same ``results.json`` as one that ran straight through.
"""

from __future__ import annotations

import json
import math
import re
import shutil
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from evovla_sb3.evaluation.statistics import sign_test_p
from evovla_sb3.extras import MissingExtraError, require
from evovla_sb3.fileio import atomic_savefig, atomic_write_text
from evovla_sb3.study.grid import StudyError

__all__ = [
    "aggregate",
    "load_results",
    "steps_to_gain",
    "steps_to_sr",
    "summarize",
    "t_interval",
]

GAIN_POINTS = 0.10  # "SR exceeds the start SR by 10 points"
PAPER_TARGET_SR = 0.5  # the paper's sample efficiency: steps to 50% SR
MIN_IQM_SEEDS = 5
IQM_REPS = 10_000
BOOTSTRAP_SEED = 0
_SEED_FILE = re.compile(r"^seed(\d+)\.json$")
INTERVALS = (
    "95% t-intervals over seeds (mean +- t_0.975,n-1 * s / sqrt(n), not clipped); IQM: rliable "
    f"stratified bootstrap, percentile, {IQM_REPS} reps, seed {BOOTSTRAP_SEED}, n >= "
    f"{MIN_IQM_SEEDS} seeds only"
)


def t_interval(values: list[float]) -> dict[str, Any]:
    """Mean and 95% t-interval of ``values`` (``ci95`` None for fewer than 2 values).

    >>> [round(v, 4) for v in t_interval([0.2, 0.4])["ci95"]]  # 0.3 +- 12.706 * 0.1414 / 1.414
    [-0.9706, 1.5706]
    """
    from scipy import stats

    n = len(values)
    if n == 0:
        return {"n": 0, "mean": None, "ci95": None}
    mean = float(np.mean(values))
    if n < 2:
        return {"n": 1, "mean": mean, "ci95": None}
    half = float(stats.t.ppf(0.975, n - 1) * np.std(values, ddof=1) / math.sqrt(n))
    return {"n": n, "mean": mean, "ci95": [mean - half, mean + half]}


def load_results(results_dir: str | Path) -> tuple[dict, dict, list[str]]:
    """``(study meta, {(task, method, seed): report}, excluded file names)`` of a results folder."""
    root = Path(results_dir)
    meta = json.loads((root / "study.json").read_text()) if (root / "study.json").is_file() else {}
    expected = {t["trial_id"]: t["config_hash"] for t in meta.get("trials", [])}
    reports, excluded = {}, []
    for path in sorted(root.glob("*/*/seed*.json")):
        task, method, match = path.parent.parent.name, path.parent.name, _SEED_FILE.match(path.name)
        try:
            report = json.loads(path.read_text())
            info = report.get("study_trial", {})
            float(report["final"]["success_rate"])
        except (ValueError, KeyError, TypeError, AttributeError):
            match = None
        if match is None:
            excluded.append(path.relative_to(root).as_posix())  # not a trial report
            continue
        seed = int(match.group(1))
        trial_id = f"{task}/{method}/seed{seed}"
        if meta and (
            expected.get(trial_id) != info.get("config_hash")
            or info.get("commit") != meta.get("commit")
        ):
            excluded.append(path.relative_to(root).as_posix())  # stale: another config / code
            continue
        reports[(task, method, seed)] = report
    return meta, reports, excluded


def _start_sr(report: dict) -> float:
    if report.get("bc_only"):
        return float(report["bc_only"]["success_rate"])
    curve = sorted(report.get("learning_curve") or [], key=lambda c: c["step"])
    return float(curve[0]["success_rate"]) if curve else 0.0


def steps_to_gain(report: dict, points: float = GAIN_POINTS) -> dict[str, Any]:
    """Steps until the learning curve's SR reaches the start SR + ``points``, else censored.

    >>> r = {"bc_only": {"success_rate": 0.5}, "steps": 300, "learning_curve": [
    ...     {"step": 0, "success_rate": 0.5}, {"step": 100, "success_rate": 0.55},
    ...     {"step": 200, "success_rate": 0.6}]}
    >>> steps_to_gain(r)["steps"], steps_to_gain(r, 0.2)["text"]
    (200, '> 300')
    """
    return _steps_to(report, _start_sr(report) + points)


def steps_to_sr(report: dict, target: float = PAPER_TARGET_SR) -> dict[str, Any] | None:
    """The paper's sample efficiency: steps until the curve's SR reaches ``target`` (censored
    when it never does); None for a run that started at or above it (nothing to measure).

    >>> r = {"bc_only": {"success_rate": 0.2}, "steps": 300, "learning_curve": [
    ...     {"step": 0, "success_rate": 0.2}, {"step": 100, "success_rate": 0.5}]}
    >>> steps_to_sr(r)["steps"], steps_to_sr(r, 0.6)["text"], steps_to_sr(r, 0.1)
    (100, '> 300', None)
    """
    if _start_sr(report) >= target - 1e-9:
        return None
    return _steps_to(report, target)


def _steps_to(report: dict, level: float) -> dict[str, Any]:
    start = _start_sr(report)
    total = int((report.get("config") or {}).get("total_steps") or report.get("steps") or 0)
    for point in sorted(report.get("learning_curve") or [], key=lambda c: c["step"]):
        if point["success_rate"] >= level - 1e-9:  # float noise of x/episodes
            return {
                "start_sr": start,
                "steps": int(point["step"]),
                "censored_at": None,
                "text": str(int(point["step"])),
            }
    return {"start_sr": start, "steps": None, "censored_at": total, "text": f"> {total}"}


def _median_steps(rows: list[dict]) -> str:
    """Median over seeds with censored values as +inf (so it is "> N" if half did not reach)."""
    values = sorted(math.inf if r["steps"] is None else r["steps"] for r in rows)
    n = len(values)
    mid = values[n // 2] if n % 2 else (values[n // 2 - 1] + values[n // 2]) / 2
    if math.isinf(mid):
        return f"> {max(r['censored_at'] or 0 for r in rows)}"
    return f"{mid:g}"


def _iqm(scores: np.ndarray) -> dict[str, Any]:
    """IQM of ``scores`` (runs x tasks) with rliable's stratified-bootstrap 95% interval."""
    if scores.shape[0] < MIN_IQM_SEEDS:
        return {"iqm": None, "ci95": None, "note": f"n<{MIN_IQM_SEEDS}: not computed"}
    try:
        rly = require("rliable.library", extra="study", feature="the IQM column")
        metrics = require("rliable.metrics", extra="study", feature="the IQM column")
    except MissingExtraError as err:  # the rest of the aggregate needs no rliable
        return {"iqm": None, "ci95": None, "note": f"not computed: {err}"}

    with warnings.catch_warnings():  # arch deprecates the random_state that rliable passes
        warnings.simplefilter("ignore", FutureWarning)
        point, interval = rly.get_interval_estimates(
            {"m": scores},
            lambda x: np.array([metrics.aggregate_iqm(x)]),
            reps=IQM_REPS,
            random_state=np.random.RandomState(BOOTSTRAP_SEED),
        )
    lo, hi = interval["m"][:, 0]
    return {"iqm": float(point["m"][0]), "ci95": [float(lo), float(hi)], "note": None}


def _method_summary(runs: dict[int, dict]) -> dict[str, Any]:
    seeds = sorted(runs)
    final = [runs[s]["final"]["success_rate"] for s in seeds]
    with_bc = [s for s in seeds if runs[s].get("bc_only")]
    bc = [runs[s]["bc_only"]["success_rate"] for s in with_bc]
    hr = [runs[s]["final"].get("hr") for s in seeds]
    hr = [h for h in hr if h is not None]
    steps = [steps_to_gain(runs[s]) for s in seeds]
    to_target = [r for r in (steps_to_sr(runs[s]) for s in seeds) if r is not None]
    pairs = [runs[s]["final_vs_bc_only"] for s in seeds if runs[s].get("final_vs_bc_only")]
    return {
        "seeds": seeds,
        "n": len(seeds),
        "final_sr": {**t_interval(final), "values": final},
        "bc_only_sr": {**t_interval(bc), "values": bc},
        "gain_over_bc_only": t_interval(
            [runs[s]["final"]["success_rate"] - runs[s]["bc_only"]["success_rate"] for s in with_bc]
        ),
        "hr": {"mean": float(np.mean(hr)) if hr else None, "n": len(hr)},
        "steps_to_start_plus_10": {
            "per_seed": steps,
            "reached": sum(r["steps"] is not None for r in steps),
            "median": _median_steps(steps),
        },
        "episodes_vs_bc_only": _pooled_sign_test(pairs),
        "steps_to_50": {  # only the seeds that started below 50% SR
            "per_seed": to_target,
            "applicable": len(to_target),
            "reached": sum(r["steps"] is not None for r in to_target),
            "median": _median_steps(to_target) if to_target else "n/a",
        },
        "iqm_final_sr": _iqm(np.array(final, dtype=float).reshape(-1, 1)),
    }


def _pooled_sign_test(pairs: list[dict]) -> dict[str, Any]:
    """Episodes PPO gained and lost against the same run's clone, summed over seeds, and the
    exact sign test of the sums (each run's final and BC-only evaluations share their seeds)."""
    gained = sum(p["gained"] for p in pairs)
    lost = sum(p["lost"] for p in pairs)
    p_value = sign_test_p(gained, lost)
    return {"runs": len(pairs), "gained": gained, "lost": lost, "p_value": p_value}


def summarize(meta: dict, reports: dict, reference: str | None = None) -> dict[str, Any]:
    """The study's aggregate (the content of ``results.json``); see the module docstring."""
    tasks = meta.get("tasks") or sorted({k[0] for k in reports})
    methods = meta.get("methods") or sorted({k[1] for k in reports})
    if reference is not None and methods and reference not in methods:
        raise StudyError(f"--reference {reference!r} is not a method; choose one of {methods}")
    reference = reference or meta.get("reference")
    if reference is None:
        reference = "bc_ppo" if "bc_ppo" in methods else methods[0] if methods else None
    out: dict[str, Any] = {"study": meta.get("name"), "commit": meta.get("commit")}
    out.update(reference=reference, intervals=INTERVALS, gain_points=GAIN_POINTS, tasks={})
    for task in tasks:
        runs = {m: {k[2]: r for k, r in reports.items() if k[:2] == (task, m)} for m in methods}
        row = {m: _method_summary(runs[m]) for m in methods if runs[m]}
        paired = {}
        for m in row:
            common = sorted(set(runs[m]) & set(runs.get(reference, {})))
            if m == reference or not common:
                continue
            diffs = [
                runs[m][s]["final"]["success_rate"] - runs[reference][s]["final"]["success_rate"]
                for s in common
            ]
            paired[m] = {"seeds": common, **t_interval(diffs), "values": diffs}
        out["tasks"][task] = {"methods": row, "paired_vs_reference": paired}
    # IQM over runs x tasks per method, where every task ran the same seeds
    out["iqm_all_tasks"] = {}
    for m in methods:
        seed_sets = {tuple(sorted(k[2] for k in reports if k[:2] == (t, m))) for t in tasks}
        if len(tasks) > 1 and len(seed_sets) == 1 and next(iter(seed_sets)):
            (seeds,) = seed_sets
            scores = [[reports[(t, m, s)]["final"]["success_rate"] for t in tasks] for s in seeds]
            out["iqm_all_tasks"][m] = _iqm(np.array(scores, dtype=float))
    expected = [t["trial_id"] for t in meta.get("trials", [])]
    found = {f"{t}/{m}/seed{s}" for t, m, s in reports}
    out["trials"] = {
        "expected": len(expected) or len(found),
        "found": len(found),
        "missing": [t for t in expected if t not in found],
    }
    return out


# ------------------------------------------------------------------------------ output
def _pm(stat: dict, pct: bool = True) -> str:
    if stat.get("mean") is None:
        return "n/a"
    fmt = (lambda v: f"{v:.1%}") if pct else (lambda v: f"{v:+.3f}")
    ci = stat.get("ci95")
    return fmt(stat["mean"]) + ("" if ci is None else f" [{fmt(ci[0])}, {fmt(ci[1])}]")


def _iqm_text(stat: dict) -> str:
    if stat["iqm"] is None:
        return stat["note"]
    return f"{stat['iqm']:.1%} [{stat['ci95'][0]:.1%}, {stat['ci95'][1]:.1%}]"


def to_markdown(results: dict, figures: list[str]) -> str:
    """``results.md``: one table per task, the paired differences, and the figures."""
    ref = results["reference"]
    commit = (results.get("commit") or "unknown")[:12]
    lines = [f"# Study `{results['study']}`", ""]
    lines += [f"Pinned commit `{commit}`; reference method `{ref}`. {results['intervals']}.", ""]
    if results["trials"]["missing"]:
        lines += [f"Missing trials: {', '.join(results['trials']['missing'])}.", ""]
    for task, block in results["tasks"].items():
        lines += [f"## {task}", ""]
        lines += [
            "| method | n | BC-only SR | final SR | final - BC-only (paired) | HR | steps to "
            "start SR + 10 pts (median; reached) | steps to 50% SR (median; reached of seeds "
            "starting below) | episodes gained / lost vs BC-only (all seeds; sign test) | "
            "IQM final SR |",
            "|---|---|---|---|---|---|---|---|---|---|",
        ]
        for m, s in block["methods"].items():
            hr = "n/a" if s["hr"]["mean"] is None else f"{s['hr']['mean']:.2f}"
            st, half, ep = s["steps_to_start_plus_10"], s["steps_to_50"], s["episodes_vs_bc_only"]
            episodes = (
                f"+{ep['gained']} / -{ep['lost']}; p = {ep['p_value']:.2g}" if ep["runs"] else "n/a"
            )
            lines.append(
                f"| {m} | {s['n']} | {_pm(s['bc_only_sr'])} | {_pm(s['final_sr'])} | "
                f"{_pm(s['gain_over_bc_only'], False)} | {hr} | {st['median']}; "
                f"{st['reached']}/{s['n']} | {half['median']}; "
                f"{half['reached']}/{half['applicable']} | {episodes} | "
                f"{_iqm_text(s['iqm_final_sr'])} |"
            )
        if block["paired_vs_reference"]:
            lines += ["", f"Final SR minus `{ref}`'s on the same seed:", ""]
            lines += ["| method | seeds | mean difference [95% CI] |", "|---|---|---|"]
            for m, d in block["paired_vs_reference"].items():
                seeds = ", ".join(map(str, d["seeds"]))
                lines.append(f"| {m} | {seeds} | {_pm(d, False)} |")
        lines += [""] + [f"![{f}]({f})" for f in figures if f.endswith(f"_{task}.png")] + [""]
    if results["iqm_all_tasks"]:
        lines += ["## All tasks", "", "| method | IQM final SR (runs x tasks) |", "|---|---|"]
        lines += [f"| {m} | {_iqm_text(s)} |" for m, s in results["iqm_all_tasks"].items()]
        lines.append("")
    return "\n".join(lines)


def write_figures(results: dict, reports: dict, out: Path) -> list[str]:
    """Per task: SR learning curves (mean over seeds, band min to max) and final SR bars."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = []
    for task, block in results["tasks"].items():
        fig, ax = plt.subplots(figsize=(6, 3.5))
        for k, (m, s) in enumerate(block["methods"].items()):
            curves = [
                sorted(
                    reports[(task, m, seed)].get("learning_curve") or [], key=lambda c: c["step"]
                )
                for seed in s["seeds"]
            ]
            grid = sorted({c["step"] for curve in curves for c in curve})
            if not grid:
                continue
            ys = np.array(
                [
                    np.interp(grid, [c["step"] for c in cv], [c["success_rate"] for c in cv])
                    for cv in curves
                    if cv
                ]
            )
            ax.plot(grid, ys.mean(0), color=f"C{k}", label=f"{m} (n={len(ys)})")
            ax.fill_between(grid, ys.min(0), ys.max(0), color=f"C{k}", alpha=0.2)
        ax.set(xlabel="environment steps", ylabel="success rate", ylim=(-0.02, 1.02))
        ax.set_title(f"{task}: SR, mean over seeds (band: min to max)")
        ax.legend(fontsize=7, loc="best")
        fig.tight_layout()
        names.append(f"learning_curves_{task}.png")
        atomic_savefig(fig, out / names[-1], dpi=100)
        plt.close(fig)

        fig, ax = plt.subplots(figsize=(6, 3.5))
        methods = list(block["methods"])
        for k, m in enumerate(methods):
            s = block["methods"][m]["final_sr"]
            ci = s["ci95"] or [s["mean"], s["mean"]]
            err = [[s["mean"] - ci[0]], [ci[1] - s["mean"]]]
            ax.bar(k, s["mean"], yerr=err, color=f"C{k}", capsize=4)
            ax.scatter([k] * len(s["values"]), s["values"], color="k", s=8, zorder=3)
            bc = block["methods"][m]["bc_only_sr"]["mean"]
            if bc is not None:
                ax.hlines(bc, k - 0.4, k + 0.4, colors="grey", linestyles="--")
        ax.set_xticks(range(len(methods)), methods, rotation=20, fontsize=7)
        ax.set(ylabel="final SR", ylim=(-0.02, 1.02))
        ax.set_title(f"{task}: final SR, 95% t-interval; dots: seeds, dashes: BC-only")
        fig.tight_layout()
        names.append(f"final_sr_{task}.png")
        atomic_savefig(fig, out / names[-1], dpi=100)
        plt.close(fig)
    return names


def aggregate(
    results_dir: str | Path, reference: str | None = None, copy_to: str | Path | None = None
) -> dict[str, Any]:
    """Write ``results.json``, ``results.md`` and the PNGs into ``results_dir`` (and copies into
    ``copy_to``, the study folder); returns the aggregate with ``excluded`` and ``figures``."""
    root = Path(results_dir)
    meta, reports, excluded = load_results(root)
    results = summarize(meta, reports, reference)
    results["excluded"] = excluded
    results["figures"] = write_figures(results, reports, root) if reports else []
    atomic_write_text(root / "results.json", json.dumps(results, indent=1, sort_keys=True) + "\n")
    atomic_write_text(root / "results.md", to_markdown(results, results["figures"]))
    if copy_to is not None:
        Path(copy_to).mkdir(parents=True, exist_ok=True)
        for name in ["results.json", "results.md", *results["figures"]]:
            shutil.copyfile(root / name, Path(copy_to) / name)
    return results
