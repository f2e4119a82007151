"""The EvoVLA features extractor: per-view image encoders, FiLM, proprio, stage, memory, trunk.

:class:`EvoVLAExtractor` builds one branch per observation key it finds (DESIGN section 6), so
the same class serves a bare task env (``image``, ``wrist_image``, ``proprio``) and the shaping
stack (which adds ``stage``, ``instruction``, ``memory``, ``memory_mask``):

* every image key (``uint8``, 3-D, either channel order) gets its own backbone from
  :data:`BACKBONES`; with an ``instruction`` key, each view's features are FiLM-modulated by the
  instruction embedding, ``f <- f * (1 + gamma(e)) + beta(e)``;
* ``proprio`` and any other vector key (``state`` only with ``allow_privileged=True``) go through
  a linear layer; ``stage`` arrives one-hot (SB3's preprocessing of ``Discrete``), so its linear
  layer is an embedding; ``instruction`` is also projected into the trunk;
* ``memory`` tokens are pooled under ``memory_mask`` (attention with a learned query, or a masked
  mean); an all-False mask (the first step of an episode) pools to zeros, never NaN;
* the branches are concatenated and fused by a ``features_dim`` linear trunk.

Observations arrive through SB3's ``preprocess_obs``: images already divided by 255, ``Discrete``
one-hot, ``MultiBinary`` float. SB3 transposes channel-last image spaces with
``VecTransposeImage`` when an algorithm wraps the env; a policy built directly on the env's space
(e.g. for BC) sees channel-last images, which the extractor permutes itself.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch as th
from gymnasium import spaces
from stable_baselines3.common.preprocessing import (
    get_flattened_obs_dim,
    is_image_space,
    is_image_space_channels_first,
)
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from torch import nn

from evovla_sb3.envs.base import PROPRIO_LAYOUT
from evovla_sb3.errors import EvoVLAError, InvalidConfigError
from evovla_sb3.extras import require

__all__ = [
    "BACKBONES",
    "EvoVLAExtractor",
    "PrivilegedObservationError",
    "check_privileged",
    "register_backbone",
]

PRIVILEGED_KEYS = ("state",)
MEMORY_POOLINGS = ("attention", "mean")

# name -> factory(in_channels, (height, width), out_dim) -> module mapping (n, C, H, W) floats in
# [0, 1] to (n, out_dim)
BackboneFactory = Callable[[int, tuple[int, int], int], nn.Module]
BACKBONES: dict[str, BackboneFactory] = {}


class PrivilegedObservationError(EvoVLAError, ValueError):
    """The observation holds privileged simulator state that a pixel policy must not see."""


def register_backbone(name: str, factory: BackboneFactory) -> None:
    """Make ``factory`` available as ``policy_kwargs=dict(backbone=name)``."""
    BACKBONES[name] = factory


def check_privileged(observation_space: spaces.Space, allow_privileged: bool) -> None:
    """Raise :class:`PrivilegedObservationError` if a privileged key is present and not allowed."""
    keys = set(observation_space.spaces) if isinstance(observation_space, spaces.Dict) else set()
    privileged = sorted(keys & set(PRIVILEGED_KEYS))
    if privileged and not allow_privileged:
        raise PrivilegedObservationError(
            f"observation key(s) {privileged} hold privileged simulator state (object poses) "
            "that a pixel policy must not see: build the env with obs_mode='pixels', or pass "
            "policy_kwargs=dict(allow_privileged=True) for a state-based baseline"
        )


def _flat_size(conv: nn.Module, in_channels: int, hw: tuple[int, int]) -> int:
    with th.no_grad():
        return int(conv(th.zeros(1, in_channels, *hw)).flatten(1).shape[1])


def small_cnn(in_channels: int, hw: tuple[int, int], out_dim: int) -> nn.Module:
    """Three stride-2 convolutions (16, 32, 32 channels) + linear: the CPU default for 64x64."""
    conv = nn.Sequential(
        nn.Conv2d(in_channels, 16, 5, stride=2, padding=2),
        nn.ReLU(),
        nn.Conv2d(16, 32, 3, stride=2, padding=1),
        nn.ReLU(),
        nn.Conv2d(32, 32, 3, stride=2, padding=1),
        nn.ReLU(),
        nn.Flatten(),
    )
    # flatten, not average-pool: where things are in the frame matters for manipulation
    return nn.Sequential(conv, nn.Linear(_flat_size(conv, in_channels, hw), out_dim), nn.ReLU())


def nature_cnn(in_channels: int, hw: tuple[int, int], out_dim: int) -> nn.Module:
    """SB3's NatureCNN layers (8/4, 4/2, 3/1 convolutions); needs images of at least 36x36."""
    if min(hw) < 36:
        raise InvalidConfigError(
            f"backbone='nature_cnn' needs images of at least 36x36, got {hw[0]}x{hw[1]}: use "
            "backbone='cnn' or a larger image_size"
        )
    conv = nn.Sequential(
        nn.Conv2d(in_channels, 32, 8, stride=4),
        nn.ReLU(),
        nn.Conv2d(32, 64, 4, stride=2),
        nn.ReLU(),
        nn.Conv2d(64, 64, 3, stride=1),
        nn.ReLU(),
        nn.Flatten(),
    )
    return nn.Sequential(conv, nn.Linear(_flat_size(conv, in_channels, hw), out_dim), nn.ReLU())


