"""Scripted-expert figures per task: success, episode length, state and stage durations, replay.

For each task, the expert runs ``--seeds`` seeded episodes (state observations, no rendering):
success rate, episode length, the shortest expert state and the shortest ground-truth stage
segment (steps between consecutive stage completions), how often the ``MIN_STATE_STEPS`` floor
held a state whose goal was already met (``floor_waits``: a hidden timer the policy cannot see;
0 is the aim), and recoveries. ``--replay`` seeds are replayed from their actions and compared
observation by observation (bit-identical or not).

    python bench/expert_figures.py --seeds 50 [--pacing random] [--tasks stack] [--json out.json]
"""

from __future__ import annotations

import argparse
import itertools
import json
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.table import Table

from evovla_sb3.data.collect import PACING_STREAM
from evovla_sb3.envs import DISCOVERSE_L, make_env
from evovla_sb3.envs.expert import MIN_STATE_STEPS, Pacing, ScriptedExpert


def episode(env, seed: int, pacing: str = "fixed"):
    obs, _ = env.reset(seed=seed)
    if pacing == "random":  # the demos' random pacing: the same generator collection uses
        rng = np.random.default_rng([seed, PACING_STREAM])
        expert = ScriptedExpert(env, pacing=Pacing(), rng=rng)
    else:
        expert = ScriptedExpert(env)
    names, actions, observations, completions = [], [], [obs], []
    while True:
        action = expert.act()
        names.append(expert.state_name)
        obs, _, terminated, truncated, info = env.step(action)
        actions.append(action)
        observations.append(obs)
        completions.append(int(info["stage_gt"]))
        if terminated or truncated:
            break
    return expert, names, actions, observations, completions, bool(info["is_success"])


def replay_identical(env, seed: int, actions, observations) -> bool:
    obs, _ = env.reset(seed=seed)
    for step, action in enumerate(actions):
        if any(not np.array_equal(obs[k], observations[step][k]) for k in obs):
            return False
        obs, *_ = env.step(action)
    return all(np.array_equal(obs[k], observations[-1][k]) for k in obs)


def stage_segments(completions: list[int]) -> list[int]:
    """Steps between consecutive advances of ``stage_gt`` (one per completed stage)."""
    steps = [t for t in range(len(completions)) if t == 0 or completions[t] != completions[t - 1]]
    steps = [t for t in steps if completions[t] >= 0]
    starts = [-1, *steps[:-1]]
    return [b - a for a, b in zip(starts, steps, strict=True)]


def measure(task: str, seeds: int, replays: int, pacing: str = "fixed") -> dict:
    env = make_env(task, obs_mode="state")
    rows = []
    for seed in range(seeds):
        expert, names, actions, observations, completions, success = episode(env, seed, pacing)
        runs = [len(list(group)) for _, group in itertools.groupby(names)]
        identical = replay_identical(env, seed, actions, observations) if seed < replays else None
        rows.append(
            {
                "success": success,
                "length": len(actions),
                "min_state": min(runs),
                "min_stage": min(stage_segments(completions)),
                "floor_waits": expert.floor_waits,
                "regressions": expert.regressions,
                "replay_identical": identical,
            }
        )
    env.close()
    lengths = [r["length"] for r in rows]
    return {
        "task": task,
        "pacing": pacing,
        "seeds": seeds,
        "success_rate": float(np.mean([r["success"] for r in rows])),
        "length_median": float(np.median(lengths)),
        "length_range": [min(lengths), max(lengths)],
        "min_state_steps": min(r["min_state"] for r in rows),
        "min_stage_steps": min(r["min_stage"] for r in rows),
        "floor_waits_per_episode": float(np.mean([r["floor_waits"] for r in rows])),
        "regressions": int(sum(r["regressions"] for r in rows)),
        "replays_identical": [r["replay_identical"] for r in rows[:replays]],
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=50)
    parser.add_argument("--replay", type=int, default=5, help="seeds replayed bit for bit")
    parser.add_argument("--tasks", nargs="+", default=list(DISCOVERSE_L))
    parser.add_argument("--pacing", choices=("fixed", "random"), default="fixed")
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    results = [measure(t, args.seeds, args.replay, args.pacing) for t in args.tasks]
    title = f"Scripted experts, {args.pacing} pacing, {args.seeds} seeds"
    table = Table(title=f"{title} (floor {MIN_STATE_STEPS} steps)")
    for col in ("task", "SR", "length", "min state", "min stage", "floor waits", "replay"):
        table.add_column(col, justify="right")
    for r in results:
        table.add_row(
            r["task"],
            f"{r['success_rate']:.0%}",
            f"{r['length_median']:.0f} [{r['length_range'][0]}, {r['length_range'][1]}]",
            str(r["min_state_steps"]),
            str(r["min_stage_steps"]),
            f"{r['floor_waits_per_episode']:.2f}",
            "identical" if all(r["replays_identical"]) else "DIFFERS",
        )
    Console().print(table)
    if args.json is not None:
        args.json.write_text(json.dumps(results, indent=1) + "\n")


if __name__ == "__main__":
    main()
