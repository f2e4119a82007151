"""The training report: ``out/report.json`` and its figures (matplotlib, Agg backend).

The history a run accumulates (and every checkpoint bundle carries, so a resumed run reports
its whole curve) is a plain JSON dict::

    {"evals":    [{"step", "success_rate", "hr", "hr_above_theta", "episodes", ...}, ...],
     "rollouts": [{"step", "reward_extrinsic", "reward_stage", ...}, ...],   # means per rollout
     "phases":   {"prepare_demos": s, "prepare_dictionary": s, "prepare_evaluator": s,
                  "bc": s, "ppo": s, "eval": s},
     "bc":       {"losses": [...], "critic": {...}, "bc_only": {eval json}}}

:func:`build_report` adds the final evaluation (SR with its 95% Wilson interval, HR), the
BC-only SR and the sample efficiency: environment steps to 50% SR from the periodic
evaluations, censored ("not reached by N") when no evaluation reached it (DESIGN section 7).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

from evovla_sb3.evaluation.statistics import SR_TARGET, paired_sign_test, sample_efficiency, wilson
from evovla_sb3.fileio import atomic_savefig, atomic_write, atomic_write_text

__all__ = [
    "build_report",
    "new_history",
    "reward_balance_warnings",
    "sample_efficiency",
    "terms_by_stage",
    "write_figures",
    "write_report",
]

PHASES = ("prepare_demos", "prepare_dictionary", "prepare_evaluator", "bc", "ppo", "eval")


def new_history() -> dict:
    return {"evals": [], "rollouts": [], "phases": {p: 0.0 for p in PHASES}, "bc": {}}


#: the intrinsic terms compared for balance: each as it enters r_i, curiosity net of the
#: exploration budget (the budget exists to take curiosity back, so apart they would always
#: look unbalanced)
BALANCE_TERMS = ("reward_stage", "reward_curiosity", "reward_progress")
BALANCE_RATIO = 10.0


def reward_balance_warnings(rollouts: list[dict], ratio: float = BALANCE_RATIO) -> list[dict]:
    """Windows (rollouts, merged when consecutive) where one intrinsic term's mean magnitude is
    ``ratio`` times or more that of every other: a term that dominates by accident.

    >>> rows = [{"step": 512, "reward_stage": 0.005, "reward_curiosity": 0.1},
    ...         {"step": 1024, "reward_stage": 0.005, "reward_curiosity": 0.1},
    ...         {"step": 1536, "reward_stage": 0.05, "reward_curiosity": 0.1}]
    >>> reward_balance_warnings(rows)[0]["text"]
    'reward_curiosity is 20x reward_stage over steps 512-1024 (2 rollouts)'
    """
    flagged = []
    for row in rollouts:
        sizes = {}
        for key in BALANCE_TERMS:
            if row.get(key) is not None:
                value = row[key]
                if key == "reward_curiosity":
                    value += row.get("reward_budget") or 0.0
                sizes[key] = abs(value)
        if len(sizes) < 2:
            flagged.append(None)
            continue
        top = max(sizes, key=sizes.get)
        second = max(v for k, v in sizes.items() if k != top)
        hit = sizes[top] > 0 and sizes[top] >= ratio * second
        runner = max((k for k in sizes if k != top), key=sizes.get)
        flagged.append((top, runner, sizes[top] / max(second, 1e-12)) if hit else None)
    out: list[dict] = []
    for index, (row, flag) in enumerate(zip(rollouts, flagged, strict=True)):
        if flag is None:
            continue
        term, other, factor = flag
        if out and out[-1]["term"] == term and flagged[index - 1] is not None:
            out[-1].update(to_step=row["step"], rollouts=out[-1]["rollouts"] + 1)
            out[-1]["ratio"] = min(out[-1]["ratio"], factor)
        else:
            out.append(dict(term=term, over=other, ratio=factor, from_step=row["step"],
                            to_step=row["step"], rollouts=1))  # fmt: skip
    for w in out:
        w["ratio"] = round(w["ratio"], 1)
        w["text"] = (
            f"{w['term']} is {w['ratio']:g}x {w['over']} over steps {w['from_step']}-"
            f"{w['to_step']} ({w['rollouts']} rollout{'s' if w['rollouts'] > 1 else ''})"
        )
    return out


def terms_by_stage(history: dict) -> dict[str, dict]:
    """Mean per step of every reward term while the tracker was in each stage (PPO rollouts)."""
    out = {}
    for stage, row in sorted(history.get("terms_by_stage", {}).items(), key=lambda kv: int(kv[0])):
        steps = max(row["steps"], 1)
        out[stage] = {
            "steps": row["steps"],
            **{k: v / steps for k, v in row.items() if k != "steps"},
        }
    return out


def build_report(history: dict, final: dict, config: dict, step: int, extra: dict) -> dict:
    """The report dict: config, final SR (95% Wilson interval), HR, BC-only SR, efficiency."""
    successes = int(sum(final.get("successes", [])))
    episodes = int(final.get("episodes", 0))
    bc_only = history.get("bc", {}).get("bc_only")
    if bc_only is not None:
        n = bc_only["episodes"]
        bc_only = {
            "success_rate": bc_only["success_rate"],
            "success_rate_ci95": list(wilson(int(sum(bc_only["successes"])), n)),
            "episodes": n,
            "hr": bc_only.get("hr"),
            "stage_progress": bc_only.get("stage_progress"),
            "executor": bc_only.get("executor", "first"),
        }
    return {
        "task": config["task"],
        "baseline": config["baseline"],
        "ablations": config["ablations"],
        "steps": int(step),
        "final": {
            "success_rate": final.get("success_rate", 0.0),
            "success_rate_ci95": list(wilson(successes, episodes)),
            "episodes": episodes,
            "hr": final.get("hr"),
            "hr_above_theta": final.get("hr_above_theta"),
            "stage_progress": final.get("stage_progress"),
            "hr_stage_map": final.get("hr_stage_map"),
            "hr_evaluator": final.get("hr_evaluator"),
            "executor": final.get("executor", "first"),
        },
        "bc_only": bc_only,
        "final_vs_bc_only": _paired(history.get("bc", {}).get("bc_only"), final),
        "sample_efficiency": sample_efficiency(history["evals"], step),
        "learning_curve": _curve(history["evals"], final, step),
        "reward_terms": history["rollouts"],
        "reward_terms_by_stage": terms_by_stage(history),
        "reward_warnings": reward_balance_warnings(history["rollouts"]),
        "wall_time_s": {k: round(v, 1) for k, v in history["phases"].items()},
        "wall_time_total_s": round(sum(history["phases"].values()), 1),
        "bc": {k: v for k, v in history.get("bc", {}).items() if k != "bc_only"},
        "config": config,
        **extra,
    }


def _paired(bc_only: dict | None, final: dict) -> dict | None:
    """Final vs BC-only episode by episode when both ran the same held-out seeds (the default:
    ``bc_eval_episodes == eval_episodes``); None otherwise."""
    if bc_only is None or "successes" not in bc_only or "successes" not in final:
        return None
    if bc_only.get("seed") != final.get("seed"):  # episode i runs seed + i
        return None
    if len(bc_only["successes"]) != len(final["successes"]):
        return None
    return paired_sign_test(bc_only["successes"], final["successes"])


def _curve(evals: list[dict], final: dict, step: int) -> list[dict]:
    """Periodic evaluations plus the final one (at the last step), as the learning curve."""
    rows = [
        {
            "step": e["step"],
            "success_rate": e["success_rate"],
            "hr": e.get("hr"),
            "kind": "periodic",
        }
        for e in evals
    ]
    if final and (not rows or rows[-1]["step"] < step):
        rows.append(
            {
                "step": int(step),
                "success_rate": final["success_rate"],
                "hr": final.get("hr"),
                "kind": "final",
            }
        )
    return rows


def _nan(v):
    return math.nan if v is None else v


def write_figures(report: dict, out: str | Path) -> list[Path]:
    """Learning curve (SR, HR), reward terms per rollout and wall time per phase, as PNGs."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out)
    written = []
    curve = report["learning_curve"]
    fig, ax = plt.subplots(figsize=(6, 3.5))
    steps = [c["step"] for c in curve]
    ax.plot(steps, [c["success_rate"] for c in curve], "o-", label="success rate")
    ax.plot(steps, [_nan(c["hr"]) for c in curve], "s--", label="hallucination rate")
    ax.axhline(SR_TARGET, color="grey", lw=0.8, ls=":")
    ax.set(xlabel="environment steps", ylabel="fraction", ylim=(-0.02, 1.02))
    ax.set_title(f"{report['task']} / {report['baseline']}: periodic evaluation")
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    written.append(out / "learning_curve.png")
    atomic_savefig(fig, written[-1], dpi=100)
    plt.close(fig)

    terms = report["reward_terms"]
    keys = sorted({k for row in terms for k in row if k.startswith("reward_")})
    fig, ax = plt.subplots(figsize=(6, 3.5))
    for key in keys:
        ax.plot([r["step"] for r in terms], [_nan(r.get(key)) for r in terms], label=key[7:])
    ax.set(xlabel="environment steps", ylabel="mean per step", title="reward terms per rollout")
    if keys:
        ax.legend(loc="best", fontsize=7)
    fig.tight_layout()
    written.append(out / "reward_terms.png")
    atomic_savefig(fig, written[-1], dpi=100)
    plt.close(fig)

    by_stage = report.get("reward_terms_by_stage") or {}
    if by_stage:
        written.append(_stage_figure(plt, by_stage, out / "reward_terms_by_stage.png"))

    phases = report["wall_time_s"]
    fig, ax = plt.subplots(figsize=(6, 3))
    ax.barh(list(phases), list(phases.values()))
    ax.set(xlabel="seconds", title=f"wall time per phase (total {report['wall_time_total_s']} s)")
    fig.tight_layout()
    written.append(out / "wall_time.png")
    atomic_savefig(fig, written[-1], dpi=100)
    plt.close(fig)
    return written


