"""EvoVLAPolicy: SB3 actor-critic with an action-chunk actor and two critics, V_e and V_i.

DESIGN section 6. The features come from :class:`~evovla_sb3.policies.extractor.EvoVLAExtractor`
(per-view image encoders, FiLM on the instruction, proprio, stage, memory, fused trunk); SB3's
``mlp_extractor`` then gives the actor and critic latents. On top of them:

* an actor with ``chunk_size`` parallel linear heads, one per future step of the action chunk.
  Head 0 is SB3's ``action_net``, the mean of the Gaussian PPO samples from (receding horizon:
  only the first action is executed); :meth:`predict_action_chunk` returns all of them for BC;
* two value heads on the critic latent: ``value_net`` is V_e (extrinsic return), so
  ``forward``, ``evaluate_actions`` and ``predict_values`` keep SB3's shapes and semantics and
  the policy trains under plain SB3 PPO; ``value_net_intrinsic`` is V_i. The ``*_dual`` methods
  return both, for :class:`~evovla_sb3.algos.DualValuePPO`;
* extra outputs for SB3's own rollout loop, which passes on only V_e: after
  :meth:`~EvoVLAPolicy.keep_extra_outputs`, ``forward`` and ``predict_values`` keep the V_i of
  their last call in ``last_values_intrinsic``, and ``forward`` its action chunk for the temporal
  ensemble (:meth:`~EvoVLAPolicy.take_last_chunk`). Off by default: under plain PPO both are
  SB3's methods.

Example::

    from stable_baselines3 import PPO
    model = PPO(EvoVLAPolicy, env, policy_kwargs=dict(backbone="cnn", chunk_size=8,
                                                      features_dim=256))
"""

from __future__ import annotations

from functools import partial
from typing import Any

import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import BaseModel, MultiInputActorCriticPolicy
from stable_baselines3.common.preprocessing import get_action_dim
from stable_baselines3.common.type_aliases import PyTorchObs, Schedule
from torch import nn

from evovla_sb3.errors import InvalidConfigError
from evovla_sb3.policies.extractor import EvoVLAExtractor, check_privileged

__all__ = ["DUAL_METHODS", "EvoVLAPolicy"]

#: what :class:`~evovla_sb3.algos.DualValuePPO` needs of a policy beyond SB3's ActorCriticPolicy
DUAL_METHODS = (
    "forward_dual",
    "predict_values_dual",
    "evaluate_actions_dual",
    "keep_extra_outputs",
)

# constructor arguments of the policy that configure the EvoVLAExtractor
_EXTRACTOR_ARGS = ("backbone", "features_dim", "allow_privileged", "memory_pooling", "film")


