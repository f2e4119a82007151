"""What the integration examples share: scorer flags and construction, and the printed report."""

from __future__ import annotations

import argparse
import sys

import numpy as np
import torch

from evovla_sb3.rewards.shaping import TERM_KEYS


def add_scorer_args(parser: argparse.ArgumentParser) -> None:
    """The ``--steps/--seed/--image-size/--policy`` and scorer flags of every example."""
    parser.add_argument("--steps", type=int, default=200, help="env steps to run (>= 40)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--image-size", type=int, default=64)
    parser.add_argument("--policy", choices=("scripted", "random"), default="scripted")
    parser.add_argument("--scorer", choices=("compact", "openclip"), default="compact")
    parser.add_argument("--evaluator", default=None, help="trained compact evaluator checkpoint")
    parser.add_argument("--model", default="ViT-B-32", help="open_clip architecture")
    parser.add_argument("--pretrained", default=None, help="open_clip tag or weights file")


def build_scorer(args, dictionary, num_views: int, env_name: str):
    """The scorer the flags ask for, and a label saying whether it is calibrated."""
    if args.scorer == "openclip":
        from evovla_sb3.rewards.openclip_scorer import OpenCLIPScorer

        scorer = OpenCLIPScorer(args.model, pretrained=args.pretrained, view=0)
        if args.pretrained is None:
            return scorer, f"OpenCLIPScorer({args.model}), random weights -- UNCALIBRATED"
        return scorer, f"OpenCLIPScorer({args.model}, {args.pretrained}) (not tuned on {env_name})"
    from evovla_sb3.rewards.compact import CompactConfig, CompactEvaluator

    if args.evaluator is not None:
        scorer = CompactEvaluator.load(args.evaluator)
        if scorer.num_views != num_views:
            sys.exit(f"{args.evaluator} reads {scorer.num_views} views; {env_name} has {num_views}")
        return scorer, f"CompactEvaluator({args.evaluator}), task {scorer.task!r}"
    texts = list(dict.fromkeys(t for triplet in dictionary.triplets for t in triplet.texts()))
    with torch.random.fork_rng(devices=[]):  # seeded init, global RNG left as it was
        torch.manual_seed(args.seed)
        scorer = CompactEvaluator(
            CompactConfig(image_size=64, num_views=num_views),
            basis_texts=texts,
            task=dictionary.task_name,
            instruction=dictionary.task_description,
        )
    return scorer, "CompactEvaluator architecture, random weights -- UNCALIBRATED"


def print_report(
    label: str,
    env_line: str,
    steps: int,
    elapsed: float,
    terms: dict,
    losses,
    stages: list,
    num_stages: int,
) -> None:
    """Per-term mean rewards, the POE loss at the start vs the end, stages reached."""
    losses = np.asarray(losses)
    print(f"scorer: {label}")
    print(env_line)
    print(f"shaped steps/s: {steps / elapsed:.1f} (scorer, POE and memory included)")
    print("mean reward per step:")
    for key in TERM_KEYS:
        print(f"  {key:22s} {np.mean(terms[key]):+.5f}")
    print(
        f"POE forward loss: first 20 steps {np.nanmean(losses[:20]):.4f} -> "
        f"last 20 steps {np.nanmean(losses[-20:]):.4f}"
    )
    print(f"highest stage reached per episode (of {num_stages}): {stages}")
