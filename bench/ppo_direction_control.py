"""Does PPO's weight change carry signal? The clone moved along PPO's step, against it, at random.

A run's PPO phase moves the policy from the clone's weights ``w0`` (its step-0 bundle) to its
final weights ``w1``. This evaluates policies at ``w0 + s * d`` on the run's own held-out seeds
(the seeds of its BC-only and final evaluations, so every row is paired with the clone episode
by episode) for

* ``clone``: ``d = 0``, the clone itself (evaluated first: every row is paired with it, and its
  SR must equal the report's BC-only SR, a check of the method),
* ``ppo``: ``d = w1 - w0`` (``s = 1`` reproduces the final policy),
* ``reverse``: ``d = -(w1 - w0)``,
* ``random<k>``: a seeded Gaussian direction with the norm of ``w1 - w0`` in every tensor,
* ``ppo@<part>`` (``--parts``): PPO's step in one part of the network only: ``extractor`` (the
  features extractor, which the actor and the critics share, so the value loss moves it too)
  or ``head`` (the actor's own layers: ``mlp_extractor.policy_net``, ``action_net``, the chunk
  heads).

If PPO's step were noise, ``ppo`` would gain and lose episodes like ``reverse`` and the random
directions do; a step that follows the return gains more than those and loses fewer. Only the
policy's weights move: the bundle's shaping state (world models, frozen memory), normalization
and executor are the clone's.

    python bench/ppo_direction_control.py --run TRIAL/run [--random 3] [--scales 1] [--json F]

(``TRIAL/run``: an ``evovla train`` run folder with ``checkpoints/step_00000000``, ``final``
and ``report.json``, e.g. a trial of ``evovla compare``.)
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import argparse  # noqa: E402
import json  # noqa: E402
import shutil  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import torch as th  # noqa: E402

from evovla_sb3.evaluation.checkpoint import EVAL_SEED_OFFSET, evaluate_bundle  # noqa: E402
from evovla_sb3.evaluation.statistics import paired_sign_test  # noqa: E402
from evovla_sb3.training.bundle import load_bundle  # noqa: E402

#: parameter-name prefixes of each ``--parts`` part
PARTS = {
    "extractor": ("features_extractor.",),
    "head": ("mlp_extractor.policy_net.", "action_net.", "chunk_heads."),
}


def directions(delta: dict[str, th.Tensor], n_random: int, seed: int, parts=()) -> dict[str, dict]:
    """``clone``, ``ppo``, ``reverse``, ``ppo@<part>`` and ``n_random`` Gaussian directions
    with the per-tensor norms of ``delta``."""
    zero = {k: th.zeros_like(v) for k, v in delta.items()}
    out = {"clone": zero, "ppo": delta, "reverse": {k: -v for k, v in delta.items()}}
    for part in parts:
        out[f"ppo@{part}"] = {
            k: v if k.startswith(PARTS[part]) else zero[k] for k, v in delta.items()
        }
    gen = th.Generator().manual_seed(seed)
    for k in range(n_random):
        rand = {}
        for name, v in delta.items():
            g = th.randn(v.shape, generator=gen, dtype=v.dtype)
            norm = v.norm()
            rand[name] = g * (norm / g.norm()) if norm > 0 else th.zeros_like(v)
        out[f"random{k}"] = rand
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run", type=Path, required=True, help="evovla train run folder")
    parser.add_argument("--random", type=int, default=3, help="random directions, >= 0")
    parser.add_argument("--scales", type=float, nargs="+", default=[1.0])
    parser.add_argument("--seed", type=int, default=0, help="seed of the random directions")
    parser.add_argument("--parts", nargs="+", default=[], choices=list(PARTS))
    parser.add_argument("--only", nargs="+", default=None, help="directions to evaluate")
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()

    report = json.loads((args.run / "report.json").read_text())
    start = load_bundle(args.run / "checkpoints" / "step_00000000")
    final = load_bundle(args.run / "final")
    model = start.load_model()
    # named_parameters lists the shared features extractor once (the state dict holds it three
    # times); log_std moves too, but a deterministic evaluation does not read it
    params = {k: v for k, v in model.policy.named_parameters() if k != "log_std"}
    w0 = {k: v.detach().clone() for k, v in params.items()}
    w1 = final.load_model().policy.state_dict()
    delta = {k: w1[k] - w0[k] for k in params}
    total = sum(float(v.norm()) ** 2 for v in delta.values()) ** 0.5
    rel = total / sum(float(v.norm()) ** 2 for v in w0.values()) ** 0.5
    bc = report["bc_only"]
    # the held-out seeds of the run's BC-only and final evaluations (pipeline.eval_seed)
    seed, episodes = report["config"]["seed"] + EVAL_SEED_OFFSET, bc["episodes"]
    print(f"|w1 - w0| = {total:.4g} ({rel:.2%} of |w0|); {episodes} episodes from seed {seed}")
    rows, clone = [], None
    old = json.loads(args.json.read_text()) if args.json is not None and args.json.is_file() else {}
    for earlier in old.get("runs", []):  # the clone's outcomes, if an earlier call stored them
        if earlier["run"] == str(args.run) and earlier.get("clone_successes"):
            clone = earlier["clone_successes"]
    wanted = ["clone", *(args.only or [])] if args.only else None
    with tempfile.TemporaryDirectory() as tmp:
        for name, d in directions(delta, args.random, args.seed, args.parts).items():
            if (wanted and name not in wanted) or (name == "clone" and clone is not None):
                continue
            for s in [1.0] if name == "clone" else args.scales:
                t0 = time.perf_counter()
                path = Path(tmp) / f"{name}_{s}"
                shutil.copytree(start.path, path)
                with th.no_grad():  # in place: the extractor's aliases are the same tensors
                    for k, param in params.items():
                        param.copy_(w0[k] + s * d[k])
                model.save(path / "model.zip")
                _, result = evaluate_bundle(path, start.task, episodes, seed)
                if clone is None:
                    clone = result.successes
                pair = paired_sign_test(clone, result.successes)
                row = {
                    "direction": name,
                    "scale": s,
                    "sr": result.success_rate,
                    "gained": pair["gained"],
                    "lost": pair["lost"],
                    "p_value": pair["p_value"],
                    "seconds": round(time.perf_counter() - t0, 1),
                }
                rows.append(row)
                print(json.dumps(row), flush=True)
                shutil.rmtree(path)
    summary = {
        "run": str(args.run),
        "bc_only_sr": bc["success_rate"],
        "final_sr": report["final"]["success_rate"],
        "final_vs_bc_only": report.get("final_vs_bc_only"),
        "delta_norm": total,
        "delta_relative": rel,
        "clone_successes": [bool(v) for v in clone] if clone is not None else None,
        "rows": rows,
    }
    if args.json is not None:
        old.setdefault("runs", []).append(summary)
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(old, indent=1) + "\n")


if __name__ == "__main__":
    main()
