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
reward, the advantages and returns are SB3 PPO's exactly, and with ``vf_coef_intrinsic = 0`` and
no fine-tuning lever (anchor, warm-up, ``trainable="heads"``) so is the update.

What is SB3's, what is ours (SB3 2.9.x, pinned ``>=2.9,<2.10``; tests/test_dual_ppo.py checks
each point: the ``test_sb3_*`` tests and the bit-for-bit ones):

* rollouts: SB3's ``collect_rollouts`` runs as is; three seams take the second stream out of
  it (:mod:`evovla_sb3.algos.rollout_hooks`): the policy's extra outputs, the
  :class:`~evovla_sb3.algos.rollout_hooks.DualStreams` callback (put first by
  ``_init_callback``) and the dual buffer (``rollout_buffer_class``). Copied: SB3's timeout
  test (8 lines, in ``DualStreams._on_step``), as SB3 bootstraps only its own reward array
  and V_i needs the same steps.
* the update: SB3's ``PPO.train`` is one method with no seam between ``evaluate_actions`` and
  ``loss.backward()``, where our loss differs (V_i's value loss, the anchor, the warm-up
  without the policy's terms). So its lines are copied, in SB3's order and as SB3 writes them:
  ``_update`` holds the loop (41 lines: the learning-rate and clip-range schedules, epochs of
  minibatches, the approx-KL early stop, zero_grad / backward / clip / step, SB3's log keys),
  ``_loss`` the minibatch terms (17: discrete actions, advantage normalization, the clipped
  surrogate, entropy, clip fraction, SB3's loss sum) and ``_value_loss`` the value clipping and
  MSE (4), once for both critics. ``train`` around them (which parameters move) is ours.

Example::

    model = DualValuePPO(EvoVLAPolicy, venv, rho=0.6, n_steps=256, policy_kwargs=dict(
        backbone="cnn", chunk_size=8))
    model.learn(100_000)
"""

from __future__ import annotations

import copy
import math
import numbers
from collections import defaultdict
from typing import Any, ClassVar

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback, ConvertCallback
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import MaybeCallback, Schedule
from stable_baselines3.common.utils import explained_variance
from stable_baselines3.common.vec_env import VecEnv, VecNormalize
from torch.nn import functional as F

from evovla_sb3.algos.buffers import DictDualRolloutBuffer, DualRolloutBuffer
from evovla_sb3.algos.rollout_hooks import DualStreams
from evovla_sb3.algos.settings import TRAINABLE, PPOSettings
from evovla_sb3.errors import EvoVLAError, InvalidConfigError
from evovla_sb3.policies import DUAL_METHODS, EvoVLAPolicy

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
        self.policy.keep_extra_outputs()  # V_i of SB3's own forward / predict_values calls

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
    def _init_callback(self, callback: MaybeCallback, progress_bar: bool = False) -> BaseCallback:
        # SB3's collect_rollouts runs unchanged; DualStreams, first, takes the second stream out
        # of it at each step (rollout_hooks). SB3 converts the rest as it always does.
        callbacks = callback if isinstance(callback, list) else [callback]
        callbacks = [c if isinstance(c, BaseCallback) else ConvertCallback(c) for c in callbacks]
        return super()._init_callback([DualStreams(), *callbacks], progress_bar)

    def fill_anchor(self, buffer) -> None:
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

    # ------------------------------------------------------------------ training
    def train(self) -> None:
        """One PPO update: SB3's loop (:meth:`_update`) on our loss (:meth:`_loss`), with only
        the ``trainable`` parameters moving (only the critics' during the critic warm-up)."""
        warming = self.num_timesteps <= self.critic_warmup_steps
        scope = "critic" if warming else self.trainable
        moving = {id(p) for p in self._trainable_parameters(scope)}
        frozen = [p for p in self.policy.parameters() if id(p) not in moving and p.requires_grad]
        for param in frozen:
            param.requires_grad_(False)
        try:
            self._update(warming)
        finally:
            for param in frozen:
                param.requires_grad_(True)

    def _update(self, warming: bool) -> None:
        # SB3 PPO.train's loop, copied (module doc: SB3 has no seam for the loss); only the
        # call to self._loss and the logging of our own terms are not SB3's lines
        self.policy.set_training_mode(True)
        self._update_learning_rate(self.policy.optimizer)
        clip_range = self.clip_range(self._current_progress_remaining)
        clip_range_vf = None
        if self.clip_range_vf is not None:
            clip_range_vf = self.clip_range_vf(self._current_progress_remaining)
        logs: dict[str, list[float]] = defaultdict(list)
        continue_training = True
        for epoch in range(self.n_epochs):
            approx_kl_divs = []
            for rollout_data in self.rollout_buffer.get(self.batch_size):
                loss, log_prob = self._loss(rollout_data, clip_range, clip_range_vf, warming, logs)
                with th.no_grad():
                    log_ratio = log_prob - rollout_data.old_log_prob
                    approx_kl_div = th.mean((th.exp(log_ratio) - 1) - log_ratio).cpu().numpy()
                    approx_kl_divs.append(approx_kl_div)
                if self.target_kl is not None and approx_kl_div > 1.5 * self.target_kl:
                    continue_training = False
                    if self.verbose >= 1:
                        print(f"Early stopping at step {epoch} due to reaching max kl: "
                              f"{approx_kl_div:.2f}")  # fmt: skip
                    break
                self.policy.optimizer.zero_grad()
                loss.backward()
                # frozen parameters have no gradient (zero_grad sets them to None): clipping all
                # of them is clipping the moving ones, as SB3 does
                th.nn.utils.clip_grad_norm_(self.policy.parameters(), self.max_grad_norm)
                self.policy.optimizer.step()
            self._n_updates += 1
            if not continue_training:
                break

        buffer, record = self.rollout_buffer, self.logger.record
        for key, values in logs.items():  # SB3's loss keys (V_e's as value_loss), then ours
            record(f"train/{key}", np.mean(values))
        record("train/approx_kl", np.mean(approx_kl_divs))
        record("train/loss", loss.item())
        for critic in ("", "_intrinsic"):  # V_e's under SB3's name, then V_i's
            values = getattr(buffer, "values" + critic).flatten()
            returns = getattr(buffer, "returns" + critic).flatten()
            record("train/explained_variance" + critic, explained_variance(values, returns))
        record("train/rho", self.rho)
        record("train/critic_warmup", float(warming))
        if hasattr(self.policy, "log_std"):
            record("train/std", th.exp(self.policy.log_std).mean().item())
        record("train/n_updates", self._n_updates, exclude="tensorboard")
        record("train/clip_range", clip_range)
        if clip_range_vf is not None:
            record("train/clip_range_vf", clip_range_vf)

    def _loss(self, data, clip_range: float, clip_range_vf: float | None, warming: bool, logs):
        """One minibatch's loss and log-probabilities: SB3's clipped surrogate - entropy + V_e's
        value loss on the combined advantage, plus V_i's value loss and the clone anchor; during
        the critic warm-up the value losses only. Appends each term to ``logs``."""
        actions = data.actions
        if isinstance(self.action_space, spaces.Discrete):
            actions = data.actions.long().flatten()
        anchored = self.anchor_policy is not None and self.anchor_coef > 0 and not warming
        values, values_i, log_prob, entropy, *chunk = self.policy.evaluate_actions_dual(
            data.observations, actions, **({"chunk": True} if anchored else {})
        )
        # the combined advantage, normalized per minibatch after combining (SB3's lines)
        advantages = data.advantages
        if self.normalize_advantage and len(advantages) > 1:
            advantages = (advantages - advantages.mean()) / (advantages.std() + 1e-8)
        ratio = th.exp(log_prob - data.old_log_prob)
        policy_loss_1 = advantages * ratio
        policy_loss_2 = advantages * th.clamp(ratio, 1 - clip_range, 1 + clip_range)
        policy_loss = -th.min(policy_loss_1, policy_loss_2).mean()
        value_loss = _value_loss(values, data.old_values, data.returns, clip_range_vf)
        value_loss_i = _value_loss(
            values_i, data.old_values_intrinsic, data.returns_intrinsic, clip_range_vf
        )
        entropy_loss = -th.mean(-log_prob) if entropy is None else -th.mean(entropy)
        logs["entropy_loss"].append(entropy_loss.item())
        logs["policy_gradient_loss"].append(policy_loss.item())
        logs["value_loss"].append(value_loss.item())  # V_e, under SB3's name
        logs["value_loss_intrinsic"].append(value_loss_i.item())
        logs["clip_fraction"].append(th.mean((th.abs(ratio - 1) > clip_range).float()).item())

        # SB3's sum in SB3's order, then ours, each only when it weighs something: so rho = 0,
        # vf_coef_intrinsic = 0 is SB3's update bit for bit (a zero-weighted V_i loss would
        # still give V_i's head zero gradients, which shift the clipped norm's last bits)
        loss = self.vf_coef * value_loss
        if not warming:  # the critic warm-up drops the policy's terms
            loss = policy_loss + self.ent_coef * entropy_loss + loss
        if self.vf_coef_intrinsic > 0:
            loss = loss + self.vf_coef_intrinsic * value_loss_i
        if anchored:
            anchor_loss = self._anchor_loss(chunk[0], data.anchor)
            logs["anchor_loss"].append(anchor_loss.item())
            loss = loss + self.anchor_coef * anchor_loss
        return loss, log_prob

    def _anchor_loss(self, chunk: th.Tensor, anchor: th.Tensor) -> th.Tensor:
        """The clone anchor (module doc): the chunk's squared distance from the anchor's, in
        the anchor's stds, summed over action dims and averaged over rows and samples."""
        anchor_std = th.exp(self.anchor_policy.log_std.detach())
        return 0.5 * (((chunk - anchor.reshape(chunk.shape)) / anchor_std) ** 2).sum(-1).mean()


def _value_loss(values: th.Tensor, old: th.Tensor, returns: th.Tensor, clip: float | None):
    """SB3's value loss for one critic: MSE to its TD(lambda) return, the change since the
    rollout clipped to ``clip`` when SB3's ``clip_range_vf`` is set."""
    values = values.flatten()
    if clip is not None:
        values = old + th.clamp(values - old, -clip, clip)
    return F.mse_loss(returns, values)
