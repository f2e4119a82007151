"""DualValuePPO: SB3 PPO with separate extrinsic and intrinsic critics (DESIGN section 6).

Each step's ``r_e`` and ``r_i`` come from ``infos[i]["reward_extrinsic"]`` and
``infos[i]["reward_intrinsic"]`` (written by the shaping wrappers; without them ``r_e`` is the
env's reward and ``r_i = 0``: plain PPO). V_e learns the TD(lambda) return of ``r_e``, V_i that
of the *unweighted* ``r_i``; the policy follows ``A = (1 - rho) A_e + rho A_i`` (paper
"Training Objective"), normalized per minibatch after combining, as SB3 normalizes. rho is
applied once, there: the combined reward the wrapper returns (``r_e + rho r_i``) is not used.

Loss: clipped surrogate + ``vf_coef * L(V_e) + vf_coef_intrinsic * L(V_i)`` - ``ent_coef * H``,
plus, for fine-tuning a cloned policy (docs/training.md, "PPO from the clone"), ``anchor_coef``
times the clone anchor: after :meth:`DualValuePPO.set_anchor`, a frozen copy of the policy
predicts its action chunk at every rollout observation, and the loss adds

    0.5 * mean_over_chunk_rows( sum_over_dims( ((chunk - chunk_anchor) / sigma_anchor)^2 ) )

which for the first row is KL(anchor || policy) at equal stds; the later rows (which the temporal
ensemble executes) are held the same way, as PPO's surrogate never trains them. Two more levers
choose which parameters move: ``trainable`` (``"all"``, or ``"heads"``: the image encoders and the
fused trunk stay as BC left them, only the actor/critic MLPs, heads and log-std train) and
``critic_warmup_steps`` (until then only the critics learn, so the first policy updates do not
follow the advantages of an untrained critic).
Truncated episodes (``TimeLimit.truncated``) bootstrap both streams from their own critic at
``infos[i]["terminal_observation"]``, as SB3 does for its one. With rho = 0 and no intrinsic
reward, the advantages and returns are SB3 PPO's exactly.

Example::

    model = DualValuePPO(EvoVLAPolicy, venv, rho=0.6, n_steps=256, policy_kwargs=dict(
        backbone="cnn", chunk_size=8))
    model.learn(100_000)
"""

from __future__ import annotations

import copy
import math
import numbers
from typing import Any, ClassVar

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3 import PPO
from stable_baselines3.common.buffers import DictRolloutBuffer, RolloutBuffer
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import Schedule
from stable_baselines3.common.utils import explained_variance, obs_as_tensor
from stable_baselines3.common.vec_env import VecEnv, VecNormalize
from torch.nn import functional as F

from evovla_sb3.algos.buffers import DictDualRolloutBuffer, DualRolloutBuffer
from evovla_sb3.algos.settings import TRAINABLE, PPOSettings
from evovla_sb3.errors import EvoVLAError, InvalidConfigError
from evovla_sb3.policies import DUAL_METHODS, EvoVLAPolicy
from evovla_sb3.rewards.shaping import TERM_KEYS
from evovla_sb3.wrappers.chunk import ensemble_of

#: one default per setting: a hand-built DualValuePPO trains with a config's PPO values
_DEFAULTS = PPOSettings()

__all__ = [
    "TRAINABLE",
    "DualValuePPO",
    "NotDualPolicyError",
    "RewardNormalizationError",
    "check_no_reward_normalization",
]


class NotDualPolicyError(EvoVLAError, TypeError):
    """The policy lacks the dual-critic methods DualValuePPO needs."""


class RewardNormalizationError(EvoVLAError, ValueError):
    """A ``VecNormalize(norm_reward=True)`` in the VecEnv stack, which would mix the streams."""


