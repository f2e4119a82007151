"""Behaviour-cloning warm start: demo replay, L1 on normalized action chunks, critic warm-up.

DESIGN section 6. Three steps, run on the policy of the algorithm that will do PPO next:

1. :func:`replay_demos` turns Minari demonstrations into exactly the observations the policy
   sees in RL: ``image``, ``wrist_image``, ``proprio`` normalized with the active task's stats
   (:class:`~evovla_sb3.data.stats.Normalizer`), and for the ``evovla`` baseline the shaping keys
   ``stage``, ``instruction``, ``memory``, ``memory_mask``. Those come from running the same
   :class:`~evovla_sb3.rewards.shaping.EvoVLAShaping` code (``n_envs=1``) over each demo's
   recorded frames, normalized actions and poses (end effector from ``proprio``, objects from
   the privileged ``state`` through
   :meth:`~evovla_sb3.wrappers.providers.ObservationPoseProvider.for_discoverse`; ``state`` is
   read there only and never reaches the policy). The replay also yields ``r_e`` and ``r_i``
   per step, whose discounted returns warm the critics up. The world models and memory learn
   online during the replay, as they do in RL; the caller may hand their weights to the RL
   shaping (:func:`~evovla_sb3.training.bundle.copy_shaping_weights`).
2. :func:`behaviour_clone`: L1 regression of the policy's action chunk
   (:meth:`~evovla_sb3.policies.EvoVLAPolicy.predict_action_chunk`) onto the normalized demo
   chunk (:func:`chunk_targets`); value heads are left out of the optimizer.
3. :func:`warm_up_critics`: after setting the Gaussian's log-std low (:func:`set_log_std`,
   about -2; else the first rollouts undo the BC policy), regress V_e (and V_i) on the
   demonstrations' discounted returns, training the critic branch only (features frozen), so
   the actor the BC step made is untouched.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import BaseModel
from stable_baselines3.common.preprocessing import is_image_space
from torch.nn import functional as F

from evovla_sb3.data.augment import random_shift
from evovla_sb3.errors import EvoVLAError
from evovla_sb3.wrappers.providers import (
    ObservationImageProvider,
    ObservationPoseProvider,
    pose_reader,
)

__all__ = [
    "BCError",
    "DemoData",
    "behaviour_clone",
    "chunk_targets",
    "concat_demo_data",
    "dagger_data",
    "discounted_returns",
    "policy_view",
    "replay_demos",
    "set_log_std",
    "warm_up_critics",
]

POLICY_BASE_KEYS = ("image", "wrist_image", "proprio")


class BCError(EvoVLAError, ValueError):
    """Demonstrations or a policy that behaviour cloning cannot use."""


def chunk_targets(actions: np.ndarray, chunk_size: int) -> np.ndarray:
    """Action chunks ``(T, C, A)``: row ``t`` holds actions ``t .. t + C - 1``.

    Past the episode's end the chunk is padded with the last action (the robot holds its final
    command), so every step of a demo is a training sample.

    >>> chunk_targets(np.arange(3.0)[:, None], 2)[:, :, 0].tolist()
    [[0.0, 1.0], [1.0, 2.0], [2.0, 2.0]]
    """
    actions = np.asarray(actions)
    if actions.ndim != 2 or len(actions) == 0:
        raise BCError(f"actions must be a non-empty (T, A) array, got shape {actions.shape}")
    if chunk_size < 1:
        raise BCError(f"chunk_size={chunk_size} must be >= 1")
    t = len(actions)
    idx = np.minimum(np.arange(t)[:, None] + np.arange(chunk_size)[None, :], t - 1)
    return actions[idx]


def discounted_returns(rewards: np.ndarray, gamma: float, bootstrap: float = 0.0) -> np.ndarray:
    """``G_t = r_t + gamma G_{t+1}`` with ``G_T = bootstrap`` (0: the episode ended)."""
    out = np.zeros(len(rewards), dtype=np.float64)
    running = float(bootstrap)
    for t in range(len(rewards) - 1, -1, -1):
        running = float(rewards[t]) + gamma * running
        out[t] = running
    return out


@dataclass
class DemoData:
    """Replayed demonstrations as BC and critic targets (all arrays share their first axis N).

    Attributes:
        observations: policy observations, channel-last images as an env gives them.
        chunks: normalized action chunks ``(N, C, A)``.
        returns_e: discounted extrinsic returns ``(N,)``.
        returns_i: discounted intrinsic returns ``(N,)`` (zeros without shaping).
        rewards_i: per-step intrinsic rewards ``(N,)`` (zeros without shaping).
        demo_index: which demo each row came from ``(N,)``.
    """

    observations: dict[str, np.ndarray]
    chunks: np.ndarray
    returns_e: np.ndarray
    returns_i: np.ndarray
    rewards_i: np.ndarray
    demo_index: np.ndarray

    def __len__(self) -> int:
        return len(self.chunks)


def privileged_state(state: np.ndarray, proprio: np.ndarray) -> np.ndarray:
    """``state`` rows as the privileged policy sees them
    (:meth:`~evovla_sb3.training.envs.RelativePoses.transform`)."""
    from evovla_sb3.training.envs import RelativePoses

    return RelativePoses.transform(state, proprio)


def concat_demo_data(parts: Sequence[DemoData]) -> DemoData:
    """One :class:`DemoData` of ``parts`` (same observation keys), rows in order."""
    keys = set(parts[0].observations)
    for part in parts[1:]:
        if set(part.observations) != keys:
            raise BCError(
                f"cannot join BC data with keys {sorted(part.observations)} to {sorted(keys)}"
            )
    return DemoData(
        observations={k: np.concatenate([p.observations[k] for p in parts]) for k in keys},
        chunks=np.concatenate([p.chunks for p in parts]),
        returns_e=np.concatenate([p.returns_e for p in parts]),
        returns_i=np.concatenate([p.returns_i for p in parts]),
        rewards_i=np.concatenate([p.rewards_i for p in parts]),
        demo_index=np.concatenate([p.demo_index for p in parts]),
    )


def dagger_data(rollouts, normalizer, chunk_size: int, gamma: float, index_offset: int) -> DemoData:
    """DAgger rollouts (:class:`~evovla_sb3.data.dagger.DaggerRollouts`) as BC rows: the
    policy's observations, chunks of the expert's labels along each visited trajectory
    (normalized), and the rollouts' discounted returns for the critics."""
    chunks, ret_e, ret_i, index = [], [], [], []
    for j, (start, stop) in enumerate(rollouts.episodes()):
        labels = normalizer.normalize_action(rollouts.expert_actions[start:stop])
        chunks.append(chunk_targets(np.clip(labels, -1.0, 1.0), chunk_size))
        ret_e.append(discounted_returns(rollouts.rewards[start:stop], gamma))
        ret_i.append(discounted_returns(rollouts.rewards_intrinsic[start:stop], gamma))
        index.append(np.full(stop - start, index_offset + j))
    return DemoData(
        observations=dict(rollouts.observations),
        chunks=np.concatenate(chunks).astype(np.float32),
        returns_e=np.concatenate(ret_e).astype(np.float32),
        returns_i=np.concatenate(ret_i).astype(np.float32),
        rewards_i=rollouts.rewards_intrinsic.astype(np.float32),
        demo_index=np.concatenate(index),
    )


