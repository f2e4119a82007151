"""How DualValuePPO takes its second stream out of SB3's rollout loop, which it does not copy.

SB3's ``OnPolicyAlgorithm.collect_rollouts`` (2.9) does, at each step::

    actions, values, log_probs = policy(obs)            # forward: V_e only
    new_obs, rewards, dones, infos = env.step(actions)
    callback.on_step()                                  # locals: rewards, infos, dones
    for each timeout: rewards[i] += gamma * policy.predict_values(terminal_obs)
    rollout_buffer.add(obs, actions, rewards, starts, values, log_probs)

and after the last step ``rollout_buffer.compute_returns_and_advantage(predict_values(new_obs),
dones)``, then ``callback.on_rollout_end()``. It passes on V_e and the env's reward (the shaping
wrapper's ``r_e + rho r_i``) only. Three seams give DualValuePPO the rest:

1. the policy's extra outputs: after ``keep_extra_outputs()``, EvoVLAPolicy's ``forward`` and
   ``predict_values`` keep V_i of their pass (and ``forward`` the action chunk, which the
   temporal ensemble takes in ``env.step``);
2. :class:`DualStreams`, the first callback (``DualValuePPO._init_callback``): in ``on_step``
   it splits the infos' rewards into r_e and r_i, bootstraps both at timeouts from their own
   critic, and stages them with the V_i the step's ``forward`` kept, before SB3's terminal
   ``predict_values`` calls replace it; at rollout end it fills the clone anchor's chunks and
   logs each reward term;
3. the dual buffer (``rollout_buffer_class``): ``add`` stores the staged step, and
   ``compute_returns_and_advantage`` reads V_i of ``new_obs`` from the policy, which SB3's
   ``predict_values(new_obs)`` call has just left there.

tests/test_dual_ppo.py pins this order (the ``test_sb3_*`` tests); the SB3 pin (``>=2.9,<2.10``)
keeps it from moving under us.
"""

from __future__ import annotations

import numpy as np
import torch as th
from stable_baselines3.common.callbacks import BaseCallback

from evovla_sb3.rewards.shaping import TERM_KEYS

__all__ = ["DualStreams", "split_rewards"]


def split_rewards(rewards, infos, sums: dict[str, float], counts: dict[str, int]):
    """``(r_e, r_i)`` float32 arrays from ``infos`` (the env's reward and 0 where absent);
    adds this step's r_e, r_i and every other reward term present to ``sums`` / ``counts``."""
    rewards_e = np.array(rewards, dtype=np.float32)  # a copy: SB3 bootstraps its array in place
    rewards_i = np.zeros_like(rewards_e)
    for idx, info in enumerate(infos):
        if "reward_extrinsic" in info:
            rewards_e[idx] = info["reward_extrinsic"]
        if "reward_intrinsic" in info:
            rewards_i[idx] = info["reward_intrinsic"]
        for key in TERM_KEYS[1:-1]:
            if key in info:
                sums[key] = sums.get(key, 0.0) + float(info[key])
                counts[key] = counts.get(key, 0) + 1
    for key, stream in (("reward_extrinsic", rewards_e), ("reward_intrinsic", rewards_i)):
        sums[key] = sums.get(key, 0.0) + float(stream.sum())
        counts[key] = counts.get(key, 0) + len(stream)
    return rewards_e, rewards_i


class DualStreams(BaseCallback):
    """DualValuePPO's per-step hook into SB3's rollout loop (module doc, seam 2).

    ``self.model`` is the DualValuePPO; it puts this callback first, so every other callback's
    ``on_rollout_end`` sees the buffer complete.
    """

    def __init__(self) -> None:
        super().__init__()
        self.sums: dict[str, float] = {}  # per reward term, over the rollout's steps
        self.counts: dict[str, int] = {}

    def _on_rollout_start(self) -> None:
        buffer = self.model.rollout_buffer
        buffer.policy, buffer.rho = self.model.policy, self.model.rho  # its compute's defaults
        self.sums, self.counts = {}, {}

    def _on_step(self) -> bool:
        infos, policy = self.locals["infos"], self.model.policy
        rewards_e, rewards_i = split_rewards(self.locals["rewards"], infos, self.sums, self.counts)
        # read before SB3's predict_values calls on terminal observations replace it
        values_i = policy.last_values_intrinsic
        for idx, done in enumerate(self.locals["dones"]):
            # SB3's timeout test, copied (GitHub issue #633): SB3 bootstraps only its own
            # reward array; here each stream from its own critic
            if (
                done
                and infos[idx].get("terminal_observation") is not None
                and infos[idx].get("TimeLimit.truncated", False)
            ):
                terminal_obs = policy.obs_to_tensor(infos[idx]["terminal_observation"])[0]
                with th.no_grad():
                    terminal_e, terminal_i = policy.predict_values_dual(terminal_obs)
                rewards_e[idx] += self.model.gamma * terminal_e[0]
                rewards_i[idx] += self.model.gamma * terminal_i[0]
        self.model.rollout_buffer.stage_step(rewards_e, rewards_i, values_i)
        return True

    def _on_rollout_end(self) -> None:
        if self.model.anchor_policy is not None:
            self.model.fill_anchor(self.model.rollout_buffer)
        for key, total in self.sums.items():
            self.logger.record(f"rollout/{key}", total / max(self.counts[key], 1))