def _stage_figure(plt, by_stage: dict, path: Path) -> Path:
    """Grouped bars: each intrinsic term's mean per step in each tracker stage."""
    import numpy as np

    stages = list(by_stage)
    keys = [k for k in (*BALANCE_TERMS, "reward_budget") if any(k in r for r in by_stage.values())]
    fig, ax = plt.subplots(figsize=(max(6, 0.35 * len(stages) * max(len(keys), 1)), 3.5))
    width = 0.8 / max(len(keys), 1)
    x = np.arange(len(stages))
    for j, key in enumerate(keys):
        values = [by_stage[s].get(key, 0.0) for s in stages]
        ax.bar(x + (j - (len(keys) - 1) / 2) * width, values, width, label=key[7:])
    ax.axhline(0, color="grey", lw=0.6)
    ax.set_xticks(x, [f"{s}\n({by_stage[s]['steps']})" for s in stages], fontsize=7)
    ax.set(xlabel="tracker stage (PPO steps spent in it)", ylabel="mean per step",
           title="intrinsic reward terms per stage")  # fmt: skip
    if keys:
        ax.legend(loc="best", fontsize=7)
    fig.tight_layout()
    atomic_savefig(fig, path, dpi=100)
    plt.close(fig)
    return path


def write_evaluations(evals: list[dict], episodes: int, out: str | Path) -> Path | None:
    """``out/evaluations.npz`` in the layout of SB3's EvalCallback (what rl-zoo3's plots read).

    ``timesteps`` (n_evals,), ``results`` (n_evals, episodes: extrinsic episode returns),
    ``ep_lengths`` and ``successes`` (same shape), from the evaluations of ``evals`` that ran
    ``episodes`` episodes: the periodic ones (and the BC-only and final ones when they ran as
    many), so the arrays are rectangular as SB3's are; one row per step (the last evaluation at
    it). None (nothing written) when there is none.
    """
    import numpy as np

    by_step = {e["step"]: e for e in evals if e.get("episodes") == episodes}  # the last per step
    rows = [by_step[s] for s in sorted(by_step) if "episode_returns" in by_step[s]]
    if not rows:
        return None
    arrays = {
        "timesteps": np.array([e["step"] for e in rows], np.int64),
        "results": np.array([e["episode_returns"] for e in rows], np.float64),
        "ep_lengths": np.array([e["episode_lengths"] for e in rows], np.int64),
        "successes": np.array([e["successes"] for e in rows], bool),
    }
    path = Path(out) / "evaluations.npz"
    return atomic_write(path, lambda tmp: np.savez(tmp, **arrays), suffix=".npz")


def write_report(report: dict, out: str | Path) -> Path:
    """Write ``out/report.json`` atomically (temp file, then rename)."""
    text = json.dumps(report, indent=1, default=_json_default) + "\n"
    return atomic_write_text(Path(out) / "report.json", text)


def _json_default(value):
    try:
        return float(value)
    except (TypeError, ValueError):
        return str(value)