def resnet18(in_channels: int, hw: tuple[int, int], out_dim: int) -> nn.Module:
    """torchvision's ResNet-18, randomly initialized (nothing is downloaded).

    BatchNorm is replaced by GroupNorm: SB3 collects rollouts in eval mode and trains in train
    mode, and BatchNorm's two modes would make the first PPO ratio differ from 1.
    """
    models = require("torchvision.models", extra="vision", feature="the resnet18 backbone")
    net = models.resnet18(weights=None, norm_layer=lambda c: nn.GroupNorm(32, c))
    if in_channels != 3:
        net.conv1 = nn.Conv2d(in_channels, 64, 7, stride=2, padding=3, bias=False)
    net.fc = nn.Linear(net.fc.in_features, out_dim)
    return nn.Sequential(net, nn.ReLU())


register_backbone("cnn", small_cnn)
register_backbone("nature_cnn", nature_cnn)
register_backbone("resnet18", resnet18)


class MemoryPool(nn.Module):
    """Pools ``(n, K, d)`` memory tokens under a ``(n, K)`` mask into ``(n, out_dim)``.

    ``attention``: one learned query, softmax over the valid tokens; ``mean``: masked mean. With
    no valid token the pooled vector is zero; the fraction of valid tokens is appended so the
    trunk can tell "empty memory" from "memory that pools to zero".
    """

    def __init__(self, dim: int, out_dim: int, pooling: str) -> None:
        super().__init__()
        self.pooling = pooling
        if pooling == "attention":
            self.query = nn.Parameter(th.zeros(dim))
            self.key = nn.Linear(dim, dim, bias=False)
            self.value = nn.Linear(dim, dim)
        self.out = nn.Sequential(nn.Linear(dim + 1, out_dim), nn.ReLU())

    def forward(self, memory: th.Tensor, mask: th.Tensor | None) -> th.Tensor:
        valid = th.ones(memory.shape[:2], device=memory.device) if mask is None else mask.float()
        count = valid.sum(dim=1, keepdim=True)
        if self.pooling == "attention":
            logits = (self.key(memory) @ self.query) / memory.shape[-1] ** 0.5
            # a finite fill value, then a renormalization over the valid tokens only: an
            # all-False row gets all-zero weights instead of the NaN of softmax over -inf
            weights = th.softmax(logits.masked_fill(valid == 0, -1e9), dim=1) * valid
            weights = weights / weights.sum(dim=1, keepdim=True).clamp_min(1e-8)
            pooled = (weights.unsqueeze(-1) * self.value(memory)).sum(dim=1)
        else:
            pooled = (valid.unsqueeze(-1) * memory).sum(dim=1) / count.clamp_min(1.0)
        return self.out(th.cat([pooled, count / memory.shape[1]], dim=1))


