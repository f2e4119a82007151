"""Training throughput of DualValuePPO against SB3's PPO, side by side in one process.

Both train the same :class:`~evovla_sb3.policies.EvoVLAPolicy` on the same env (Stack,
``obs_mode="pixels"``, two 64x64 views + proprio, 4 DummyVecEnv envs, no shaping wrapper so both
pay the same env cost) with the same ``n_steps`` / ``batch_size`` / ``n_epochs`` and seed. Both
models live in the process at once; after one untimed warm-up rollout each, iterations
alternate (one rollout + one update of PPO, then of DualValuePPO, ...) so that load from other
processes falls on both alike. It prints each iteration's env steps per second (collection +
update) and the process CPU time per step, the medians and bests, and their ratios Dual / PPO
(target >= 0.9). With ``--shaped``, DualValuePPO instead trains as ``evovla train`` does: the
full shaping stack (SAR + POE + LHM, shipped evaluator and dictionary, exploration budget),
the temporal ensemble executing the chunk and the clone anchor, against SB3 PPO on the plain
pixel env (target >= 0.6). On a shared machine wall-clock figures swing with other processes'
load; the best iteration and the CPU time per step are the steadier estimates of the intrinsic cost.

    python bench/ppo_throughput.py --iterations 4 [--shaped]
"""

from __future__ import annotations

import os

# before torch loads (stable-baselines3 imports it): MUJOCO_GL for offscreen rendering, and
# passive OpenMP waiting, without which the reward models' small ops spin ~10x slower here
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import argparse  # noqa: E402
import json  # noqa: E402
import statistics  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import torch as th  # noqa: E402
from stable_baselines3 import PPO  # noqa: E402
from stable_baselines3.common.vec_env import DummyVecEnv  # noqa: E402

from evovla_sb3.algos import DualValuePPO  # noqa: E402
from evovla_sb3.envs import make_env  # noqa: E402
from evovla_sb3.policies import EvoVLAPolicy  # noqa: E402


def build_shaped(args):
    """DualValuePPO as ``evovla train`` runs it: the full shaping (shipped evaluator and
    dictionary), the temporal ensemble executing the chunk, the clone anchor, the defaults."""
    from evovla_sb3.data.stats import load_task_stats
    from evovla_sb3.rewards.compact import load_default_evaluator
    from evovla_sb3.stages.pipeline import load_shipped_dictionary
    from evovla_sb3.training.config import config_from_dict
    from evovla_sb3.training.envs import make_venv, shaping_config_for
    from evovla_sb3.training.model import build_model
    from evovla_sb3.wrappers import VecTemporalEnsemble

    ppo = {"n_steps": args.n_steps, "batch_size": args.batch_size, "n_epochs": args.n_epochs}
    config = config_from_dict({"task": args.task, "n_envs": args.n_envs, "device": args.device,
                               "image_size": args.image_size, "ppo": ppo})  # fmt: skip
    venv = make_venv(
        args.task,
        args.n_envs,
        args.image_size,
        load_task_stats(args.task),
        shaping_config_for(config),
        load_default_evaluator(args.task),
        load_shipped_dictionary(args.task),
    )
    model = build_model(config, venv, Path(tempfile.mkdtemp(prefix="ppo_throughput-")))
    model.tensorboard_log = None  # as the PPO beside it: no event files
    model.set_anchor()
    model.set_env(VecTemporalEnsemble(venv, model.policy))
    return model


