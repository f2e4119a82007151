"""VecTemporalEnsemble: PPO acts through the temporal ensemble of the policy's action chunks.

PPO samples the first action ``x_t ~ N(mu_t[0], sigma)`` of the newest chunk, exactly as with
the first-action executor, and stores ``x_t`` and its log-probability. This wrapper executes

    a_t = w_0 x_t + sum_{k >= 1} w_k mu_{t-k}[k]

the ACT ensemble (:class:`~evovla_sb3.evaluation.executors.ChunkEnsemble`) with the newest
chunk's row 0 replaced by the sample: the older chunks' predictions were made at earlier steps
and are held here, part of the environment's state as PPO sees it. ``a_t`` is an affine function
of ``x_t`` with constants fixed at rollout time, so ``log p(a_t) = log p(x_t) - A log w_0``; the
Jacobian term is the same for the old and the new policy and cancels in PPO's ratio, which is
therefore the ratio of the first-action Gaussian that SB3 computes (docs/training.md,
"Executors"). With the Gaussian's mean as ``x_t`` this is :class:`TemporalEnsemble` exactly.

The rows ``mu_t[1..]`` are the policy's means at the observation the action was chosen for: the
chunk of the algorithm's own forward pass when there is one (given with :meth:`provide_chunk`,
or kept by the policy's ``forward``, which :class:`~evovla_sb3.algos.DualValuePPO` has it do:
``take_last_chunk``), else one extra ``predict_action_chunk`` pass here (SB3's PPO).

Example::

    model = DualValuePPO(EvoVLAPolicy, venv, ...)
    model.set_env(VecTemporalEnsemble(venv, model.policy))
    model.learn(4096)
"""

from __future__ import annotations

import numpy as np
import torch as th
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper

from evovla_sb3.evaluation.executors import ChunkEnsemble, chunk_size_of

__all__ = ["VecTemporalEnsemble", "ensemble_of"]


class VecTemporalEnsemble(VecEnvWrapper):
    """Execute the temporal ensemble of ``policy``'s chunks, its row 0 the given action.

    Args:
        venv: the VecEnv PPO trains on (Box actions).
        policy: an EvoVLAPolicy (anything with ``predict_action_chunk`` and ``chunk_size``).
        decay: ``m`` of ACT's weights ``exp(-m i)``, >= 0 (0.01 as in ACT and the evaluation).
        horizon: how many of each chunk's actions take part, 1..C (None: all C).
    """

    def __init__(self, venv: VecEnv, policy, decay: float = 0.01, horizon: int | None = None):
        super().__init__(venv)
        self.policy = policy
        self._chunk_shape = (
            venv.num_envs,
            chunk_size_of(policy),
            int(np.prod(venv.action_space.shape)),
        )
        self._ensemble = ChunkEnsemble(*self._chunk_shape, decay, horizon)
        self._obs = None
        self._provided: np.ndarray | None = None
        self._low, self._high = venv.action_space.low, venv.action_space.high

    def reset(self):
        self._obs = self.venv.reset()
        self._provided = None
        self._forward_chunk()  # a chunk for the observation before the reset is stale
        self._ensemble.episode_done(np.ones(self.num_envs, bool))
        return self._obs

    def provide_chunk(self, chunk) -> None:
        """The policy's chunk means ``(n_envs, chunk_size, action_dim)`` at the current
        observation, computed by the caller's forward pass: the next :meth:`step_async` uses
        them instead of a second pass (on Stack at 64 px that pass was ~12% of PPO's time)."""
        chunk = np.asarray(chunk, np.float32)
        if chunk.shape != self._chunk_shape:
            raise ValueError(f"provide_chunk: shape {chunk.shape}, expected {self._chunk_shape}")
        self._provided = chunk

    def step_async(self, actions: np.ndarray) -> None:
        if self._obs is None:
            raise RuntimeError("VecTemporalEnsemble.step_async before reset(): reset the VecEnv")
        chunk, self._provided = self._provided, None
        if chunk is None:
            chunk = self._forward_chunk()
        if chunk is None:
            training = self.policy.training
            self.policy.set_training_mode(False)
            with th.no_grad():
                chunk = self.policy.predict_action_chunk(self._obs).cpu().numpy()
            self.policy.set_training_mode(training)
        chunk = chunk.copy()  # row 0 is overwritten; the caller's array stays as it was
        chunk[:, 0] = np.asarray(actions, np.float32).reshape(chunk[:, 0].shape)
        executed = np.clip(self._ensemble.push(chunk), self._low, self._high)
        self.venv.step_async(executed)

    def _forward_chunk(self) -> np.ndarray | None:
        # the chunk the policy's last forward pass kept (SB3's rollout loop calls forward, then
        # steps this env); taking it clears it, so it serves that one step only
        take = getattr(self.policy, "take_last_chunk", None)
        chunk = take() if callable(take) else None
        if chunk is None or tuple(chunk.shape) != self._chunk_shape:
            return None
        return np.asarray(chunk.cpu().numpy(), np.float32)

    def step_wait(self):
        obs, rewards, dones, infos = self.venv.step_wait()
        self._ensemble.episode_done(dones)
        self._obs = obs
        return obs, rewards, dones, infos


def ensemble_of(venv, policy) -> VecTemporalEnsemble | None:
    """The :class:`VecTemporalEnsemble` executing ``policy``'s chunks in ``venv``'s wrapper
    chain (SB3 may wrap it further, e.g. in ``VecTransposeImage``), or None."""
    while venv is not None:
        if isinstance(venv, VecTemporalEnsemble):
            return venv if venv.policy is policy else None
        venv = getattr(venv, "venv", None)
    return None