#: the ``proprio`` pose entries (joints, opening and TCP pose, the first 14), which the
#: training pipeline's privileged-state policies read by default instead of all 28
#: (``TrainConfig.policy_velocities``). A clone that sees the velocities copies them (the
#: expert's next action is close to its last one, which the velocity shows) and stalls once its
#: own actions slow it down: a privileged-state clone on Stack went from 20/20 to 0/20 with the
#: velocities, 16/20 with the force (docs/training.md, "What the policy reads")
PROPRIO_POLICY_INDICES = tuple(range(PROPRIO_LAYOUT["tcp_quat"].stop))


def _proprio_indices(
    observation_space: spaces.Dict, indices: Sequence[int] | None
) -> list[int] | None:
    """``indices`` checked against the ``proprio`` key's length (``None``: read it all)."""
    if indices is None:
        return None
    space = observation_space.spaces.get("proprio")
    if space is None or len(space.shape) != 1:
        raise InvalidConfigError(
            f"proprio_indices={list(indices)} needs a 1-D 'proprio' observation key; the "
            f"observation has {sorted(observation_space.spaces)}: pass proprio_indices=None"
        )
    picked = [int(i) for i in indices]
    n = int(space.shape[0])
    bad = [i for i in picked if not 0 <= i < n]
    if not picked or bad or len(set(picked)) != len(picked):
        raise InvalidConfigError(
            f"proprio_indices={picked}: must be distinct indices in [0, {n}) of the {n}-D "
            f"'proprio' key (out of range or repeated: {bad or 'repeated'})"
        )
    return picked


