"""Evaluation: reference policies, the episode runner, summaries and video recording."""

from evovla_sb3.evaluation.runner import EpisodeResult, EvalSummary, evaluate, run_episode

__all__ = ["EpisodeResult", "EvalSummary", "evaluate", "run_episode"]