def replay_demos(
    demos: Sequence,
    normalizer,
    chunk_size: int,
    gamma: float,
    shaping=None,
    object_names: Sequence[str] = (),
    progress=None,
    keys: Sequence[str] = POLICY_BASE_KEYS,
) -> DemoData:
    """Replay demonstrations into policy observations, action chunks and returns.

    Args:
        demos: :class:`~evovla_sb3.data.demos.Demo` objects (training view) with observations
            ``image``, ``wrist_image``, ``proprio`` (and ``state`` when ``shaping`` has POE).
        normalizer: the active task's :class:`~evovla_sb3.data.stats.Normalizer`.
        chunk_size: the policy's action chunk C, int >= 1.
        gamma: discount of the returns, in (0, 1].
        shaping: an :class:`~evovla_sb3.rewards.shaping.EvoVLAShaping` with ``n_envs=1`` for
            the evovla baseline (adds the shaping keys and ``r_i``), or None (baselines).
        object_names: the task's object names, in ``state`` order (for POE's poses).
        progress: optional ``(rich Progress, task id)`` advanced by one per demo step.
        keys: the observation keys the policy reads (``proprio`` is normalized): the cameras
            and proprio by default, ``("proprio", "state")`` for the privileged-state policy.
    """
    if not demos:
        raise BCError("no demonstrations to clone; collect some with `evovla demos collect`")
    if shaping is not None and shaping.n_envs != 1:
        raise BCError(f"the replay shaping must have n_envs=1, got {shaping.n_envs}")
    poses = ObservationPoseProvider.for_discoverse(object_names) if object_names else None
    views = 2 if shaping is None else max(1, shaping.scorer.num_views)
    frames = ObservationImageProvider(("image", "wrist_image")[:views])
    parts: dict[str, list] = {}
    chunks, ret_e, ret_i, rew_i, index = [], [], [], [], []
    for demo in demos:
        obs = demo.observations
        missing = [k for k in keys if k not in obs]
        if missing:
            raise BCError(
                f"demo {demo.index} lacks observation key(s) {missing}; collect demos with "
                "`evovla demos collect` (obs_mode both)"
            )
        steps = len(demo.actions)
        a_norm = np.clip(normalizer.normalize_action(demo.actions), -1.0, 1.0).astype(np.float32)
        rows = {k: np.asarray(obs[k][:steps]) for k in keys if k not in ("proprio", "state")}
        if "state" in keys:  # the privileged-state policy: poses + offsets from the TCP
            rows["state"] = privileged_state(obs["state"][:steps], obs["proprio"][:steps])
        if "proprio" in keys:
            rows["proprio"] = normalizer.normalize_proprio(obs["proprio"][:steps]).astype(
                np.float32
            )
        r_i = np.zeros(steps)
        if shaping is not None:
            rows.update(_replay_shaping(shaping, demo, a_norm, frames, poses, r_i, progress))
        elif progress is not None:
            progress[0].advance(progress[1], steps)
        for key, value in rows.items():
            parts.setdefault(key, []).append(value)
        chunks.append(chunk_targets(a_norm, chunk_size))
        ret_e.append(discounted_returns(demo.rewards, gamma))
        ret_i.append(discounted_returns(r_i, gamma))
        rew_i.append(r_i)
        index.append(np.full(steps, demo.index))
    return DemoData(
        observations={k: np.concatenate(v) for k, v in parts.items()},
        chunks=np.concatenate(chunks).astype(np.float32),
        returns_e=np.concatenate(ret_e).astype(np.float32),
        returns_i=np.concatenate(ret_i).astype(np.float32),
        rewards_i=np.concatenate(rew_i).astype(np.float32),
        demo_index=np.concatenate(index),
    )