class EvoVLAExtractor(BaseFeaturesExtractor):
    """Features of a Dict observation for :class:`~evovla_sb3.policies.EvoVLAPolicy`.

    Args:
        observation_space: a ``spaces.Dict``; branches are built for the keys it has.
        backbone: image backbone name in :data:`BACKBONES` (``cnn``: small CPU default,
            ``nature_cnn``: SB3's, images >= 36x36, ``resnet18``: larger, random init).
        features_dim: width of the fused trunk's output, int >= 1 (default 256).
        view_dim: per-view image feature width, int >= 1 (default 128).
        vector_dim: width of each vector branch (proprio, stage, instruction, memory, others),
            int >= 1 (default 64).
        film: FiLM-condition the image features on ``instruction`` when both are present.
        memory_pooling: ``"attention"`` (default) or ``"mean"`` over the valid memory tokens.
        allow_privileged: accept the privileged ``state`` key (state-based baselines only).
        proprio_indices: which entries of ``proprio`` the policy reads (default ``None``: all);
            :data:`PROPRIO_POLICY_INDICES` reads the pose and leaves the
            velocities out, which behaviour cloning otherwise copies (docs/training.md).
    """

    def __init__(
        self,
        observation_space: spaces.Dict,
        backbone: str = "cnn",
        features_dim: int = 256,
        view_dim: int = 128,
        vector_dim: int = 64,
        film: bool = True,
        memory_pooling: str = "attention",
        allow_privileged: bool = False,
        proprio_indices: Sequence[int] | None = None,
    ) -> None:
        if not isinstance(observation_space, spaces.Dict):
            raise InvalidConfigError(
                f"EvoVLAExtractor needs a Dict observation space, got {observation_space}: use "
                "a Discoverse-L env (evovla_sb3.envs.make_env) or wrap the obs in a Dict"
            )
        for name, value in (("features_dim", features_dim), ("view_dim", view_dim)):
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise InvalidConfigError(f"{name}={value!r}: must be an int >= 1")
        if isinstance(vector_dim, bool) or not isinstance(vector_dim, int) or vector_dim < 1:
            raise InvalidConfigError(f"vector_dim={vector_dim!r}: must be an int >= 1")
        if backbone not in BACKBONES:
            raise InvalidConfigError(
                f"backbone={backbone!r} is not registered; choose from {sorted(BACKBONES)} or "
                "add one with evovla_sb3.policies.register_backbone"
            )
        if memory_pooling not in MEMORY_POOLINGS:
            raise InvalidConfigError(
                f"memory_pooling={memory_pooling!r}: choose from {', '.join(MEMORY_POOLINGS)}"
            )
        keys = set(observation_space.spaces)
        check_privileged(observation_space, allow_privileged)
        picked = _proprio_indices(observation_space, proprio_indices)
        super().__init__(observation_space, features_dim)
        index = None if picked is None else th.as_tensor(picked, dtype=th.long)
        self.register_buffer("proprio_index", index)
        self.image_keys: list[str] = []
        self.channels_last: dict[str, bool] = {}
        encoders, vectors = {}, {}
        total = 0
        for key, space in observation_space.spaces.items():
            if key in ("instruction", "memory", "memory_mask"):
                continue
            if is_image_space(space):
                last = not is_image_space_channels_first(space)
                c, h, w = (space.shape[2], *space.shape[:2]) if last else space.shape
                encoders[key] = BACKBONES[backbone](int(c), (int(h), int(w)), view_dim)
                self.image_keys.append(key)
                self.channels_last[key] = last
                total += view_dim
            elif isinstance(
                space, spaces.Box | spaces.Discrete | spaces.MultiDiscrete | spaces.MultiBinary
            ):
                # stage (one-hot -> an embedding), proprio, state, or an env's own vector key
                in_dim = get_flattened_obs_dim(space)
                if key == "proprio" and picked is not None:
                    in_dim = len(picked)
                vectors[key] = nn.Sequential(nn.Flatten(), nn.Linear(in_dim, vector_dim), nn.ReLU())
                total += vector_dim
            else:
                raise InvalidConfigError(
                    f"observation key {key!r} has space {space}, which EvoVLAExtractor cannot "
                    "encode: use Box, Discrete, MultiDiscrete or MultiBinary keys"
                )
        self.encoders = nn.ModuleDict(encoders)
        self.vectors = nn.ModuleDict(vectors)
        self.film = None
        self.instruction = None
        if "instruction" in keys:
            dim = get_flattened_obs_dim(observation_space["instruction"])
            self.instruction = nn.Sequential(nn.Linear(dim, vector_dim), nn.ReLU())
            total += vector_dim
            if film and self.image_keys:
                self.film = nn.ModuleDict({k: nn.Linear(dim, 2 * view_dim) for k in encoders})
        self.memory = None
        if "memory" in keys:
            mem_space = observation_space["memory"]
            if len(mem_space.shape) != 2:
                raise InvalidConfigError(
                    f"observation key 'memory' must be (K, d) tokens, got shape {mem_space.shape}"
                )
            self.memory = MemoryPool(int(mem_space.shape[1]), vector_dim, memory_pooling)
            total += vector_dim
        if total == 0:
            raise InvalidConfigError(
                f"no observation key to encode in {sorted(keys)}: expected image, wrist_image, "
                "proprio or other Box keys"
            )
        self.trunk = nn.Sequential(nn.Linear(total, features_dim), nn.ReLU())

    def reset_film(self) -> None:
        """Zero the FiLM generators, so FiLM starts as the identity (called after SB3's init)."""
        if self.film is not None:
            for layer in self.film.values():
                nn.init.zeros_(layer.weight)
                nn.init.zeros_(layer.bias)

    def forward(self, observations: dict[str, th.Tensor]) -> th.Tensor:
        instruction = observations.get("instruction") if self.instruction is not None else None
        parts = []
        for key in self.image_keys:
            image = observations[key]
            if self.channels_last[key]:
                image = image.permute(0, 3, 1, 2)
            feat = self.encoders[key](image)
            if self.film is not None:
                gamma, beta = self.film[key](instruction).chunk(2, dim=1)
                feat = feat * (1.0 + gamma) + beta
            parts.append(feat)
        for key, layer in self.vectors.items():
            value = observations[key].float()
            if key == "proprio" and self.proprio_index is not None:
                value = value.index_select(-1, self.proprio_index)
            parts.append(layer(value))
        if self.instruction is not None:
            parts.append(self.instruction(instruction))
        if self.memory is not None:
            parts.append(self.memory(observations["memory"], observations.get("memory_mask")))
        return self.trunk(th.cat(parts, dim=1))
