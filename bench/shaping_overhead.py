"""Cost of the EvoVLA reward on Stack with both cameras: batched VecEnv wrapper vs per-env wrappers.

For 1, 4 and 8 envs, in one process and one run, with the same seeded actions, the three
stacks stepped in alternating blocks of ``--block`` steps (so load drifts on a shared machine hit
them alike):

* ``bare``: a DummyVecEnv of the task;
* ``vec``: the full stack through :class:`~evovla_sb3.wrappers.vec.VecEvoVLAReward`;
* ``per-env``: the gymnasium wrapper stack (:func:`~evovla_sb3.wrappers.stack.shape_env`) inside
  each sub-env of a DummyVecEnv.

It prints the step time of each (ms per VecEnv step), the ratios to ``bare``, the shaping-only
time (total minus the time spent inside the raw envs, measured by a timing wrapper directly
around each raw env) and its per-env / batched ratio, and the number of text-encoder calls.

    python bench/shaping_overhead.py --steps 100 --image-size 128
"""

from __future__ import annotations

import os

# before torch loads (stable-baselines3 imports it): MUJOCO_GL for offscreen rendering, and
# passive OpenMP waiting, without which the reward models' small ops spin ~10x slower here
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import argparse  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
from stable_baselines3.common.vec_env import DummyVecEnv  # noqa: E402

from evovla_sb3.envs import make_env  # noqa: E402
from evovla_sb3.rewards.shaping import ShapingConfig  # noqa: E402
from evovla_sb3.stages.pipeline import load_shipped_dictionary  # noqa: E402
from evovla_sb3.wrappers import VecEvoVLAReward, shape_env  # noqa: E402


class Timed(gym.Wrapper):
    """Accumulates the wall time spent in the wrapped (raw) env's step and reset."""

    def __init__(self, env, clock: list[float]):
        super().__init__(env)
        self.clock = clock

    def step(self, action):
        t0 = time.perf_counter()
        out = self.env.step(action)
        self.clock[0] += time.perf_counter() - t0
        return out

    def reset(self, **kwargs):
        t0 = time.perf_counter()
        out = self.env.reset(**kwargs)
        self.clock[0] += time.perf_counter() - t0
        return out


def build(kind: str, n: int, args, dictionary, make_scorer):
    """One VecEnv of ``kind`` with its raw-env clock and scorer."""
    clock = [0.0]
    scorer = make_scorer() if kind != "bare" else None

    def raw():
        return Timed(make_env(args.task, obs_mode="both", image_size=args.image_size), clock)

    if kind == "per-env":
        venv = DummyVecEnv(
            [lambda: shape_env(raw(), scorer, dictionary, ShapingConfig()) for _ in range(n)]
        )
    else:
        venv = DummyVecEnv([raw for _ in range(n)])
        if kind == "vec":
            venv = VecEvoVLAReward(venv, scorer, dictionary, ShapingConfig())
    venv.seed(0)
    venv.reset()
    return venv, clock, scorer


def drain(venv) -> None:
    """Wait for the reward models' background gradient steps, so none spills into another
    stack's timed block."""
    if isinstance(venv, VecEvoVLAReward):
        venv.shaping.wait()
        return
    for env in getattr(venv, "envs", []):
        while isinstance(env, gym.Wrapper):
            wait = getattr(getattr(env, "term", None), "wait", None)
            if wait is not None:
                wait()
            env = env.env


def measure_all(n: int, args, actions, dictionary, make_scorer) -> dict:
    """Step the three stacks in alternating blocks (load drifts hit all three alike)."""
    kinds = ("bare", "vec", "per-env")
    stacks = {k: build(k, n, args, dictionary, make_scorer) for k in kinds}
    for venv, _, _ in stacks.values():
        for a in actions[: args.warmup]:
            venv.step(a[:n])
    total = dict.fromkeys(kinds, 0.0)
    inside = dict.fromkeys(kinds, 0.0)
    timed = actions[args.warmup :]
    block = args.block
    for start in range(0, len(timed), block):
        for kind in kinds:
            venv, clock, _ = stacks[kind]
            clock[0] = 0.0
            t0 = time.perf_counter()
            for a in timed[start : start + block]:
                venv.step(a[:n])
            drain(venv)
            total[kind] += time.perf_counter() - t0
            inside[kind] += clock[0]
    steps = len(timed)
    out = {}
    for kind in kinds:
        venv, _, scorer = stacks[kind]
        out[kind] = {
            "step_ms": 1000 * total[kind] / steps,
            "shaping_ms": 1000 * (total[kind] - inside[kind]) / steps,
            "text_encoder_calls": None if scorer is None else scorer.text_encoder_calls,
        }
        venv.close()
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--task", default="stack")
    parser.add_argument("--steps", type=int, default=100, help="timed VecEnv steps per run")
    parser.add_argument("--warmup", type=int, default=10)
    parser.add_argument("--block", type=int, default=10, help="steps per alternating block")
    parser.add_argument("--image-size", type=int, default=128)
    parser.add_argument("--envs", default="1,4,8")
    parser.add_argument("--checkpoint", default=None, help="score with this evaluator file")
    parser.add_argument("--json", default=None)
    args = parser.parse_args()

    from evovla_sb3.rewards.compact import CompactEvaluator, load_default_evaluator

    dictionary = load_shipped_dictionary(args.task)
    counts = [int(n) for n in args.envs.split(",")]
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, size=(args.warmup + args.steps, max(counts), 7))
    results = {}
    for n in counts:
        row = measure_all(
            n,
            args,
            actions,
            dictionary,
            lambda: (
                CompactEvaluator.load(args.checkpoint)
                if args.checkpoint
                else load_default_evaluator(args.task)
            ),
        )
        row["vec_over_bare"] = row["vec"]["step_ms"] / row["bare"]["step_ms"]
        row["per_env_over_bare"] = row["per-env"]["step_ms"] / row["bare"]["step_ms"]
        row["shaping_per_env_over_batched"] = (
            row["per-env"]["shaping_ms"] / row["vec"]["shaping_ms"]
        )
        results[n] = row
        print(
            f"n={n}: bare {row['bare']['step_ms']:.1f} ms | vec {row['vec']['step_ms']:.1f} ms "
            f"({row['vec_over_bare']:.2f}x) | per-env {row['per-env']['step_ms']:.1f} ms "
            f"({row['per_env_over_bare']:.2f}x) | shaping-only per-env / batched "
            f"{row['per-env']['shaping_ms']:.1f} / {row['vec']['shaping_ms']:.1f} ms = "
            f"{row['shaping_per_env_over_batched']:.2f}x | text-encoder calls vec "
            f"{row['vec']['text_encoder_calls']}, per-env {row['per-env']['text_encoder_calls']}",
            flush=True,
        )
    if args.json:
        with open(args.json, "w") as f:
            json.dump(
                {"task": args.task, "image_size": args.image_size, "results": results}, f, indent=2
            )


if __name__ == "__main__":
    main()