def check_no_reward_normalization(env: VecEnv | None) -> None:
    """Raise :class:`RewardNormalizationError` if any layer of ``env`` normalizes rewards."""
    layer = env
    while layer is not None:
        if isinstance(layer, VecNormalize) and layer.norm_reward:
            raise RewardNormalizationError(
                "the VecEnv stack holds VecNormalize(norm_reward=True): it rescales the combined "
                "reward r_e + rho * r_i that DualValuePPO does not train on, while the two "
                "critics read the unscaled streams from infos; use VecNormalize(venv, "
                "norm_reward=False) (observation normalization is fine)"
            )
        layer = getattr(layer, "venv", None)


class DualValuePPO(PPO):
    """PPO with dual critics V_e / V_i and the advantage ``(1 - rho) A_e + rho A_i``.

    Args:
        policy: :class:`~evovla_sb3.policies.EvoVLAPolicy` (or ``"EvoVLAPolicy"``), or any
            ActorCriticPolicy with the methods in :data:`~evovla_sb3.policies.DUAL_METHODS`.
        env: the VecEnv (or gymnasium env), typically wrapped in ``VecEvoVLAReward``.
        rho: intrinsic advantage weight in [0, 1] (paper Table 7: 0.6); 0 is plain PPO's
            advantage.
        vf_coef_intrinsic: weight of V_i's value loss, >= 0 (default: ``vf_coef``).
        learning_rate, n_steps, batch_size, n_epochs, gamma, gae_lambda, clip_range, ent_coef,
            vf_coef, max_grad_norm, normalize_advantage: as SB3 PPO; the defaults are
            :class:`~evovla_sb3.algos.settings.PPOSettings`' (a config's ``[ppo]`` table: lr
            1e-4, 128 steps, batch 256, 4 epochs, gamma 0.995, lambda 0.95, clip 0.2, entropy
            0.01, max grad norm 0.5), which document each range and why.
        anchor_coef: weight of the clone anchor loss (module doc), finite >= 0 (0: SB3's loss;
            default 1); it acts only once :meth:`set_anchor` has frozen the policy to anchor to.
        critic_warmup_steps: environment steps (all envs) during which only the critics learn,
            int >= 0 (0: from the first update, SB3's behaviour).
        trainable: ``"all"`` (SB3's behaviour) or ``"heads"``: which policy parameters the
            updates move (:data:`TRAINABLE`).
        **kwargs: every other SB3 PPO argument (``seed``, ``device``, ``policy_kwargs``, ...).
            Everything after ``env`` is keyword-only (``rho`` sits where PPO has the learning
            rate, so positional calls would silently mean something else).
            ``rollout_buffer_class``, if given, must be a dual buffer.
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {
        **PPO.policy_aliases,
        "EvoVLAPolicy": EvoVLAPolicy,
    }

    def __init__(
        self,
        policy: str | type[BasePolicy],
        env,
        *,
        rho: float = _DEFAULTS.rho,
        vf_coef_intrinsic: float | None = None,
        learning_rate: float | Schedule = _DEFAULTS.learning_rate,
        n_steps: int = _DEFAULTS.n_steps,
        batch_size: int = _DEFAULTS.batch_size,
        n_epochs: int = _DEFAULTS.n_epochs,
        gamma: float = _DEFAULTS.gamma,
        gae_lambda: float = _DEFAULTS.gae_lambda,
        clip_range: float | Schedule = _DEFAULTS.clip_range,
        ent_coef: float = _DEFAULTS.ent_coef,
        vf_coef: float = _DEFAULTS.vf_coef,
        max_grad_norm: float = _DEFAULTS.max_grad_norm,
        anchor_coef: float = _DEFAULTS.anchor_coef,
        critic_warmup_steps: int = _DEFAULTS.critic_warmup_steps,
        trainable: str = _DEFAULTS.trainable,
        normalize_advantage: bool = _DEFAULTS.normalize_advantage,
        **kwargs: Any,
    ) -> None:
        # DualValuePPO's own settings, checked by their one definition (PPOSettings)
        own = PPOSettings(
            rho=rho,
            anchor_coef=anchor_coef,
            critic_warmup_steps=critic_warmup_steps,
            trainable=trainable,
        )
        self.anchor_coef = own.anchor_coef
        self.critic_warmup_steps = own.critic_warmup_steps
        self.trainable = own.trainable
        self.anchor_policy = None
        coef = vf_coef if vf_coef_intrinsic is None else vf_coef_intrinsic
        if not isinstance(coef, numbers.Real) or not 0 <= coef < math.inf:
            raise InvalidConfigError(f"vf_coef_intrinsic={coef!r}: must be finite >= 0")
        self.rho = own.rho
        self.vf_coef_intrinsic = float(coef)
        super().__init__(
            policy,
            env,
            learning_rate=learning_rate,
            n_steps=n_steps,
            batch_size=batch_size,
            n_epochs=n_epochs,
            gamma=gamma,
            gae_lambda=gae_lambda,
            clip_range=clip_range,
            ent_coef=ent_coef,
            vf_coef=vf_coef,
            max_grad_norm=max_grad_norm,
            normalize_advantage=normalize_advantage,
            **kwargs,
        )

    # ------------------------------------------------------------------ setup
    def _setup_model(self) -> None:
        missing = [m for m in DUAL_METHODS if not callable(getattr(self.policy_class, m, None))]
        if missing:
            raise NotDualPolicyError(
                f"policy {self.policy_class.__name__} lacks {missing}: DualValuePPO trains two "
                "critics; use evovla_sb3.policies.EvoVLAPolicy (or add those methods), or plain "
                "SB3 PPO for a single critic"
            )
        check_no_reward_normalization(self.env)
        if self.rollout_buffer_class is None:
            dict_obs = isinstance(self.observation_space, spaces.Dict)
            self.rollout_buffer_class = DictDualRolloutBuffer if dict_obs else DualRolloutBuffer
        elif not issubclass(self.rollout_buffer_class, DualRolloutBuffer | DictDualRolloutBuffer):
            raise InvalidConfigError(
                f"rollout_buffer_class={self.rollout_buffer_class.__name__} does not keep the "
                "intrinsic stream: leave it None, or subclass evovla_sb3.algos.DualRolloutBuffer "
                "/ DictDualRolloutBuffer"
            )
        super()._setup_model()

    def _excluded_save_params(self) -> list[str]:
        # the anchor is a second policy: bundles store its weights apart (tensors only)
        return [*super()._excluded_save_params(), "anchor_policy"]

    def set_anchor(self, state_dict: dict | None = None) -> None:
        """Freeze a copy of the policy (or of ``state_dict``, e.g. a resumed run's saved anchor)
        as the clone anchor of the ``anchor_coef`` loss; a no-op when ``anchor_coef`` is 0."""
        if self.anchor_coef == 0:
            return
        if not callable(getattr(self.policy, "predict_action_chunk", None)):
            raise NotDualPolicyError(
                f"anchor_coef={self.anchor_coef}: the anchor holds the action chunk, which "
                f"{type(self.policy).__name__} lacks (predict_action_chunk); use EvoVLAPolicy "
                "or anchor_coef=0"
            )
        anchor = copy.deepcopy(self.policy)
        if state_dict is not None:
            anchor.load_state_dict(state_dict)
        anchor.set_training_mode(False)
        for param in anchor.parameters():
            param.requires_grad_(False)
        self.anchor_policy = anchor

    def _trainable_parameters(self, scope: str) -> list[th.nn.Parameter]:
        """The policy parameters an update in ``scope`` moves ("all", "heads" or "critic")."""
        policy = self.policy
        if scope == "all":
            return list(policy.parameters())
        modules = [policy.mlp_extractor.value_net, policy.value_net, policy.value_net_intrinsic]
        if not policy.share_features_extractor:  # the critic's own encoder is the critic's
            modules.append(policy.vf_features_extractor)
        if scope == "heads":
            modules += [policy.mlp_extractor.policy_net, policy.action_net]
            modules += list(getattr(policy, "chunk_heads", []))
        params = [p for m in modules for p in m.parameters()]
        if scope == "heads" and isinstance(getattr(policy, "log_std", None), th.nn.Parameter):
            params.append(policy.log_std)
        return params

    def set_env(self, env, force_reset: bool = True) -> None:
        check_no_reward_normalization(env)  # before SB3 replaces self.env with it
        super().set_env(env, force_reset)

    # ------------------------------------------------------------------ rollouts
    def collect_rollouts(
        self,
        env: VecEnv,
        callback: BaseCallback,
        rollout_buffer: RolloutBuffer | DictRolloutBuffer,
        n_rollout_steps: int,
    ) -> bool:
        """SB3's ``collect_rollouts`` with both streams: r_e, r_i, V_e, V_i into the buffer."""
        assert self._last_obs is not None, "No previous observation was provided"
        self.policy.set_training_mode(False)
        n_steps = 0
        rollout_buffer.reset()
        if self.use_sde:
            self.policy.reset_noise(env.num_envs)
        callback.on_rollout_start()
        # the temporal ensemble's chunk rows come from this loop's forward pass (no second one)
        executor = ensemble_of(env, self.policy)
        term_sums: dict[str, float] = {}
        term_counts: dict[str, int] = {}

        while n_steps < n_rollout_steps:
            if self.use_sde and self.sde_sample_freq > 0 and n_steps % self.sde_sample_freq == 0:
                self.policy.reset_noise(env.num_envs)
            with th.no_grad():
                obs_tensor = obs_as_tensor(self._last_obs, self.device)
                actions, values, values_i, log_probs, *chunk = self.policy.forward_dual(
                    obs_tensor, chunk=executor is not None
                )
            if executor is not None:
                executor.provide_chunk(chunk[0].cpu().numpy())
            actions = actions.cpu().numpy()
            clipped_actions = actions
            if isinstance(self.action_space, spaces.Box):
                if self.policy.squash_output:
                    clipped_actions = self.policy.unscale_action(clipped_actions)
                else:
                    clipped_actions = np.clip(
                        actions, self.action_space.low, self.action_space.high
                    )

            new_obs, rewards, dones, infos = env.step(clipped_actions)
            self.num_timesteps += env.num_envs
            callback.update_locals(locals())
            if not callback.on_step():
                return False
            self._update_info_buffer(infos, dones)
            n_steps += 1
            if isinstance(self.action_space, spaces.Discrete):
                actions = actions.reshape(-1, 1)

            rewards_e, rewards_i = self._split_rewards(rewards, infos, term_sums, term_counts)
            # timeouts bootstrap each stream from its own critic (SB3 GitHub issue #633)
            for idx, done in enumerate(dones):
                if (
                    done
                    and infos[idx].get("terminal_observation") is not None
                    and infos[idx].get("TimeLimit.truncated", False)
                ):
                    terminal_obs = self.policy.obs_to_tensor(infos[idx]["terminal_observation"])[0]
                    with th.no_grad():
                        terminal_e, terminal_i = self.policy.predict_values_dual(terminal_obs)
                    rewards_e[idx] += self.gamma * terminal_e[0]
                    rewards_i[idx] += self.gamma * terminal_i[0]

            rollout_buffer.add(
                self._last_obs,
                actions,
                rewards_e,
                self._last_episode_starts,
                values,
                log_probs,
                reward_intrinsic=rewards_i,
                value_intrinsic=values_i,
            )
            self._last_obs = new_obs
            self._last_episode_starts = dones

        with th.no_grad():
            values, values_i = self.policy.predict_values_dual(obs_as_tensor(new_obs, self.device))
        if self.anchor_policy is not None:
            self._anchor_rollout(rollout_buffer)
        rollout_buffer.compute_returns_and_advantage(
            last_values=values, dones=dones, last_values_intrinsic=values_i, rho=self.rho
        )
        for key, total in term_sums.items():
            self.logger.record(f"rollout/{key}", total / max(term_counts[key], 1))
        callback.update_locals(locals())
        callback.on_rollout_end()
        return True

    def _anchor_rollout(self, buffer) -> None:
        """The clone anchor's chunk at every observation of the rollout, in minibatches once
        the rollout is collected: the anchor only enters the update, and one forward per env
        step (n_envs frames each) cost ~10x the time per frame of a minibatch forward."""
        n = buffer.buffer_size * buffer.n_envs
        flat = {
            key: value.reshape(n, *value.shape[2:]) for key, value in buffer.observations.items()
        }
        rows = []
        with th.no_grad():
            for lo in range(0, n, self.batch_size):
                batch = {
                    key: buffer.to_torch(value[lo : lo + self.batch_size])
                    for key, value in flat.items()
                }
                chunk = self.anchor_policy.predict_action_chunk(batch)
                rows.append(chunk.reshape(chunk.shape[0], -1).cpu().numpy())
        buffer.anchor = np.concatenate(rows).reshape(buffer.buffer_size, buffer.n_envs, -1)

    @staticmethod
    def _split_rewards(rewards, infos, term_sums: dict, term_counts: dict):
        """``(r_e, r_i)`` float32 arrays from infos (env reward / 0 where absent); accumulates
        the per-step sums of r_e, r_i and every other reward term present for logging."""
        rewards_e = np.array(rewards, dtype=np.float32)
        rewards_i = np.zeros_like(rewards_e)
        for idx, info in enumerate(infos):
            if "reward_extrinsic" in info:
                rewards_e[idx] = info["reward_extrinsic"]
            if "reward_intrinsic" in info:
                rewards_i[idx] = info["reward_intrinsic"]
            for key in TERM_KEYS[1:-1]:
                if key in info:
                    term_sums[key] = term_sums.get(key, 0.0) + float(info[key])
                    term_counts[key] = term_counts.get(key, 0) + 1
        for key, stream in (("reward_extrinsic", rewards_e), ("reward_intrinsic", rewards_i)):
            term_sums[key] = term_sums.get(key, 0.0) + float(stream.sum())
            term_counts[key] = term_counts.get(key, 0) + len(stream)
        return rewards_e, rewards_i

    # ------------------------------------------------------------------ training
    def train(self) -> None:
        """PPO's update with both value losses (SB3's ``train`` otherwise line for line), the
        clone anchor, and only the ``trainable`` parameters moving (only the critics' during
        the critic warm-up)."""
        warming = self.num_timesteps <= self.critic_warmup_steps
        scope = "critic" if warming else self.trainable
        moving = {id(p) for p in self._trainable_parameters(scope)}
        frozen = [p for p in self.policy.parameters() if id(p) not in moving and p.requires_grad]
        for param in frozen:
            param.requires_grad_(False)
        try:
            self._train(warming)
        finally:
            for param in frozen:
                param.requires_grad_(True)

    def _train(self, warming: bool) -> None:
        self.policy.set_training_mode(True)
        self._update_learning_rate(self.policy.optimizer)
        clip_range = self.clip_range(self._current_progress_remaining)
        clip_range_vf = None
        if self.clip_range_vf is not None:
            clip_range_vf = self.clip_range_vf(self._current_progress_remaining)
        entropy_losses, pg_losses, clip_fractions = [], [], []
        value_losses, value_losses_i, anchor_losses = [], [], []
        anchored = self.anchor_policy is not None and self.anchor_coef > 0
        if anchored:
            anchor_std = th.exp(self.anchor_policy.log_std.detach())
        approx_kl_divs = []
        continue_training = True
        for epoch in range(self.n_epochs):
            approx_kl_divs = []
            for rollout_data in self.rollout_buffer.get(self.batch_size):
                actions = rollout_data.actions
                if isinstance(self.action_space, spaces.Discrete):
                    actions = rollout_data.actions.long().flatten()
                evaluated = self.policy.evaluate_actions_dual(
                    rollout_data.observations, actions, **({"chunk": True} if anchored else {})
                )
                values, values_i, log_prob, entropy = evaluated[:4]
                values, values_i = values.flatten(), values_i.flatten()
                # the combined advantage, normalized per minibatch after combining
                advantages = rollout_data.advantages
                if self.normalize_advantage and len(advantages) > 1:
                    advantages = (advantages - advantages.mean()) / (advantages.std() + 1e-8)
                ratio = th.exp(log_prob - rollout_data.old_log_prob)
                policy_loss_1 = advantages * ratio
                policy_loss_2 = advantages * th.clamp(ratio, 1 - clip_range, 1 + clip_range)
                policy_loss = -th.min(policy_loss_1, policy_loss_2).mean()
                pg_losses.append(policy_loss.item())
                clip_fractions.append(th.mean((th.abs(ratio - 1) > clip_range).float()).item())

                if clip_range_vf is not None:
                    values = rollout_data.old_values + th.clamp(
                        values - rollout_data.old_values, -clip_range_vf, clip_range_vf
                    )
                    values_i = rollout_data.old_values_intrinsic + th.clamp(
                        values_i - rollout_data.old_values_intrinsic, -clip_range_vf, clip_range_vf
                    )
                value_loss = F.mse_loss(rollout_data.returns, values)
                value_loss_i = F.mse_loss(rollout_data.returns_intrinsic, values_i)
                value_losses.append(value_loss.item())
                value_losses_i.append(value_loss_i.item())
                entropy_loss = -th.mean(-log_prob) if entropy is None else -th.mean(entropy)
                entropy_losses.append(entropy_loss.item())
                loss = self.vf_coef * value_loss + self.vf_coef_intrinsic * value_loss_i
                if not warming:
                    loss = loss + policy_loss + self.ent_coef * entropy_loss
                if anchored and not warming:
                    chunk = evaluated[4]
                    target = rollout_data.anchor.reshape(chunk.shape)
                    anchor_loss = 0.5 * (((chunk - target) / anchor_std) ** 2).sum(-1).mean()
                    anchor_losses.append(anchor_loss.item())
                    loss = loss + self.anchor_coef * anchor_loss

                with th.no_grad():
                    log_ratio = log_prob - rollout_data.old_log_prob
                    approx_kl_div = th.mean((th.exp(log_ratio) - 1) - log_ratio).cpu().numpy()
                    approx_kl_divs.append(approx_kl_div)
                if self.target_kl is not None and approx_kl_div > 1.5 * self.target_kl:
                    continue_training = False
                    if self.verbose >= 1:
                        print(f"Early stopping at step {epoch} due to reaching max kl")
                    break

                self.policy.optimizer.zero_grad()
                loss.backward()
                th.nn.utils.clip_grad_norm_(
                    [p for p in self.policy.parameters() if p.requires_grad], self.max_grad_norm
                )
                self.policy.optimizer.step()
            self._n_updates += 1
            if not continue_training:
                break

        buffer = self.rollout_buffer
        record = self.logger.record
        record("train/entropy_loss", np.mean(entropy_losses))
        record("train/policy_gradient_loss", np.mean(pg_losses))
        record("train/value_loss", np.mean(value_losses))  # V_e, under SB3's name
        record("train/value_loss_intrinsic", np.mean(value_losses_i))
        record("train/approx_kl", np.mean(approx_kl_divs))
        record("train/clip_fraction", np.mean(clip_fractions))
        record("train/loss", loss.item())
        record(
            "train/explained_variance",
            explained_variance(buffer.values.flatten(), buffer.returns.flatten()),
        )
        record(
            "train/explained_variance_intrinsic",
            explained_variance(
                buffer.values_intrinsic.flatten(), buffer.returns_intrinsic.flatten()
            ),
        )
        record("train/rho", self.rho)
        record("train/critic_warmup", float(warming))
        if anchor_losses:
            record("train/anchor_loss", np.mean(anchor_losses))
        if hasattr(self.policy, "log_std"):
            record("train/std", th.exp(self.policy.log_std).mean().item())
        record("train/n_updates", self._n_updates, exclude="tensorboard")
        record("train/clip_range", clip_range)
        if clip_range_vf is not None:
            record("train/clip_range_vf", clip_range_vf)