def _replay_shaping(shaping, demo, a_norm, frames, poses, r_i, progress) -> dict:
    """One demo through the shaping, in VecEvoVLAReward's order; fills ``r_i`` in place."""
    obs = demo.observations
    steps = len(demo.actions)

    def raw(t: int) -> dict:
        return {k: obs[k][t] for k in ("proprio", "state", "image", "wrist_image") if k in obs}

    with_poe = shaping.curiosity is not None
    if with_poe and ("state" not in obs or poses is None):
        raise BCError(
            f"demo {demo.index} has no 'state' observation (or no object names were given): "
            "POE needs the object poses during the replay"
        )

    def read(t: int):  # the poses of frame t (None: no POE)
        return pose_reader([poses], [raw(t)], [{}]) if with_poe else None

    shaping.observe_reset(np.ones(1, bool), read(0))
    n_stages = len(shaping.stage.targets)
    stage = np.zeros(steps, np.int64)
    memory = mask = None
    if shaping.progress is not None:
        context, valid = shaping.progress.empty_context()
        k, d = context.shape[1:]
        memory = np.zeros((steps, k, d), np.float32)
        mask = np.zeros((steps, k), np.int8)
        memory[0], mask[0] = context[0], valid[0]
    stage[0] = int(shaping.stage.kappa[0])
    for t in range(steps):
        images = frames(raw(t + 1), {})[None]
        out = shaping.step(images, a_norm[t][None], [float(demo.rewards[t])], read(t + 1))
        r_i[t] = float(out["reward_intrinsic"][0])
        if t + 1 < steps:
            stage[t + 1] = min(int(out["stage"][0]), n_stages - 1)
            if memory is not None:
                memory[t + 1], mask[t + 1] = out["memory"][0], out["memory_mask"][0]
        if progress is not None:
            progress[0].advance(progress[1], 1)
    rows = {"stage": stage, "instruction": np.repeat(shaping.instruction[None], steps, axis=0)}
    if memory is not None:
        rows.update(memory=memory, memory_mask=mask)
    return rows