class EvoVLAPolicy(MultiInputActorCriticPolicy):
    """Actor-critic policy over Dict observations with an action chunk and dual critics.

    Args:
        observation_space: a ``spaces.Dict`` (image, wrist_image, proprio, and the shaping keys
            stage, instruction, memory, memory_mask when present).
        action_space: a ``spaces.Box`` (the 7-D end-effector delta + gripper action).
        lr_schedule: SB3 learning-rate schedule (the algorithm passes it).
        net_arch: SB3's actor/critic MLPs after the trunk (default ``dict(pi=[256], vf=[256])``).
        chunk_size: number C of future actions predicted in parallel, int >= 1 (paper: 8).
        backbone: image backbone name, see :data:`~evovla_sb3.policies.BACKBONES` (``cnn``
            default for 64x64 on CPUs, ``nature_cnn``, ``resnet18``).
        features_dim: width of the fused trunk, int >= 1 (default 256).
        allow_privileged: accept the privileged ``state`` key (for state-based baselines);
            False by default, which refuses it with a
            :class:`~evovla_sb3.policies.PrivilegedObservationError`.
        memory_pooling: ``"attention"`` (default) or ``"mean"`` pooling of the memory tokens.
        film: FiLM-condition the image features on the instruction embedding (default True).
        features_extractor_class: defaults to :class:`EvoVLAExtractor`; the five arguments above
            configure it (pass them as policy kwargs, not inside ``features_extractor_kwargs``).
            Another class gets only ``features_extractor_kwargs``.
        **kwargs: the rest of SB3's ``ActorCriticPolicy`` arguments (``activation_fn``,
            ``ortho_init``, ``log_std_init``, ``share_features_extractor``, ...).
    """

    def __init__(
        self,
        observation_space: spaces.Dict,
        action_space: spaces.Space,
        lr_schedule: Schedule,
        net_arch: list[int] | dict[str, list[int]] | None = None,
        chunk_size: int = 8,
        backbone: str = "cnn",
        features_dim: int = 256,
        allow_privileged: bool = False,
        memory_pooling: str = "attention",
        film: bool = True,
        features_extractor_class: type = EvoVLAExtractor,
        features_extractor_kwargs: dict[str, Any] | None = None,
        **kwargs,
    ) -> None:
        if isinstance(chunk_size, bool) or not isinstance(chunk_size, int) or chunk_size < 1:
            raise InvalidConfigError(f"chunk_size={chunk_size!r}: must be an int >= 1 (paper: 8)")
        if not isinstance(action_space, spaces.Box):
            raise InvalidConfigError(
                f"EvoVLAPolicy predicts continuous action chunks and needs a Box action space, "
                f"got {action_space}"
            )
        if kwargs.get("normalize_images", True) is False:
            raise InvalidConfigError(
                "EvoVLAPolicy divides uint8 images by 255 itself (SB3 preprocessing): pass uint8 "
                "images and leave normalize_images=True"
            )
        check_privileged(observation_space, allow_privileged)
        extractor_kwargs = dict(features_extractor_kwargs or {})
        self.chunk_size = chunk_size
        self.backbone = backbone
        self.allow_privileged = allow_privileged
        self.memory_pooling = memory_pooling
        self.film = film
        if isinstance(features_extractor_class, type) and issubclass(
            features_extractor_class, EvoVLAExtractor
        ):
            clash = sorted(set(extractor_kwargs) & set(_EXTRACTOR_ARGS))
            if clash:
                raise InvalidConfigError(
                    f"features_extractor_kwargs has {clash}: pass them as policy kwargs, e.g. "
                    f"policy_kwargs=dict({clash[0]}=...), not inside features_extractor_kwargs"
                )
            extractor_kwargs.update(
                backbone=backbone,
                features_dim=features_dim,
                allow_privileged=allow_privileged,
                memory_pooling=memory_pooling,
                film=film,
            )
        if net_arch is None:
            net_arch = dict(pi=[256], vf=[256])
        super().__init__(
            observation_space,
            action_space,
            lr_schedule,
            net_arch=net_arch,
            features_extractor_class=features_extractor_class,
            features_extractor_kwargs=extractor_kwargs,
            **kwargs,
        )

    # ------------------------------------------------------------------ construction
    def _build_mlp_extractor(self) -> None:
        # SB3's _build creates the optimizer right after its own heads: the extra heads are made
        # here, before that, so the optimizer owns them
        super()._build_mlp_extractor()
        action_dim = get_action_dim(self.action_space)
        latent_pi = self.mlp_extractor.latent_dim_pi
        self.chunk_heads = nn.ModuleList(
            nn.Linear(latent_pi, action_dim) for _ in range(self.chunk_size - 1)
        )
        self.value_net_intrinsic = nn.Linear(self.mlp_extractor.latent_dim_vf, 1)

    def _build(self, lr_schedule: Schedule) -> None:
        super()._build(lr_schedule)
        # the same gains SB3 gives action_net (0.01) and value_net (1); in place, so the
        # optimizer's parameters are the ones initialized
        if self.ortho_init:
            for head in self.chunk_heads:
                head.apply(partial(self.init_weights, gain=0.01))
            self.value_net_intrinsic.apply(partial(self.init_weights, gain=1))
        for extractor in {self.pi_features_extractor, self.vf_features_extractor}:
            if isinstance(extractor, EvoVLAExtractor):
                extractor.reset_film()  # FiLM starts as the identity

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(
            chunk_size=self.chunk_size,
            backbone=self.backbone,
            features_dim=self.features_dim,
            allow_privileged=self.allow_privileged,
            memory_pooling=self.memory_pooling,
            film=self.film,
        )
        # they travel as policy arguments; the constructor merges them in again on load
        kwargs = dict(data.get("features_extractor_kwargs") or {})
        if isinstance(self.features_extractor_class, type) and issubclass(
            self.features_extractor_class, EvoVLAExtractor
        ):
            for key in _EXTRACTOR_ARGS:
                kwargs.pop(key, None)
        data["features_extractor_kwargs"] = kwargs
        return data

    # ------------------------------------------------------------------ latents
    def _latents(self, obs: PyTorchObs) -> tuple[th.Tensor, th.Tensor]:
        """Actor and critic latents, exactly as SB3's ``forward`` computes them."""
        features = self.extract_features(obs)
        if self.share_features_extractor:
            return self.mlp_extractor(features)
        pi_features, vf_features = features
        return (
            self.mlp_extractor.forward_actor(pi_features),
            self.mlp_extractor.forward_critic(vf_features),
        )

    # ------------------------------------------------------------------ dual critics
    def forward_dual(self, obs: PyTorchObs, deterministic: bool = False, chunk: bool = False):
        """``(actions, v_e, v_i, log_prob)``: SB3's ``forward`` plus V_i, in one pass.

        The actions, V_e and log-probabilities are those ``forward`` gives for the same weights
        and random state (same operations, same order). With ``chunk=True`` the action chunk's
        means of the same pass come fifth (as :meth:`predict_action_chunk` gives them), for
        the temporal ensemble PPO acts through.
        """
        latent_pi, latent_vf = self._latents(obs)
        values = self.value_net(latent_vf)
        distribution = self._get_action_dist_from_latent(latent_pi)
        actions = distribution.get_actions(deterministic=deterministic)
        log_prob = distribution.log_prob(actions)
        actions = actions.reshape((-1, *self.action_space.shape))
        out = (actions, values, self.value_net_intrinsic(latent_vf), log_prob)
        return (*out, self._chunk_from_latent(latent_pi)) if chunk else out

    def predict_values_dual(self, obs: PyTorchObs) -> tuple[th.Tensor, th.Tensor]:
        """``(v_e, v_i)``, each ``(n, 1)``; ``v_e`` equals :meth:`predict_values`."""
        features = BaseModel.extract_features(self, obs, self.vf_features_extractor)
        latent_vf = self.mlp_extractor.forward_critic(features)
        return self.value_net(latent_vf), self.value_net_intrinsic(latent_vf)

    def evaluate_actions_dual(self, obs: PyTorchObs, actions: th.Tensor, chunk: bool = False):
        """``(v_e, v_i, log_prob, entropy)``: SB3's ``evaluate_actions`` plus V_i.

        With ``chunk=True`` the action chunk of the same forward pass comes fifth (as
        :meth:`predict_action_chunk` gives it), for losses on the whole chunk (the clone anchor
        of :class:`~evovla_sb3.algos.DualValuePPO`) without a second pass.
        """
        latent_pi, latent_vf = self._latents(obs)
        distribution = self._get_action_dist_from_latent(latent_pi)
        log_prob = distribution.log_prob(actions)
        values = self.value_net(latent_vf)
        entropy = distribution.entropy()
        out = (values, self.value_net_intrinsic(latent_vf), log_prob, entropy)
        return (*out, self._chunk_from_latent(latent_pi)) if chunk else out

    # ------------------------------------------------------------------ SB3's rollout calls
    #: whether forward / predict_values keep their extra outputs (:meth:`keep_extra_outputs`)
    _keep_extras = False
    #: V_i ``(n, 1)`` of the last ``forward`` or ``predict_values`` call, while extras are kept
    last_values_intrinsic: th.Tensor | None = None
    _last_chunk: th.Tensor | None = None

    def keep_extra_outputs(self, keep: bool = True) -> None:
        """From now on (``keep``), ``forward`` and ``predict_values`` return what SB3's do and
        keep V_i of the same pass in ``last_values_intrinsic``, ``forward`` also its action
        chunk for :meth:`take_last_chunk`: SB3's ``collect_rollouts`` calls exactly these two
        and passes on only V_e (DualValuePPO's buffer and the temporal ensemble read the rest)."""
        self._keep_extras = bool(keep)
        self.last_values_intrinsic = self._last_chunk = None

    def forward(self, obs: PyTorchObs, deterministic: bool = False):
        if not self._keep_extras:
            return super().forward(obs, deterministic)
        actions, values, values_i, log_prob, chunk = self.forward_dual(obs, deterministic, True)
        self.last_values_intrinsic, self._last_chunk = values_i.detach(), chunk.detach()
        return actions, values, log_prob

    def predict_values(self, obs: PyTorchObs) -> th.Tensor:
        if not self._keep_extras:
            return super().predict_values(obs)
        values, values_i = self.predict_values_dual(obs)
        self.last_values_intrinsic = values_i.detach()
        return values

    def take_last_chunk(self) -> th.Tensor | None:
        """The action chunk means of the last ``forward`` pass, once (None afterwards, and
        None unless extras are kept): the ensemble executes it at the observation that pass
        chose its action for, so a chunk is never used for a later step."""
        chunk, self._last_chunk = self._last_chunk, None
        return chunk

    def _chunk_from_latent(self, latent_pi: th.Tensor) -> th.Tensor:
        heads = [self.action_net, *self.chunk_heads]
        return th.stack([head(latent_pi) for head in heads], dim=1)

    # ------------------------------------------------------------------ action chunk
    def predict_action_chunk(self, obs) -> th.Tensor:
        """The action chunk ``(n, chunk_size, action_dim)`` (the heads' means, with gradients).

        ``obs`` is a batch of tensors (as SB3's buffers give) or a numpy observation / batch
        (as a VecEnv gives; converted with ``obs_to_tensor``). Row 0 is the Gaussian mean PPO
        samples around; rows 1.. are the later steps of the chunk, for BC and for executing
        the chunk open-loop. Actions are in the env's units, not clipped.
        """
        if not all(isinstance(v, th.Tensor) for v in obs.values()):
            obs, _ = self.obs_to_tensor(obs)
        features = BaseModel.extract_features(self, obs, self.pi_features_extractor)
        return self._chunk_from_latent(self.mlp_extractor.forward_actor(features))
