"""Dual-value PPO: separate extrinsic and intrinsic critics, advantages mixed by rho."""

from evovla_sb3.algos.buffers import (
    DictDualRolloutBuffer,
    DualRolloutBuffer,
    DualRolloutBufferSamples,
    gae,
)
from evovla_sb3.algos.dual_ppo import (
    DualValuePPO,
    NotDualPolicyError,
    RewardNormalizationError,
    check_no_reward_normalization,
)

__all__ = [
    "DictDualRolloutBuffer",
    "DualRolloutBuffer",
    "DualRolloutBufferSamples",
    "DualValuePPO",
    "NotDualPolicyError",
    "RewardNormalizationError",
    "check_no_reward_normalization",
    "gae",
]