# ---------------------------------------------------------------------------------- training
def policy_view(observations: dict[str, np.ndarray], observation_space: spaces.Dict) -> dict:
    """Observations laid out as the policy's space wants (images channel-first when SB3's
    ``VecTransposeImage`` made the space so); raises :class:`BCError` on a key mismatch."""
    want = set(observation_space.spaces)
    have = set(observations)
    if want != have:
        raise BCError(
            f"the demos give observation keys {sorted(have)} but the policy expects "
            f"{sorted(want)}; replay them with the same shaping the policy trains with"
        )
    out = {}
    for key, space in observation_space.spaces.items():
        value = observations[key]
        shape = tuple(space.shape or ())
        if value.ndim == 4 and len(shape) == 3 and value.shape[1:] != shape:
            if value.shape[1:] == (shape[1], shape[2], shape[0]):
                value = np.ascontiguousarray(value.transpose(0, 3, 1, 2))
            else:
                raise BCError(f"demo images {value.shape[1:]} do not fit the policy's {shape}")
        out[key] = value
    return out


def _batch(obs: dict, rows: np.ndarray, device) -> dict:
    return {k: th.as_tensor(v[rows], device=device) for k, v in obs.items()}


def _minibatches(n: int, batch_size: int, gen: th.Generator):
    order = th.randperm(n, generator=gen).numpy()
    for start in range(0, n, batch_size):
        yield order[start : start + batch_size]


def behaviour_clone(
    policy,
    data: DemoData,
    epochs: int,
    batch_size: int = 64,
    lr: float = 1e-3,
    seed: int = 0,
    progress=None,
    shift: int = 0,
) -> list[float]:
    """L1 regression of ``policy``'s action chunk onto ``data.chunks``; mean loss per epoch.

    Args:
        policy: an :class:`~evovla_sb3.policies.EvoVLAPolicy` (of the PPO model to train next).
        data: :func:`replay_demos` output with the policy's observation keys.
        epochs: passes over the data, int >= 0.
        batch_size: samples per Adam step, int >= 1.
        lr: Adam learning rate (a separate optimizer: PPO's keeps its own state).
        seed: seeds the minibatch order and the augmentation.
        progress: optional ``(rich Progress, task id)`` advanced per minibatch.
        shift: random-shift augmentation of every camera image by up to ``shift`` px
            (:func:`~evovla_sb3.data.augment.random_shift`), int >= 0; 0 trains on the frames
            as recorded.
    """
    if data.chunks.shape[1] != policy.chunk_size:
        raise BCError(
            f"demo chunks have C={data.chunks.shape[1]}, the policy {policy.chunk_size}; replay "
            "with chunk_size=policy.chunk_size"
        )
    obs = policy_view(data.observations, policy.observation_space)
    skip = ("value_net", "value_net_intrinsic", "mlp_extractor.value_net", "log_std")
    params = [p for n, p in policy.named_parameters() if not n.startswith(skip)]
    opt = th.optim.Adam(params, lr=lr)
    gen = th.Generator().manual_seed(int(seed))
    cameras = [k for k, space in policy.observation_space.spaces.items() if is_image_space(space)]
    targets = th.as_tensor(data.chunks, device=policy.device)
    policy.set_training_mode(True)
    history = []
    for _ in range(epochs):
        total, count = 0.0, 0
        for rows in _minibatches(len(data), batch_size, gen):
            batch = _batch(obs, rows, policy.device)
            for key in cameras if shift > 0 else ():
                # float 0-255: SB3's preprocessing divides image observations by 255 either way
                batch[key] = random_shift(batch[key].float(), shift, gen)
            pred = policy.predict_action_chunk(batch)
            loss = F.l1_loss(pred, targets[rows])
            opt.zero_grad()
            loss.backward()
            opt.step()
            total += loss.item() * len(rows)
            count += len(rows)
            if progress is not None:
                progress[0].advance(progress[1], 1)
        history.append(total / max(count, 1))
    policy.set_training_mode(False)
    return history


