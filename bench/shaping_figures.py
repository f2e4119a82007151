"""SAR tracker, false advances and Hallucination Rate of the shipped evaluator, per task.

Rolls policies out on a task with both cameras, scores every frame once with the evaluator
against the shipped stage dictionary (the same StageTerm code the wrappers run), and replays the
recorded scores through :class:`~evovla_sb3.rewards.sar.StageTracker` under several configs (the
tracker is a deterministic function of the scores, so a replay equals a wrapper run).

Ground truth enters only here (evaluation): discovered stages are compared with ground-truth
ones through the IoU map (``stage_recall(...).stage_map``) computed on the expert rollouts.

Figures printed per task:

* transitions: the fraction of ground-truth stage transitions that the tracker reproduces, in
  order, within +-8 steps (a GT stage g completed at step t_g is reproduced when the discovered
  stage mapped to g is passed at t with |t - t_g| <= 8); and the strict per-step agreement
  (mapped active stage == ground-truth active stage);
* false advances per episode (advances past a stage whose mapped GT stage is not complete) under
  idle, random, hover-above-target and wrong-object policies. A merged stage (docs/data.md) that
  overlaps each GT stage it spans by less than the 0.5 IoU is mapped by its end (the last GT
  stage it covers; ``stage_recall``'s ``end_mapped``); advances past a stage mapped neither way
  cannot be checked and are counted apart ("unmapped");
* HR (theta = 0.7) and the count of steps above theta, per policy.

    python bench/shaping_figures.py --task stack --episodes 20 --json out.json
    python bench/shaping_figures.py --task stack --checkpoint my_stack.pt   # another evaluator
"""

from __future__ import annotations

import os

# before torch loads (stable-baselines3 imports it): MUJOCO_GL for offscreen rendering, and
# passive OpenMP waiting, without which the reward models' small ops spin ~10x slower here
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402
from dataclasses import dataclass  # noqa: E402

import numpy as np  # noqa: E402

from evovla_sb3.data.demos import Demo  # noqa: E402
from evovla_sb3.envs import make_env, task_class  # noqa: E402
from evovla_sb3.evaluation.policies import make_policy  # noqa: E402
from evovla_sb3.rewards.hallucination import HallucinationMeter  # noqa: E402
from evovla_sb3.rewards.sar import SARConfig, StageTracker  # noqa: E402
from evovla_sb3.stages.offline import segment  # noqa: E402
from evovla_sb3.stages.pipeline import load_shipped_dictionary  # noqa: E402
from evovla_sb3.stages.recall import stage_recall  # noqa: E402

TOLERANCE = 8  # steps
SEED_BASE = 10_000  # held out: demos and calibration use small seeds


@dataclass
class Rollout:
    sims: np.ndarray  # (T, K, 3) similarities of the frame after each action
    stage_gt: np.ndarray  # (T + 1,) furthest GT stage completed (reset first)
    complete: np.ndarray  # (T, G) GT completion flags after each action
    demo: Demo  # training view, for the discovered segmentation


def perturbation_policy(name: str):
    from evovla_sb3.envs import perturbations

    classes = {"hover": "HoverPolicy", "wrong_object": "WrongObjectPolicy"}
    return getattr(perturbations, classes[name])()


def rollout(task, policy_name, seed, scorer, dictionary, image_size) -> Rollout:
    env = make_env(task, obs_mode="both", image_size=image_size)
    policy = (
        make_policy(policy_name)
        if policy_name in ("expert", "random", "idle")
        else perturbation_policy(policy_name)
    )
    obs, info = env.reset(seed=seed)
    policy.reset(env, seed)
    sims, gt, complete, actions = [], [info["stage_gt"]], [], []
    obs_keys = {"proprio": [obs["proprio"]], "state": [obs["state"]]}
    done = False
    while not done:
        action = np.asarray(policy.act(obs), dtype=np.float32)
        obs, _, terminated, truncated, info = env.step(action)
        frames = np.stack([obs["image"], obs["wrist_image"]])[None]
        sims.append(scorer.similarities(frames, dictionary)[0][0])
        gt.append(info["stage_gt"])
        complete.append(np.asarray(info["stage_complete"], bool))
        actions.append(action)
        for k in obs_keys:
            obs_keys[k].append(obs[k])
        done = terminated or truncated
    env.close()
    demo = Demo.from_rollout(seed, obs_keys, actions)
    return Rollout(np.stack(sims), np.asarray(gt), np.stack(complete), demo)


def replay(sims: np.ndarray, config: SARConfig) -> dict[str, np.ndarray]:
    """Run a fresh 1-env tracker over recorded similarities; per-step kappa and advances."""
    tracker = StageTracker(1, sims.shape[1], config)
    u_all = config.scores(sims)  # (T, K)
    kappa, advanced, u_k = [], [], []
    for u in u_all:
        out = tracker.step(u[None])
        kappa.append(out["kappa_scored"][0])
        advanced.append(out["advanced"][0])
        u_k.append(out["u_kappa"][0])
    return {"kappa": np.array(kappa), "advanced": np.array(advanced), "u": np.array(u_k)}


def gt_ends(stage_gt: np.ndarray, n_gt: int) -> list[int | None]:
    ends = []
    for g in range(n_gt):
        hit = np.flatnonzero(stage_gt[1:] >= g)
        ends.append(int(hit[0]) if hit.size else None)
    return ends


