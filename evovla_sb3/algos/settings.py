"""PPO's settings, typed: the one place where each PPO default and range is written.

:class:`PPOSettings` is the ``[ppo]`` table of a training config, and
:class:`~evovla_sb3.algos.DualValuePPO` takes its keyword defaults from it, so a config's PPO
and a hand-built ``DualValuePPO(policy, env)`` train with the same values.

Example::

    from evovla_sb3.algos.settings import PPOSettings
    PPOSettings(learning_rate=3e-4).n_steps   # 128
    PPOSettings(gamma=1.5)                    # ConfigError: gamma = 1.5 is out of range ...
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import Field

from evovla_sb3.settings import Settings

__all__ = ["TRAINABLE", "PPOSettings"]

#: which policy parameters PPO's updates move (``trainable``): everything, or the MLPs and heads
#: on top of the features extractor (image encoders, FiLM and fused trunk frozen)
TRAINABLE = ("all", "heads")


def _real(**bounds):
    """A finite float field with these bounds (NaN and infinities refused)."""
    return Field(allow_inf_nan=False, **bounds)


class PPOSettings(Settings):
    """PPO hyperparameters (paper Table 7 where it gives them).

    Attributes:
        learning_rate: Adam step size, (0, 1) (paper 3e-4; default 1e-4: fine-tuning a clone,
            Adam moves every weight by about this much per update whatever the gradient's
            size, and 3e-4 undid the clone within 64 updates, docs/training.md).
        n_steps: rollout length per env, int >= 8.
        batch_size: minibatch size, int >= 8 (paper 256).
        n_epochs: optimization epochs per rollout, int >= 1.
        gamma: discount in (0, 1] (paper 0.995).
        gae_lambda: GAE lambda in [0, 1] (paper 0.95).
        clip_range: PPO clip in (0, 1) (paper 0.2).
        ent_coef: entropy weight >= 0 (paper 0.01).
        vf_coef: value-loss weight >= 0.
        max_grad_norm: gradient clip > 0 (paper 0.5).
        rho: intrinsic weight in the advantage, [0, 1] (paper 0.6; evovla only).
        anchor_coef: weight of the clone anchor, a KL-style penalty on the action chunk's
            distance from the BC policy's at the rollout observations, finite >= 0 (0: none,
            the paper's PPO; default 1: measured to hold the Stack clone where plain PPO lost
            it; :class:`~evovla_sb3.algos.DualValuePPO`). Acts only after a BC phase.
        critic_warmup_steps: PPO environment steps (all envs) during which only the critics
            learn from the policy's own rollouts, int >= 0 (0: none).
        trainable: which policy parameters PPO moves: ``"all"`` (the paper) or ``"heads"``
            (the features extractor stays as BC left it).
        normalize_advantage: whether each minibatch's advantages are scaled to zero mean and
            unit variance, bool (SB3's default, true). Normalized, a rollout without any reward
            (most of them, for a sparse task at a few episodes per rollout) moves the policy as
            far as one with a success; false keeps the advantages' size, measured no better
            than true from four Stack clones (docs/training.md).
    """

    _what = "ppo"

    learning_rate: Annotated[float, _real(gt=0, lt=1)] = 1e-4
    n_steps: Annotated[int, Field(ge=8)] = 128
    batch_size: Annotated[int, Field(ge=8)] = 256
    n_epochs: Annotated[int, Field(ge=1)] = 4
    gamma: Annotated[float, _real(gt=0, le=1)] = 0.995
    gae_lambda: Annotated[float, _real(ge=0, le=1)] = 0.95
    clip_range: Annotated[float, _real(gt=0, lt=1)] = 0.2
    ent_coef: Annotated[float, _real(ge=0)] = 0.01
    vf_coef: Annotated[float, _real(ge=0)] = 0.5
    max_grad_norm: Annotated[float, _real(gt=0)] = 0.5
    rho: Annotated[float, _real(ge=0, le=1)] = 0.6
    anchor_coef: Annotated[float, _real(ge=0)] = 1.0
    critic_warmup_steps: Annotated[int, Field(ge=0)] = 0
    trainable: Literal[TRAINABLE] = "all"
    normalize_advantage: bool = True
