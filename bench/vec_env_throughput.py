"""Steps per second of the shaped policy envs in one process (DummyVecEnv) against one process
per env (SubprocVecEnv), side by side in one run.

Each stack is ``evovla train``'s training venv (``make_venv``): Stack at 64 px, two views, the
full shaping (SAR + POE + LHM, the shipped evaluator and dictionary), its poses through
``info``; the actions are uniform random (the policy's forward pass costs both the same and is
left out). Both kinds are built at each env count and stepped in alternating rounds, so load
from other processes falls on both alike; it prints each kind's median and best steps per
second over the rounds and the ratio subproc / dummy.

    python bench/vec_env_throughput.py --envs 2 4 --rounds 5 --steps 64 [--json FILE]
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import argparse  # noqa: E402
import json  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

KINDS = ("dummy", "subproc")


def build(kind: str, n: int, image_size: int):
    from evovla_sb3.data.stats import load_task_stats
    from evovla_sb3.rewards.compact import load_default_evaluator
    from evovla_sb3.rewards.shaping import ShapingConfig
    from evovla_sb3.stages.pipeline import load_shipped_dictionary
    from evovla_sb3.training.envs import make_venv

    venv = make_venv(
        "stack",
        n,
        image_size,
        load_task_stats("stack"),
        ShapingConfig(seed=0),
        load_default_evaluator("stack"),
        load_shipped_dictionary("stack"),
        vec_env=kind,
    )
    venv.seed(0)
    venv.reset()
    return venv


def run_round(venv, steps: int, rng: np.random.Generator) -> float:
    """Environment steps per second (all envs) over ``steps`` VecEnv steps."""
    n = venv.num_envs
    t0 = time.perf_counter()
    for _ in range(steps):
        venv.step(rng.uniform(-1, 1, (n, 7)).astype(np.float32))
    return steps * n / (time.perf_counter() - t0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--envs", type=int, nargs="+", default=[2, 4])
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--steps", type=int, default=64, help="VecEnv steps per round")
    parser.add_argument("--image-size", type=int, default=64)
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    rows = []
    for n in args.envs:
        venvs = {kind: build(kind, n, args.image_size) for kind in KINDS}
        rng = np.random.default_rng(0)
        for venv in venvs.values():  # untimed warm-up: renderers, the scorer's first call
            run_round(venv, 8, rng)
        rates: dict[str, list[float]] = {kind: [] for kind in KINDS}
        for r in range(args.rounds):
            for kind in KINDS if r % 2 == 0 else reversed(KINDS):
                rates[kind].append(run_round(venvs[kind], args.steps, rng))
        for venv in venvs.values():
            venv.close()
        med = {k: statistics.median(v) for k, v in rates.items()}
        best = {k: max(v) for k, v in rates.items()}
        row = {
            "envs": n,
            "median_steps_per_s": med,
            "best_steps_per_s": best,
            "rates": rates,
            "subproc_over_dummy_median": med["subproc"] / med["dummy"],
            "subproc_over_dummy_best": best["subproc"] / best["dummy"],
        }
        rows.append(row)
        print(
            f"{n} envs: dummy {med['dummy']:.1f} steps/s (best {best['dummy']:.1f}), subproc "
            f"{med['subproc']:.1f} (best {best['subproc']:.1f}); subproc / dummy "
            f"{row['subproc_over_dummy_median']:.2f}x median, "
            f"{row['subproc_over_dummy_best']:.2f}x best",
            flush=True,
        )
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        meta = {"cpus": os.cpu_count(), "image_size": args.image_size, "steps": args.steps}
        args.json.write_text(json.dumps({"meta": meta, "rows": rows}, indent=1) + "\n")


if __name__ == "__main__":
    main()