def transition_figures(runs, trace, stage_map, n_gt) -> dict:
    hit = total = agree = steps = 0
    inverse: dict[int, int] = {}
    for d, g in stage_map.items():  # IoU matches come first and win over end matches
        inverse.setdefault(g, d)
    for run, tr in zip(runs, trace, strict=True):
        ends = gt_ends(run.stage_gt, n_gt)
        passed = {
            int(k): t for t, (k, a) in enumerate(zip(tr["kappa"], tr["advanced"], strict=True)) if a
        }
        for g, t_g in enumerate(ends):
            if t_g is None:
                continue
            total += 1
            d = inverse.get(g)
            if d is not None and d in passed and abs(passed[d] - t_g) <= TOLERANCE:
                hit += 1
        active_gt = np.minimum(run.stage_gt[:-1] + 1, n_gt - 1)  # before each action
        mapped = np.array([stage_map.get(int(k), -1) for k in tr["kappa"]])
        agree += int(np.sum(mapped == active_gt))
        steps += len(mapped)
    return {
        "transitions_within_8": hit / total if total else float("nan"),
        "transitions": total,
        "per_step_agreement": agree / steps,
    }


def false_advances(run, tr, stage_map, unmapped: bool = False) -> int:
    """Advances past a mapped stage whose GT stage is not complete (``unmapped``: past a
    discovered stage the IoU map matched to no GT stage instead)."""
    count = 0
    for t in np.flatnonzero(tr["advanced"]):
        g = stage_map.get(int(tr["kappa"][t]))
        if (g is None) if unmapped else (g is not None and not run.complete[t][g]):
            count += 1
    return count


def advance_figures(runs, trace, stage_map) -> dict:
    """False and unmapped advances per episode over ``runs``."""
    pairs = list(zip(runs, trace, strict=True))
    return {
        "false_advances_per_episode": float(
            np.mean([false_advances(r, tr, stage_map) for r, tr in pairs])
        ),
        "unmapped_advances_per_episode": float(
            np.mean([false_advances(r, tr, stage_map, unmapped=True) for r, tr in pairs])
        ),
    }


def hallucination(runs, trace, stage_map, theta=0.7) -> dict:
    meter = HallucinationMeter(theta)
    for run, tr in zip(runs, trace, strict=True):
        for t, k in enumerate(tr["kappa"]):
            g = stage_map.get(int(k))
            meter.update([tr["u"][t]], [g is not None and run.complete[t][g]], [g is not None])
    res = meter.result()
    return {"hr": res.hr, "above_theta": res.above, "steps": res.steps}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--task", default="stack")
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--other-episodes", type=int, default=5)
    parser.add_argument("--image-size", type=int, default=64)
    parser.add_argument("--policies", default="idle,random,hover,wrong_object")
    parser.add_argument("--checkpoint", default=None, help="score with this evaluator file")
    parser.add_argument("--json", default=None)
    args = parser.parse_args()

    from evovla_sb3.rewards.compact import CompactEvaluator, load_default_evaluator

    scorer = (
        CompactEvaluator.load(args.checkpoint)
        if args.checkpoint
        else load_default_evaluator(args.task)
    )
    dictionary = load_shipped_dictionary(args.task)
    n_gt = len(make_env(args.task).unwrapped.tracker.stages)
    t0 = time.time()
    experts = [
        rollout(args.task, "expert", SEED_BASE + i, scorer, dictionary, args.image_size)
        for i in range(args.episodes)
    ]
    objects = task_class(args.task).object_names
    disc = [segment(r.demo, dictionary.events, objects) for r in experts]
    recall = stage_recall(
        [gt_ends(r.stage_gt, n_gt) for r in experts],
        disc,
        [str(g) for g in range(n_gt)],
        dictionary.num_stages,
    )
    stage_map = recall.stage_map
    median_stage = float(
        np.median(np.diff([-1, *[e for e in gt_ends(experts[0].stage_gt, n_gt) if e is not None]]))
    )
    configs = {"alpha=0.05": SARConfig()}
    short = round(min(1.0, 2.0 / median_stage), 3)  # EMA time constant 1/alpha < median stage
    configs[f"alpha={short}"] = SARConfig(alpha=short)
    report = {
        "task": args.task,
        "episodes": args.episodes,
        "recall": recall.recall,
        "end_mapped_stages": recall.end_mapped,
        "median_gt_stage_steps": median_stage,
        "configs": {},
    }
    for name, cfg in configs.items():
        trace = [replay(r.sims, cfg) for r in experts]
        fig = transition_figures(experts, trace, stage_map, n_gt)
        advances = advance_figures(experts, trace, stage_map)
        fig.update({f"expert_{k}": v for k, v in advances.items()})
        fig["expert_hr"] = hallucination(experts, trace, stage_map)
        report["configs"][name] = fig
    others = {}
    for policy in [p for p in args.policies.split(",") if p]:
        runs = [
            rollout(args.task, policy, SEED_BASE + 500 + i, scorer, dictionary, args.image_size)
            for i in range(args.other_episodes)
        ]
        cfg = SARConfig()
        trace = [replay(r.sims, cfg) for r in runs]
        others[policy] = {
            "advances_per_episode": float(np.mean([tr["advanced"].sum() for tr in trace])),
            **advance_figures(runs, trace, stage_map),
            "hr": hallucination(runs, trace, stage_map),
            "episodes": len(runs),
        }
    report["policies"] = others
    report["seconds"] = round(time.time() - t0, 1)
    print(json.dumps(report, indent=2, default=float))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(report, f, indent=2, default=float)


if __name__ == "__main__":
    dataclasses  # noqa: B018 - keep the import for SARConfig replace in interactive use
    main()
