"""Why PPO unlearns the clone: short PPO runs from one BC bundle, one setting changed per run.

Each variant is an `evovla train` run of the default config with ``bc_epochs = 0`` and no
DAgger, started from the bundle's weights (``init_from``), for ``--steps`` PPO steps, then a
final evaluation on ``--episodes`` held-out seeds (the same seeds for every variant, and the
same ones as the bundle's own BC-only evaluation). A variant whose SR falls although its
learning rate is ~0 shows drift that is not the policy's: the observation itself changes (the
LHM memory tokens come from a model the shaping keeps training online).

    python bench/ppo_from_clone.py --init RUN/final --cache CACHE
        [--variants default vf_coef0 lr1e-5 lr1e-12] [--json out.json]

(RUN: e.g. runs/bc_levers/stack/evovla_obs_dagger4_beta05_epochs4, the default BC phase.)
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import argparse  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

from evovla_sb3.evaluation.statistics import paired_sign_test  # noqa: E402
from evovla_sb3.training.bundle import load_bundle  # noqa: E402
from evovla_sb3.training.config import config_from_dict  # noqa: E402
from evovla_sb3.training.pipeline import run_training  # noqa: E402

#: name -> overrides of the default TrainConfig
VARIANTS = {
    "default": {},
    "vf_coef0": {"ppo": {"vf_coef": 0.0}},  # no critic gradient into the shared trunk
    "lr1e-5": {"ppo": {"learning_rate": 1e-5}},
    "lr1e-12": {"ppo": {"learning_rate": 1e-12}},  # the policy does not move
    # the fine-tuning levers (docs/training.md, "PPO from the clone"), one at a time on top of
    # the frozen memory, then together
    "freeze": {"freeze_memory": True},
    "freeze_lr1e-12": {"freeze_memory": True, "ppo": {"learning_rate": 1e-12}},
    "freeze_heads": {"freeze_memory": True, "ppo": {"trainable": "heads"}},
    "freeze_anchor1": {"freeze_memory": True, "ppo": {"anchor_coef": 1.0}},
    "freeze_anchor10": {"freeze_memory": True, "ppo": {"anchor_coef": 10.0}},
    "freeze_anchor1_heads": {
        "freeze_memory": True,
        "ppo": {"anchor_coef": 1.0, "trainable": "heads"},
    },
    "freeze_lr1e-4_anchor1": {
        "freeze_memory": True,
        "ppo": {"learning_rate": 1e-4, "anchor_coef": 1.0},
    },
    "freeze_warmup": {"freeze_memory": True, "ppo": {"critic_warmup_steps": 2048}},
    "freeze_lr1e-4": {"freeze_memory": True, "ppo": {"learning_rate": 1e-4}},
    # exploration: PPO's action is chunk row 0, one of ~8 rows the temporal ensemble averages,
    # so the executed noise is ~1/8 of exp(bc_log_std); the anchor divides by the same std
    "now": {"freeze_memory": True, "ppo": {"learning_rate": 1e-4, "anchor_coef": 1.0}},
    "now_std-1": {
        "freeze_memory": True,
        "bc_log_std": -1.0,
        "ppo": {"learning_rate": 1e-4, "anchor_coef": 1.0},
    },
    "now_std-1_anchor7": {
        "freeze_memory": True,
        "bc_log_std": -1.0,
        "ppo": {"learning_rate": 1e-4, "anchor_coef": 7.4},
    },
    "now_std0": {
        "freeze_memory": True,
        "bc_log_std": 0.0,
        "ppo": {"learning_rate": 1e-4, "anchor_coef": 1.0},
    },
    "now_anchor0.1": {"freeze_memory": True, "ppo": {"learning_rate": 1e-4, "anchor_coef": 0.1}},
    # advantages not normalized per minibatch: a rollout without reward steps as small as its
    # advantages instead of as far as one with a success
    "now_rawadv": {
        "freeze_memory": True,
        "ppo": {"learning_rate": 1e-4, "anchor_coef": 1.0, "normalize_advantage": False},
    },
    "combined": {
        "freeze_memory": True,
        "ppo": {
            "trainable": "heads",
            "anchor_coef": 1.0,
            "critic_warmup_steps": 2048,
            "learning_rate": 1e-4,
        },
    },
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--init", type=Path, required=True, help="BC bundle to start from")
    parser.add_argument("--cache", type=Path, default=None)
    parser.add_argument("--steps", type=int, default=4096)
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    parser.add_argument("--runs", type=Path, default=Path("runs/ppo_from_clone"))
    parser.add_argument("--json", type=Path, default=None)
    parser.add_argument("--append", action="store_true", help="add rows to --json's rows")
    args = parser.parse_args()
    # the measured lever defaults are switched off here, so each variant states what it adds
    base_ppo = {"anchor_coef": 0.0, "critic_warmup_steps": 0, "trainable": "all"}
    # the clone's own method and seed: its evaluation seeds are the variants' (paired)
    clone = load_bundle(args.init).config
    base = {
        "baseline": clone.baseline,
        "ablations": list(clone.ablations),
        "seed": clone.seed,
        "hr_evaluator": clone.hr_evaluator,
        "total_steps": args.steps,
        "bc_epochs": 0,
        "dagger_rounds": 0,
        "eval_episodes": args.episodes,
        "periodic_eval_episodes": args.episodes,
        "eval_every": 0,
        "checkpoint_every": 0,
        "freeze_memory": False,
    }
    rows = []
    for name in args.variants:
        t0 = time.perf_counter()
        overrides = VARIANTS[name]
        ppo = {**base_ppo, **overrides.get("ppo", {})}
        config = config_from_dict({**base, **overrides, "ppo": ppo})
        report = run_training(config, args.runs / name, cache=args.cache, init_from=args.init)
        history = load_bundle(args.runs / name / "final").history
        initial, final = history["evals"][0], history["final"]
        row = {
            "variant": name,
            "overrides": VARIANTS[name],
            "initial_sr": report["learning_curve"][0]["success_rate"],
            "curve": [(e["step"], e["success_rate"]) for e in report["learning_curve"]],
            "final_sr": report["final"]["success_rate"],
            "final_stage_progress": report["final"]["stage_progress"],
            "final_hr": report["final"]["hr"],
            # the same seeds: step 0's evaluation is the clone's
            "vs_initial": paired_sign_test(initial["successes"], final["successes"])
            if initial["episodes"] == final["episodes"]
            else None,
            "train_success": [
                (t["step"], t["episodes_ended"], t["train_success_rate"])
                for t in report["reward_terms"]
            ],
            "seconds": round(time.perf_counter() - t0, 1),
        }
        rows.append(row)
        print(json.dumps(row), flush=True)
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        out = {"init": str(args.init), "steps": args.steps, "episodes": args.episodes}
        if args.append and args.json.is_file():
            old = json.loads(args.json.read_text())
            out = {**old, **out, "rows": old.get("rows", []) + rows}
        else:
            out["rows"] = rows
        args.json.write_text(json.dumps(out, indent=1) + "\n")


if __name__ == "__main__":
    main()
