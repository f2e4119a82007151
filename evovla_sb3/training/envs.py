"""The env stack a trained policy acts in, built the same way for training, evaluation, resume.

One sub-env is ``NormalizeAction(NormalizeProprio(make_env(task, obs_mode="pixels")))``: the
policy sees pixels and normalized proprio (never the privileged ``state``) and acts in the
demos' normalized action space. ``n`` of them go into a DummyVecEnv (all torch models stay in
the main process, DESIGN section 10); the ``evovla`` baseline adds ``VecEvoVLAReward`` on it
(the shaping keys and ``r_e`` / ``r_i`` in the infos; it needs the DummyVecEnv directly below
it, for its simulator-reading pose providers); SB3's ``VecMonitor`` goes on top (episode length,
return of the reward PPO sees, and ``is_success``). The baselines get no shaping.

An :class:`EnvSource` swaps the simulator for another env of the same spaces, e.g. a robot
under its safety monitor (:class:`~evovla_sb3.deploy.env.RobotEnv`), with the pose provider POE
reads there (AprilTags): ``evovla deploy`` trains and evaluates through the same stack.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass

import gymnasium as gym
import numpy as np
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecMonitor

from evovla_sb3.data.stats import NormalizeAction, NormalizeProprio
from evovla_sb3.envs import make_env, task_class
from evovla_sb3.rewards.shaping import ShapingConfig
from evovla_sb3.wrappers.providers import InfoPoseProvider, PosesInInfo

__all__ = [
    "TRAIN_SEED_OFFSET",
    "EnvSource",
    "make_policy_env",
    "make_venv",
    "shaping_config_for",
]

#: training envs reset from seeds ``seed + TRAIN_SEED_OFFSET + i`` (apart from demos and evals)
TRAIN_SEED_OFFSET = 500_000


@dataclass
class EnvSource:
    """Where the policy's envs come from when it is not our simulator.

    Attributes:
        make_env: ``(max_episode_steps) -> env`` with the pixels observation space of the task
            (``image``, ``wrist_image``, raw ``proprio``) and its 7-D action space, in env units.
        pose_provider: ``() -> PoseProvider`` (one per env) for POE, or None for the default
            (which reads our simulator).
        scene_edits: ``scene_edits`` that make our simulator look like these envs' cameras
            (the simulated robot's AprilTags): the demonstrations and near misses of
            ``evovla train``'s preparation are rendered with them.
    """

    make_env: Callable[[int | None], gym.Env]
    pose_provider: Callable[[], object] | None = None
    scene_edits: tuple = ()


class RelativePoses(gym.ObservationWrapper):
    """The privileged ``state`` in decimetres: object positions about the workspace centre, their
    quaternions, each object's position relative to the TCP, and that offset seen at millimetre
    resolution, ``tanh(offset / FOVEA)``.

    For the privileged-state policy: an MLP resolves "2 mm left of the cube" far better from a
    difference it is given than from two absolute positions it must subtract, and better still
    from the saturating "fovea" copy, which spends its range on the last centimetre (measured on
    Stack: 3/20 without it, 20/20 with it, docs/training.md). Nothing is divided by a data
    standard deviation: quaternion entries the demos hold still would otherwise turn a 1 degree
    tilt into a ten-sigma input. Reads the raw ``proprio`` (TCP at ``[7:10]``), so it wraps the
    env before :class:`~evovla_sb3.data.stats.NormalizeProprio`.
    """

    SCALE = 10.0  # m -> dm: offsets of a few cm become inputs of order 0.1-1
    FOVEA = 0.01  # m: offsets within about a centimetre span most of the fovea's (-1, 1)
    ORIGIN = np.array([0.33, 0.0, 0.0], np.float32)  # m, centre of the tasks' workspace

    def __init__(self, env: gym.Env):
        super().__init__(env)
        space = env.observation_space["state"]
        n = space.shape[0] // 7
        self._n = n
        inf, one = np.full(3 * n, np.inf, np.float32), np.ones(3 * n, np.float32)
        # poses as given, offsets (dm, unbounded), fovea (tanh, within +-1)
        low = np.concatenate([space.low, -inf, -one])
        high = np.concatenate([space.high, inf, one])
        spaces_ = dict(env.observation_space.spaces)
        spaces_["state"] = gym.spaces.Box(low, high, dtype=np.float32)
        self.observation_space = gym.spaces.Dict(spaces_)

    @classmethod
    def transform(cls, state: np.ndarray, proprio: np.ndarray) -> np.ndarray:
        """Rows ``(..., 7 n)`` of poses and ``(..., >= 10)`` of raw proprio -> the policy's rows."""
        state = np.asarray(state, np.float32)
        poses = state.reshape(*state.shape[:-1], -1, 7).copy()
        rel = poses[..., :3] - np.asarray(proprio, np.float32)[..., None, 7:10]
        poses[..., :3] = (poses[..., :3] - cls.ORIGIN) * cls.SCALE
        flat = poses.reshape(*state.shape[:-1], -1)
        fovea = np.tanh(rel / cls.FOVEA).reshape(*state.shape[:-1], -1)
        rel = (rel * cls.SCALE).reshape(*state.shape[:-1], -1)
        return np.concatenate([flat, rel, fovea], axis=-1).astype(np.float32)

    def observation(self, observation: dict) -> dict:
        out = dict(observation)
        out["state"] = self.transform(observation["state"], observation["proprio"])
        return out


def make_policy_env(
    task: str,
    image_size: int,
    stats: dict,
    max_episode_steps: int | None = None,
    source: EnvSource | None = None,
    privileged: bool = False,
):
    """One env as the policy sees it: pixels + normalized proprio, normalized actions.

    ``max_episode_steps`` overrides the task's episode cap (None keeps it); ``source`` replaces
    the simulator; ``privileged`` gives the policy the object poses (``state``) instead of the
    cameras (the privileged-state diagnostic, TrainConfig.privileged).
    """
    if source is not None:
        if privileged:
            raise ValueError("a privileged-state policy runs in the simulator only (no source)")
        env = source.make_env(max_episode_steps)
    else:
        cap = {} if max_episode_steps is None else {"max_episode_steps": int(max_episode_steps)}
        mode = "state" if privileged else "pixels"
        env = make_env(task, obs_mode=mode, image_size=image_size, **cap)
        if privileged:
            env = RelativePoses(env)
    return NormalizeAction(NormalizeProprio(env, stats=stats), stats=stats)


#: ``vec_env`` -> SB3 VecEnv class of the policy envs
VEC_ENVS = {"dummy": DummyVecEnv, "subproc": SubprocVecEnv}


def _policy_env(task, image_size, stats, max_episode_steps, source, privileged, info_poses):
    """:func:`make_policy_env`, with the poses in ``info`` when the shaping reads them there
    (a module-level function: subprocesses rebuild it from its arguments)."""
    env = make_policy_env(task, image_size, stats, max_episode_steps, source, privileged)
    return PosesInInfo(env) if info_poses else env


def shaping_config_for(config) -> ShapingConfig | None:
    """The run's ShapingConfig (None for the baselines without shaping)."""
    if config.baseline != "evovla":
        return None
    return ShapingConfig.ablation(
        *config.ablations,
        rho=config.ppo.rho,
        seed=config.seed,
        device=config.device,
        exploration_budget=config.exploration_budget,
        sar=config.sar,
        poe=config.poe,
        memory=config.memory,
    )


def make_venv(
    task: str,
    n_envs: int,
    image_size: int,
    stats: dict,
    shaping_config: ShapingConfig | None = None,
    evaluator=None,
    dictionary=None,
    max_episode_steps: int | None = None,
    source: EnvSource | None = None,
    privileged: bool = False,
    vec_env: str = "dummy",
):
    """``n_envs`` policy envs in a DummyVecEnv or SubprocVecEnv (``vec_env``), + VecEvoVLAReward
    with shaping, + VecMonitor.

    With POE on our simulator, each env writes its poses into ``info["poses"]``
    (:class:`~evovla_sb3.wrappers.providers.PosesInInfo`) and the shaping reads them there
    (:class:`~evovla_sb3.wrappers.providers.InfoPoseProvider`): the same code path in this
    process and in subprocesses, terminal states included.
    """
    if vec_env not in VEC_ENVS:
        raise ValueError(f"vec_env={vec_env!r}; choose one of {', '.join(VEC_ENVS)}")
    info_poses = source is None and shaping_config is not None and shaping_config.poe is not None
    factory = functools.partial(
        _policy_env, task, image_size, stats, max_episode_steps, source, privileged, info_poses
    )
    venv = VEC_ENVS[vec_env]([factory] * n_envs)
    if shaping_config is not None:
        from evovla_sb3.wrappers.vec import VecEvoVLAReward

        poses = None
        if source is not None and source.pose_provider is not None:
            poses = [source.pose_provider() for _ in range(n_envs)]
        elif info_poses:
            poses = InfoPoseProvider.for_discoverse(task_class(task).object_names)
        venv = VecEvoVLAReward(
            venv,
            evaluator,
            dictionary,
            shaping_config,
            instruction=task_class(task).instruction,
            pose_provider=poses,
        )
    return VecMonitor(venv, info_keywords=("is_success",))


def shaping_of(venv):
    """The EvoVLAShaping inside a venv stack (None when it has no VecEvoVLAReward)."""
    layer = venv
    while layer is not None:
        if hasattr(layer, "shaping"):
            return layer.shaping
        layer = getattr(layer, "venv", None)
    return None
