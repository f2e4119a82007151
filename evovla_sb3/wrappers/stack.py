"""shape_env: the full EvoVLA gymnasium wrapper stack for one env, as a ShapingConfig says."""

from __future__ import annotations

import gymnasium as gym

from evovla_sb3.rewards.shaping import ShapingConfig
from evovla_sb3.wrappers.monitor import HallucinationMonitor
from evovla_sb3.wrappers.providers import ImageProvider, PoseProvider
from evovla_sb3.wrappers.shaping import (
    CappedExploration,
    IntrinsicReward,
    MemoryGatedProgress,
    PoseCuriosity,
    StageAlignedReward,
)

__all__ = ["shape_env"]


def shape_env(
    env: gym.Env,
    scorer,
    dictionary,
    config: ShapingConfig | None = None,
    image_provider: ImageProvider | None = None,
    pose_provider: PoseProvider | None = None,
    stage_map: dict[int, int] | None = None,
    monitor: bool = False,
) -> gym.Env:
    """Wrap ``env`` in StageAlignedReward -> PoseCuriosity -> MemoryGatedProgress ->
    CappedExploration -> IntrinsicReward (-> HallucinationMonitor), leaving out what ``config``
    leaves out (its ablations; ``exploration_budget=None`` drops CappedExploration).

    Args:
        env: the env to shape.
        scorer: frozen image-text scorer.
        dictionary: stage dictionary.
        config: :class:`ShapingConfig` (``poe=None`` drops PoseCuriosity, ``memory=None``
            drops MemoryGatedProgress).
        image_provider: frame source (default: the ``image`` / ``wrist_image`` keys).
        pose_provider: pose source (default: our tasks' simulator).
        stage_map: discovered -> ground-truth stage map for the monitor (default identity).
        monitor: add the evaluation-only :class:`HallucinationMonitor` on top.

    Example:
        >>> env = shape_env(make_env("stack", obs_mode="both", image_size=64),
        ...                 load_default_evaluator("stack"), load_shipped_dictionary("stack"))
        >>> obs, info = env.reset(seed=0)
        >>> sorted(obs)[:3]
        ['image', 'instruction', 'memory']
    """
    cfg = config if config is not None else ShapingConfig()
    threads, device = cfg.torch_threads, cfg.device
    env = StageAlignedReward(env, scorer, dictionary, image_provider, cfg.sar, threads=threads)
    if cfg.poe is not None:
        env = PoseCuriosity(env, pose_provider, cfg.poe, cfg.seed, device, threads)
    if cfg.memory is not None:
        env = MemoryGatedProgress(env, cfg.memory, cfg.seed, device, threads)
    if cfg.exploration_budget is not None:
        env = CappedExploration(env, cfg.exploration_budget)
    env = IntrinsicReward(env, cfg.rho)
    if monitor:
        env = HallucinationMonitor(env, stage_map, cfg.sar.theta)
    return env
