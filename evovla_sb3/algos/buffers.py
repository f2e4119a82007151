"""Rollout buffers that keep the extrinsic and intrinsic streams apart: r_e, r_i, V_e, V_i.

SB3's own fields keep their meaning for the extrinsic stream (``rewards`` = r_e, ``values`` = V_e,
``returns`` = the TD(lambda) return of r_e), so whatever reads an SB3 buffer (explained variance,
callbacks) sees the extrinsic critic. Added: ``rewards_intrinsic``, ``values_intrinsic``,
``returns_intrinsic``, and the per-stream advantages ``advantages_extrinsic`` /
``advantages_intrinsic``. ``advantages`` holds the combined one (DESIGN section 6)::

    A = (1 - rho) * A_e + rho * A_i

with each stream's GAE computed by the same recursion as SB3's ``RolloutBuffer`` (so with
rho = 0, ``advantages`` and ``returns`` equal SB3's bit for bit). ``r_i`` is stored as the
shaping wrapper reports it, unweighted: rho is applied once, here, in the advantage.

SB3's ``collect_rollouts`` fills the buffer with its own calls, which carry V_e and the env's
reward only (:mod:`evovla_sb3.algos.rollout_hooks`): before each ``add`` DualValuePPO's hook
stages the step's r_e, r_i and V_i (:meth:`~DualRolloutBuffer.stage_step`), and
``compute_returns_and_advantage`` reads V_i of the observation after the rollout from ``policy``
(its ``last_values_intrinsic``, left by the ``predict_values`` call SB3 makes just before) and
rho from ``rho``, both set by that hook. Called directly, the buffer takes them as arguments.
"""

from __future__ import annotations

from collections.abc import Generator
from typing import NamedTuple

import numpy as np
import torch as th
from stable_baselines3.common.buffers import DictRolloutBuffer, RolloutBuffer
from stable_baselines3.common.type_aliases import TensorDict

__all__ = [
    "DictDualRolloutBuffer",
    "DualRolloutBuffer",
    "DualRolloutBufferSamples",
    "gae",
]


class DualRolloutBufferSamples(NamedTuple):
    """SB3's ``RolloutBufferSamples`` fields, then the intrinsic critic's old values and returns."""

    observations: th.Tensor | TensorDict
    actions: th.Tensor
    old_values: th.Tensor
    old_log_prob: th.Tensor
    advantages: th.Tensor
    returns: th.Tensor
    old_values_intrinsic: th.Tensor
    returns_intrinsic: th.Tensor
    #: the clone anchor's flattened action chunk at each observation, ``(batch, D)``; D = 0
    #: when the algorithm keeps no anchor
    anchor: th.Tensor


def gae(
    rewards: np.ndarray,
    values: np.ndarray,
    episode_starts: np.ndarray,
    last_values: np.ndarray,
    dones: np.ndarray,
    gamma: float,
    gae_lambda: float,
) -> np.ndarray:
    """GAE(lambda) advantages ``(T, n_envs)``, the recursion of SB3's RolloutBuffer verbatim.

    ``episode_starts[t]`` marks that step ``t`` began an episode, so step ``t - 1`` was its
    predecessor's last; ``dones`` (per env) and ``last_values`` close the rollout. Truncated
    episodes must already have ``gamma * V(terminal_obs)`` added to their last reward.
    """
    advantages = np.zeros_like(rewards)
    last_gae_lam = 0
    n_steps = rewards.shape[0]
    for step in reversed(range(n_steps)):
        if step == n_steps - 1:
            next_non_terminal = 1.0 - dones.astype(np.float32)
            next_values = last_values
        else:
            next_non_terminal = 1.0 - episode_starts[step + 1]
            next_values = values[step + 1]
        delta = rewards[step] + gamma * next_values * next_non_terminal - values[step]
        last_gae_lam = delta + gamma * gae_lambda * next_non_terminal * last_gae_lam
        advantages[step] = last_gae_lam
    return advantages