def build(cls, args):
    venv = DummyVecEnv(
        [
            lambda: make_env(args.task, obs_mode="pixels", image_size=args.image_size)
            for _ in range(args.n_envs)
        ]
    )
    return cls(
        EvoVLAPolicy,
        venv,
        n_steps=args.n_steps,
        batch_size=args.batch_size,
        n_epochs=args.n_epochs,
        seed=0,
        device=args.device,
        policy_kwargs=dict(backbone=args.backbone, chunk_size=8, features_dim=256),
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--task", default="stack")
    parser.add_argument("--image-size", type=int, default=64)
    parser.add_argument("--n-envs", type=int, default=4)
    parser.add_argument("--n-steps", type=int, default=256)
    parser.add_argument("--batch-size", type=int, default=256)
    parser.add_argument("--n-epochs", type=int, default=4)
    parser.add_argument("--iterations", type=int, default=4, help="timed rollouts of each")
    parser.add_argument("--backbone", default="cnn")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--json", action="store_true", help="print one JSON line last")
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0: default)")
    parser.add_argument("--shaped", action="store_true",
                        help="DualValuePPO on the full training stack of `evovla train` (target "
                             ">= 0.6x of SB3 PPO on the plain pixel env)")  # fmt: skip
    args = parser.parse_args()
    if args.threads > 0:
        th.set_num_threads(args.threads)

    if args.shaped:
        models = {"PPO": build(PPO, args), "DualValuePPO": build_shaped(args)}
    else:
        models = {"PPO": build(PPO, args), "DualValuePPO": build(DualValuePPO, args)}
    per_rollout = args.n_steps * args.n_envs
    for model in models.values():  # warm-up: allocations, first renders, optimizer state
        model.learn(per_rollout)
    fps: dict[str, list[float]] = {name: [] for name in models}
    cpu_ms: dict[str, list[float]] = {name: [] for name in models}  # process CPU ms per step
    for it in range(args.iterations):
        # one rollout + one update of each, in ABBA order, so that load from other processes
        # on a shared machine (and any first/second position effect) falls on both alike
        order = list(models.items()) if it % 2 == 0 else list(models.items())[::-1]
        for name, model in order:
            t0, c0 = time.perf_counter(), time.process_time()
            model.learn(per_rollout, reset_num_timesteps=False)
            fps[name].append(per_rollout / (time.perf_counter() - t0))
            cpu_ms[name].append(1000 * (time.process_time() - c0) / per_rollout)
            print(
                f"iteration {it}: {name:<13} {fps[name][-1]:7.1f} steps/s, "
                f"{cpu_ms[name][-1]:6.2f} CPU ms/step",
                flush=True,
            )
    for model in models.values():
        model.env.close()
    median = {name: statistics.median(values) for name, values in fps.items()}
    best = {name: max(values) for name, values in fps.items()}
    ratio = median["DualValuePPO"] / median["PPO"]
    ratio_best = best["DualValuePPO"] / best["PPO"]
    cpu = {name: statistics.median(values) for name, values in cpu_ms.items()}
    ratio_cpu = cpu["PPO"] / cpu["DualValuePPO"]  # as a throughput ratio: > 1 is Dual faster
    print(
        f"{args.task} pixels {args.image_size}x{args.image_size}, {args.n_envs} envs, "
        f"n_steps {args.n_steps}, batch {args.batch_size}, {args.n_epochs} epochs, "
        f"backbone {args.backbone}, {args.device}, {th.get_num_threads()} torch threads, "
        f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores"
    )
    print(f"median PPO {median['PPO']:.1f} steps/s, DualValuePPO {median['DualValuePPO']:.1f}")
    print(f"best PPO {best['PPO']:.1f} steps/s, DualValuePPO {best['DualValuePPO']:.1f}")
    target = 0.6 if args.shaped else 0.9
    what = "DualValuePPO with the full shaping" if args.shaped else "DualValuePPO"
    print(f"ratio {what} / PPO: {ratio:.3f} of medians, {ratio_best:.3f} of bests "
          f"(target >= {target})")  # fmt: skip
    print(f"median CPU ms/step PPO {cpu['PPO']:.2f}, DualValuePPO {cpu['DualValuePPO']:.2f}: "
          f"throughput ratio by CPU time {ratio_cpu:.3f}")  # fmt: skip
    if args.json:
        out = {"fps": fps, "median": median, "best": best, "ratio": ratio, "cpu_ms": cpu_ms}
        out["ratio_cpu"] = ratio_cpu
        print(json.dumps({**out, "ratio_best": ratio_best, "args": vars(args)}))


if __name__ == "__main__":
    main()
