"""Control-step throughput of the EvoVLA tasks, next to raw MuJoCo and robosuite's Stack.

Measured in one run, per task (all rates in control steps per second, 20 Hz control):

* ``state``: ``gymnasium.make(..., obs_mode="state")`` stepped with small seeded random actions;
* ``both``: the same with both cameras (third-person + wrist) at ``--image-size``;
* ``raw physics``: ``mujoco.mj_step(model, data, N_SUBSTEPS)`` on the task's own model and
  timestep, no controller or observation, i.e. the ceiling the env could reach;

and once, as the peer, robosuite's ``Stack`` (Panda, OSC_POSE arm controller, control_freq=20),
without rendering and with two cameras (agentview + robot0_eye_in_hand) at ``--image-size``.
Every env is warmed up before timing; only steps are timed, resets are not. Targets checked:
state >= 0.6 x raw physics, state >= 5 x robosuite without rendering, both cameras >= 150/s.

Run from the repository root::

    PYTHONPATH=. .venv/bin/python bench/env_throughput.py --steps 1000 [--tasks stack] \
        [--image-size 128] [--skip-robosuite] [--json results.json]
"""

from __future__ import annotations

import argparse
import copy
import json
import logging
import os
import sys
import time
from collections.abc import Callable
from contextlib import closing

os.environ.setdefault("MUJOCO_GL", "egl")  # before mujoco / robosuite are first imported

import gymnasium as gym  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402
from rich.console import Console  # noqa: E402
from rich.table import Table  # noqa: E402

from evovla_sb3.envs import TASKS  # noqa: E402  (importing registers the gym ids)
from evovla_sb3.envs.scene import N_SUBSTEPS  # noqa: E402

WARMUP_STEPS = 10
ACTION_SCALE = 0.2
SEED = 0


def steps_per_second(step: Callable[[int], bool], reset: Callable[[], None], n: int) -> float:
    """Rate of ``step(i)`` calls over ``n`` timed steps after a warm-up; ``step`` returns True
    when the episode is over, and the ``reset()`` that follows is left out of the timing."""
    reset()
    for i in range(WARMUP_STEPS):
        if step(i):
            reset()
    elapsed, t0 = 0.0, time.perf_counter()
    for i in range(n):
        if step(i):
            elapsed += time.perf_counter() - t0
            reset()
            t0 = time.perf_counter()
    return n / (elapsed + time.perf_counter() - t0)


def random_actions(n: int, low, high) -> np.ndarray:
    """``n`` seeded uniform(-0.2, 0.2) actions (clipped to the bounds), drawn before timing."""
    rng = np.random.default_rng(SEED)
    acts = rng.uniform(-ACTION_SCALE, ACTION_SCALE, size=(n, np.shape(low)[0]))
    return np.clip(acts, low, high).astype(np.float32)


def bench_gym(env: gym.Env, n: int) -> float:
    """Steps/s of a gymnasium env under small seeded random actions."""
    acts = random_actions(n + WARMUP_STEPS, env.action_space.low, env.action_space.high)

    def step(i: int) -> bool:
        _, _, terminated, truncated, _ = env.step(acts[i])
        return terminated or truncated

    return steps_per_second(step, lambda: env.reset(seed=SEED), n)


def bench_raw_physics(env: gym.Env, n: int) -> float:
    """Steps/s of bare ``mj_step(model, data, N_SUBSTEPS)`` on a copy of the env's state."""
    model, data = env.unwrapped.model, copy.copy(env.unwrapped.data)  # ctrl holds the arm
    return steps_per_second(lambda i: mujoco.mj_step(model, data, N_SUBSTEPS), lambda: None, n)


def bench_task(env_id: str, n: int, image_size: int) -> dict[str, float]:
    """The three rates of one task: state, both cameras, raw physics."""
    with closing(gym.make(env_id, obs_mode="state")) as env:
        rates = {"state": bench_gym(env, n), "raw_physics": bench_raw_physics(env, n)}
    with closing(gym.make(env_id, obs_mode="both", image_size=image_size)) as env:
        rates["both"] = bench_gym(env, n)
    return rates


def bench_robosuite(n: int, cameras: bool, image_size: int) -> float:
    """Steps/s of robosuite's Stack (Panda, BASIC composite = OSC_POSE arm, 20 Hz)."""
    import robosuite

    # BASIC also configures torso/head/base/legs/left arm; robosuite warns per make that Panda
    # lacks them (the right arm's OSC_POSE is what is used). Keep those warnings out of the way.
    logging.getLogger("robosuite_logs").setLevel(logging.ERROR)
    cams = dict(
        camera_names=["agentview", "robot0_eye_in_hand"],
        camera_heights=image_size,
        camera_widths=image_size,
    )
    env = robosuite.make(
        "Stack",
        robots="Panda",
        controller_configs=robosuite.load_composite_controller_config(controller="BASIC"),
        control_freq=20,
        has_renderer=False,
        has_offscreen_renderer=cameras,
        use_camera_obs=cameras,
        **(cams if cameras else {}),
    )
    with closing(env):
        acts = random_actions(n + WARMUP_STEPS, *env.action_spec)
        return steps_per_second(lambda i: env.step(acts[i])[2], env.reset, n)