class _DualMixin:
    """What both dual buffers add to their SB3 base: storage, GAE per stream, sampling."""

    _extra = ("values_intrinsic", "advantages_intrinsic", "returns_intrinsic", "anchor")
    #: defaults of compute_returns_and_advantage: the advantage's rho, and the policy whose
    #: ``last_values_intrinsic`` is V_i of the observation after the rollout (None: zeros)
    rho: float = 0.0
    policy = None
    _staged: tuple | None = None

    def reset(self) -> None:
        shape = (self.buffer_size, self.n_envs)
        self.rewards_intrinsic = np.zeros(shape, dtype=np.float32)
        self.values_intrinsic = np.zeros(shape, dtype=np.float32)
        self.returns_intrinsic = np.zeros(shape, dtype=np.float32)
        self.advantages_extrinsic = np.zeros(shape, dtype=np.float32)
        self.advantages_intrinsic = np.zeros(shape, dtype=np.float32)
        self.anchor = np.zeros((*shape, 0), dtype=np.float32)  # DualValuePPO.fill_anchor
        self._staged = None
        super().reset()

    def stage_step(
        self,
        reward_extrinsic: np.ndarray,
        reward_intrinsic: np.ndarray,
        value_intrinsic: th.Tensor | None,
    ) -> None:
        """This step's r_e and r_i (each bootstrapped at timeouts) and V_i, for the next
        :meth:`add`, which stores them in place of its ``reward`` (the env's, plus
        ``gamma V_e`` at timeouts: SB3's) and of its defaults for r_i and V_i."""
        self._staged = (reward_extrinsic, reward_intrinsic, value_intrinsic)

    def add(  # type: ignore[override]
        self,
        obs,
        action: np.ndarray,
        reward: np.ndarray,
        episode_start: np.ndarray,
        value: th.Tensor,
        log_prob: th.Tensor,
        reward_intrinsic: np.ndarray | None = None,
        value_intrinsic: th.Tensor | None = None,
    ) -> None:
        """SB3's ``add`` (``reward`` is r_e, ``value`` V_e) plus this step's r_i and V_i.

        ``reward_intrinsic`` / ``value_intrinsic`` default to zeros (plain PPO data); a step
        staged with :meth:`stage_step` replaces ``reward`` and both. The clone anchor's chunks
        (``anchor``) are filled for the whole rollout once it is collected.
        """
        if self._staged is not None:
            (reward, reward_intrinsic, value_intrinsic), self._staged = self._staged, None
        pos = self.pos  # super().add advances it
        super().add(obs, action, reward, episode_start, value, log_prob)
        if reward_intrinsic is not None:
            self.rewards_intrinsic[pos] = np.asarray(reward_intrinsic)
        if value_intrinsic is not None:
            self.values_intrinsic[pos] = value_intrinsic.clone().cpu().numpy().flatten()

    def compute_returns_and_advantage(  # type: ignore[override]
        self,
        last_values: th.Tensor,
        dones: np.ndarray,
        last_values_intrinsic: th.Tensor | None = None,
        rho: float | None = None,
    ) -> None:
        """Per-stream GAE and TD(lambda) returns, then ``A = (1 - rho) A_e + rho A_i``.

        Args:
            last_values: V_e of the observation after the last step, one per env.
            dones: whether each env's last step ended its episode.
            last_values_intrinsic: V_i of that observation (default: the ``policy``'s
                ``last_values_intrinsic``, zeros without one).
            rho: intrinsic weight in [0, 1] (paper 0.6; default ``self.rho``); 0 reproduces
                SB3's advantages.
        """
        if last_values_intrinsic is None and self.policy is not None:
            last_values_intrinsic = self.policy.last_values_intrinsic
        rho = self.rho if rho is None else rho
        last_e = last_values.clone().cpu().numpy().flatten()
        if last_values_intrinsic is None:
            last_i = np.zeros_like(last_e)
        else:
            last_i = last_values_intrinsic.clone().cpu().numpy().flatten()
        args = (self.episode_starts,)
        self.advantages_extrinsic = gae(
            self.rewards, self.values, *args, last_e, dones, self.gamma, self.gae_lambda
        )
        self.advantages_intrinsic = gae(
            self.rewards_intrinsic,
            self.values_intrinsic,
            *args,
            last_i,
            dones,
            self.gamma,
            self.gae_lambda,
        )
        self.returns = self.advantages_extrinsic + self.values
        self.returns_intrinsic = self.advantages_intrinsic + self.values_intrinsic
        # combined before any normalization: the extrinsic advantage of a sparse task has
        # near-zero spread on its own (normalization happens per minibatch, in train)
        self.advantages = (
            (1.0 - rho) * self.advantages_extrinsic + rho * self.advantages_intrinsic
        ).astype(np.float32)

    def get(self, batch_size: int | None = None) -> Generator[DualRolloutBufferSamples, None, None]:
        if not self.generator_ready:
            # the base class flattens its own fields on this first call; flatten ours first
            for name in self._extra:
                self.__dict__[name] = self.swap_and_flatten(self.__dict__[name])
        yield from super().get(batch_size)

    def _get_samples(self, batch_inds: np.ndarray, env=None) -> DualRolloutBufferSamples:
        base = super()._get_samples(batch_inds, env)
        return DualRolloutBufferSamples(
            *base,
            old_values_intrinsic=self.to_torch(self.values_intrinsic[batch_inds].flatten()),
            returns_intrinsic=self.to_torch(self.returns_intrinsic[batch_inds].flatten()),
            anchor=self.to_torch(self.anchor[batch_inds]),
        )


class DualRolloutBuffer(_DualMixin, RolloutBuffer):
    """:class:`~stable_baselines3.common.buffers.RolloutBuffer` with r_i, V_i and per-stream GAE.

    Constructor arguments as SB3's ``RolloutBuffer`` (buffer_size, observation_space,
    action_space, device, gae_lambda, gamma, n_envs).
    """


class DictDualRolloutBuffer(_DualMixin, DictRolloutBuffer):
    """:class:`~stable_baselines3.common.buffers.DictRolloutBuffer` with r_i, V_i and per-stream
    GAE, for Dict observations (the EvoVLA case). Constructor arguments as SB3's."""