def bc_l1(policy, data: DemoData, batch_size: int = 256) -> float:
    """Mean L1 error of the policy's chunk on ``data`` (no gradients)."""
    obs = policy_view(data.observations, policy.observation_space)
    targets = th.as_tensor(data.chunks, device=policy.device)
    total = 0.0
    with th.no_grad():
        for start in range(0, len(data), batch_size):
            rows = np.arange(start, min(start + batch_size, len(data)))
            pred = policy.predict_action_chunk(_batch(obs, rows, policy.device))
            total += float(F.l1_loss(pred, targets[rows], reduction="sum"))
    return total / targets[: len(data)].numel()


def set_log_std(policy, value: float) -> None:
    """Set the Gaussian's state-independent log-std to ``value`` (every action dimension)."""
    if not hasattr(policy, "log_std"):
        raise BCError("the policy has no state-independent log_std to set (use a Gaussian one)")
    with th.no_grad():
        policy.log_std.fill_(float(value))


def warm_up_critics(
    policy,
    data: DemoData,
    epochs: int,
    dual: bool,
    batch_size: int = 64,
    lr: float = 1e-3,
    seed: int = 0,
) -> dict[str, list[float]]:
    """Regress V_e (and V_i when ``dual``) on the demos' discounted returns; losses per epoch.

    Only the critic branch learns (``mlp_extractor.value_net`` and the value heads); the
    features are computed once without gradients, so the BC actor is left exactly as it was.
    """
    obs = policy_view(data.observations, policy.observation_space)
    heads = [policy.value_net] + ([policy.value_net_intrinsic] if dual else [])
    params = [*policy.mlp_extractor.value_net.parameters()]
    for head in heads:
        params += list(head.parameters())
    feats = []
    policy.set_training_mode(False)
    with th.no_grad():
        for start in range(0, len(data), 256):
            rows = np.arange(start, min(start + 256, len(data)))
            feats.append(
                BaseModel.extract_features(
                    policy, _batch(obs, rows, policy.device), policy.vf_features_extractor
                )
            )
    features = th.cat(feats) if feats else th.zeros(0)
    targets = [th.as_tensor(data.returns_e, device=policy.device)]
    if dual:
        targets.append(th.as_tensor(data.returns_i, device=policy.device))
    opt = th.optim.Adam(params, lr=lr)
    gen = th.Generator().manual_seed(int(seed))
    history: dict[str, list[float]] = {"v_e": [], "v_i": []} if dual else {"v_e": []}
    for _ in range(epochs):
        sums = [0.0] * len(heads)
        for rows in _minibatches(len(data), batch_size, gen):
            latent = policy.mlp_extractor.forward_critic(features[rows])
            losses = [
                F.mse_loss(head(latent).flatten(), target[rows])
                for head, target in zip(heads, targets, strict=True)
            ]
            opt.zero_grad()
            sum(losses).backward()
            opt.step()
            for j, loss in enumerate(losses):
                sums[j] += loss.item() * len(rows)
        for j, name in enumerate(history):
            history[name].append(sums[j] / max(len(data), 1))
    return history
