"""Training: config, BC warm start, checkpoint bundles, the ``evovla train`` pipeline, reports.

Modules: :mod:`~evovla_sb3.training.config` (TrainConfig, validated loading),
:mod:`~evovla_sb3.training.bc` (demo replay, BC, critic warm-up),
:mod:`~evovla_sb3.training.envs` (the policy's env stack), :mod:`~evovla_sb3.training.bundle`
(checkpoint bundles), :mod:`~evovla_sb3.training.callbacks` (periodic eval / checkpoints),
:mod:`~evovla_sb3.training.report` (report.json and figures),
:mod:`~evovla_sb3.training.preparation` (demos, dictionary and evaluator, cached) and
:mod:`~evovla_sb3.training.pipeline` (:func:`~evovla_sb3.training.pipeline.run_training`).
"""

from evovla_sb3.training.config import BASELINES, ConfigError, PPOSettings, TrainConfig, load_config

__all__ = ["BASELINES", "ConfigError", "PPOSettings", "TrainConfig", "load_config"]