def _row(mode: str, rate: float, vs: str = "", value=None, target=None, unit="x") -> dict:
    """One table/JSON row: a rate, optionally compared (``value``) against a ``target``."""
    holds = None if target is None else bool(value >= target)
    return {
        "mode": mode,
        "steps_per_s": rate,
        "vs": vs,
        "value": value,
        "unit": unit,
        "target": target,
        "holds": holds,
    }


def comparisons(rates: dict[str, float], rs: dict[str, float] | None, px: str) -> list[dict]:
    """One task's rows: its rates, the side-by-side ratios, and whether the targets hold."""
    s, both, raw = rates["state"], rates["both"], rates["raw_physics"]
    rows = [_row("state", s, "raw physics", s / raw, 0.6)]
    if rs:
        rows.append(_row("state", s, "robosuite, no render", s / rs["no_render"], 5.0))
    rows.append(_row(f"both cams {px}", both, "absolute", both, 150.0, unit="/s"))
    if rs:
        rows.append(_row(f"both cams {px}", both, "robosuite, 2 cams", both / rs["cameras"]))
    return rows + [_row("raw physics", raw)]


def report(results: dict, console: Console) -> None:
    """Print every task's rows, then robosuite's own rates."""
    table = Table(title="Env throughput (control steps/s, 20 Hz control)")
    for col in ("Task", "Mode", "steps/s", "Compared with", "Ratio", "Target", "Holds"):
        table.add_column(col, justify="right" if col in ("steps/s", "Ratio") else "left")
    for task, r in results["tasks"].items():
        prev = None
        for i, row in enumerate(r["rows"]):
            new_mode = row["mode"] != prev
            prev = row["mode"]
            table.add_row(
                task if i == 0 else "",
                row["mode"] if new_mode else "",
                f"{row['steps_per_s']:.0f}" if new_mode else "",
                row["vs"],
                f"{row['value']:.2f}x" if row["value"] is not None and row["unit"] == "x" else "",
                "" if row["target"] is None else f">= {row['target']:g}{row['unit']}",
                {None: "", True: "[green]yes[/]", False: "[red]no[/]"}[row["holds"]],
                end_section=i == len(r["rows"]) - 1,
            )
    if rs := results["robosuite"]:
        px = "{0}x{0}".format(results["image_size"])
        table.add_row("robosuite Stack", "no render", f"{rs['no_render']:.1f}", *[""] * 4)
        table.add_row("", f"2 cams {px}", f"{rs['cameras']:.1f}", *[""] * 4)
    console.print(table)


def main() -> None:
    """Parse the options, run every measurement, print the table, optionally dump JSON."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--steps", type=int, default=1000, help="timed control steps per env")
    p.add_argument("--tasks", nargs="+", default=list(TASKS), choices=list(TASKS))
    p.add_argument("--image-size", type=int, default=128)
    p.add_argument("--skip-robosuite", action="store_true")
    p.add_argument("--json", metavar="PATH", help="also write the results as JSON here")
    args = p.parse_args()
    console = Console(width=None if sys.stdout.isatty() else 110)

    config = {"steps": args.steps, "image_size": args.image_size}
    results: dict = {**config, "tasks": {}, "robosuite": None, "skipped": {}}
    for task in args.tasks:
        console.print(f"[bold]{task}[/] ...")
        try:
            results["tasks"][task] = bench_task(TASKS[task][0], args.steps, args.image_size)
        except Exception as exc:  # a task still being written: note it and go on
            console.print(f"[yellow]skipping {task}: {type(exc).__name__}: {exc}[/]")
            results["skipped"][task] = f"{type(exc).__name__}: {exc}"
    if not args.skip_robosuite:
        console.print("[bold]robosuite Stack[/] ...")
        try:
            results["robosuite"] = {
                "no_render": bench_robosuite(max(100, args.steps // 5), False, args.image_size),
                "cameras": bench_robosuite(max(30, args.steps // 20), True, args.image_size),
            }
        except Exception as exc:  # e.g. no EGL: keep the task numbers, drop the peer ratios
            console.print(f"[yellow]robosuite skipped: {type(exc).__name__}: {exc}[/]")
    for r in results["tasks"].values():
        r["rows"] = comparisons(r, results["robosuite"], f"{args.image_size}x{args.image_size}")
    report(results, console)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=2)


if __name__ == "__main__":
    main()
