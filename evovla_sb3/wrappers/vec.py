"""VecEvoVLAReward: the full EvoVLA reward over an SB3 VecEnv, one scorer call per step.

Runs :class:`~evovla_sb3.rewards.shaping.EvoVLAShaping` for the VecEnv's ``n`` on the whole
batch: the :class:`~evovla_sb3.rewards.shaping.ShapingStep` order the gymnasium wrapper stack
runs with ``n_envs=1``, so both give the same rewards. On a done step it scores env
``i``'s ``infos[i]["terminal_observation"]`` (frames and, for observation-reading providers,
poses), then resets that env's tracker, EMA, memory and POE history (DESIGN section 10); the
observation keys it adds are written into the terminal observation too, so SB3's truncation
bootstrap sees the same keys. A simulator-reading pose provider cannot see the terminal state
(the sub-env has already reset), so POE skips that one transition.

Example::

    from stable_baselines3.common.env_util import make_vec_env
    venv = make_vec_env(lambda: make_env("stack", obs_mode="both", image_size=64), n_envs=4)
    venv = VecEvoVLAReward(venv, load_default_evaluator("stack"),
                           load_shipped_dictionary("stack"))
    obs = venv.reset()                        # + stage, instruction, memory, memory_mask
    obs, rewards, dones, infos = venv.step(actions)
    infos[0]["reward_stage"], infos[0]["reward_intrinsic"]
"""

from __future__ import annotations

import numpy as np
from gymnasium import spaces
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv, VecEnvWrapper

from evovla_sb3.rewards.shaping import STEP_INFO, EvoVLAShaping, ShapingConfig, step_info
from evovla_sb3.wrappers.observation import (
    add_keys,
    extend_space,
    instruction_space,
    memory_spaces,
)
from evovla_sb3.wrappers.providers import (
    ImageProvider,
    MissingPoseError,
    PoseProvider,
    default_image_provider,
    default_pose_provider,
    pose_reader,
)

__all__ = ["VecEvoVLAReward"]


def _env_obs(obs, i: int):
    """Env ``i``'s observation out of a VecEnv batch (a dict of arrays or an array)."""
    if isinstance(obs, dict):
        return {k: v[i] for k, v in obs.items()}
    return obs[i]


class VecEvoVLAReward(VecEnvWrapper):
    """Shapes a VecEnv's rewards with SAR + POE + LHM and adds the policy's observation keys.

    Args:
        venv: the VecEnv (DummyVecEnv for simulator-reading providers).
        scorer: frozen :class:`~evovla_sb3.rewards.scorer.ImageTextScorer`.
        dictionary: :class:`~evovla_sb3.stages.dictionary.StageDictionary`.
        config: :class:`~evovla_sb3.rewards.shaping.ShapingConfig` (rho, SAR/POE/LHM configs,
            ablations, seed); ``poe.action_dim`` is set from the action space.
        image_provider: per-env frame source (default: the ``image`` / ``wrist_image`` keys).
        pose_provider: per-env pose source, or a list of one per env (default: our tasks'
            simulator, bound to each DummyVecEnv sub-env). Not needed with ``config.poe=None``.
        instruction: task instruction embedded as the ``instruction`` key (default: the first
            sub-env's ``instruction`` attribute, else the dictionary's description).
    """

    def __init__(
        self,
        venv: VecEnv,
        scorer,
        dictionary,
        config: ShapingConfig | None = None,
        image_provider: ImageProvider | None = None,
        pose_provider: PoseProvider | list[PoseProvider] | None = None,
        instruction: str | None = None,
    ) -> None:
        config = config if config is not None else ShapingConfig()
        if config.poe is not None:
            action_dim = int(np.prod(venv.action_space.shape))
            config = config.replace(poe=config.poe.replace(action_dim=action_dim))
        sub_envs = venv.envs if isinstance(venv, DummyVecEnv) else None
        default_images = default_image_provider(scorer)
        self.image_providers = _per_env(
            image_provider, lambda env: default_images, venv.num_envs, sub_envs, "image"
        )
        self.image_providers[0].check(venv.observation_space)
        self.pose_providers = None
        if config.poe is not None:
            self.pose_providers = _per_env(
                pose_provider, default_pose_provider, venv.num_envs, sub_envs, "pose"
            )
        if instruction is None:
            found = venv.get_attr("instruction", [0]) if _has_attr(venv, "instruction") else [None]
            instruction = found[0]
        self.shaping = EvoVLAShaping(scorer, dictionary, venv.num_envs, config, instruction)
        extra = {
            "stage": spaces.Discrete(dictionary.num_stages),
            "instruction": instruction_space(scorer.embed_dim),
        }
        if self.shaping.progress is not None:
            mem = self.shaping.progress.config
            extra.update(memory_spaces(mem.top_k, mem.dim))
        super().__init__(venv, observation_space=extend_space(venv.observation_space, extra))
        self._actions = np.zeros((self.num_envs, int(np.prod(venv.action_space.shape))))

    # ------------------------------------------------------------------ readers
    def _reader(self, observations: list, infos: list, terminal: np.ndarray | None):
        if self.pose_providers is None:
            return None
        return pose_reader(self.pose_providers, observations, infos, terminal)

    def _extra(self, out: dict | None) -> dict:
        n = self.num_envs
        extra = {
            "stage": self.shaping.stage.kappa.copy(),
            "instruction": np.repeat(self.shaping.instruction[None], n, axis=0),
        }
        if self.shaping.progress is not None:
            if out is None:
                context, mask = self.shaping.progress.empty_context()
            else:
                context, mask = out["memory"], out["memory_mask"]
            extra["memory"], extra["memory_mask"] = context.copy(), mask.astype(np.int8)
        return extra

    # ------------------------------------------------------------------ VecEnv API
    def reset(self):
        obs = self.venv.reset()
        n = self.num_envs
        infos = list(getattr(self.venv, "reset_infos", [{}] * n))
        per_env = [_env_obs(obs, i) for i in range(n)]
        self.shaping.observe_reset(np.ones(n, bool), self._reader(per_env, infos, None))
        return add_keys(obs, self._extra(None))

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.asarray(actions, dtype=np.float64).reshape(self.num_envs, -1)
        self.venv.step_async(actions)

    def step_wait(self):
        obs, rewards, dones, infos = self.venv.step_wait()
        n = self.num_envs
        dones = np.asarray(dones, dtype=bool)
        now = [_env_obs(obs, i) for i in range(n)]
        scored = [infos[i]["terminal_observation"] if dones[i] else now[i] for i in range(n)]
        images = np.stack([self.image_providers[i](scored[i], infos[i]) for i in range(n)])
        out = self.shaping.step(images, self._actions, rewards, self._reader(scored, infos, dones))
        extra = self._extra(out)
        if dones.any():
            # the keys as they were at the terminal step, then the reset envs' fresh ones
            terminal_extra = {k: v[dones] for k, v in extra.items()}
            # the reset envs' poses: their reset info (the step's info is the terminal one)
            reset_infos = list(getattr(self.venv, "reset_infos", infos))
            self.shaping.observe_reset(dones, self._reader(now, reset_infos, None))
            extra["stage"] = self.shaping.stage.kappa.copy()
            if self.shaping.progress is not None:
                extra["memory"][dones] = 0.0
                extra["memory_mask"][dones] = 0
        for i in range(n):
            infos[i].update(step_info(out, i, *STEP_INFO))
        for j, i in enumerate(np.flatnonzero(dones)):
            infos[i]["terminal_observation"] = add_keys(
                infos[i]["terminal_observation"], {k: v[j] for k, v in terminal_extra.items()}
            )
        return add_keys(obs, extra), out["reward"].astype(np.float32), dones, infos


def _per_env(given, default, n: int, sub_envs, what: str) -> list:
    """One provider per env: a list as given, a shared observation-reading provider, or one
    ``default(sub_env)`` each (bound to its DummyVecEnv sub-env; given ones already bound, e.g.
    to the simulator under a robot adapter, keep their env)."""
    if isinstance(given, list | tuple):
        if len(given) != n:
            raise MissingPoseError(f"got {len(given)} {what} providers for {n} envs; pass one each")
        providers = list(given)
    elif given is not None and given.reads_observation:
        return [given] * n
    elif given is not None:
        raise MissingPoseError(
            f"this {what} provider reads the simulator of one env: pass a list with one "
            f"provider per env, or None for each sub-env's default"
        )
    else:
        if sub_envs is None:
            if what == "image":
                return [default(None)] * n
            raise MissingPoseError(
                f"no {what} provider given and the VecEnv is not a DummyVecEnv: pass an "
                "observation-reading provider (e.g. ObservationPoseProvider.for_discoverse)"
            )
        providers = [default(env) for env in sub_envs]
    for provider, env in zip(providers, sub_envs or [None] * n, strict=True):
        if not provider.is_bound():
            if env is None:
                raise MissingPoseError(
                    f"the {what} provider reads the simulator, which only a DummyVecEnv exposes "
                    "in this process; use a DummyVecEnv or an observation-reading provider"
                )
            provider.bind(env)
    return providers


def _has_attr(venv: VecEnv, name: str) -> bool:
    try:
        venv.get_attr(name, [0])
    except AttributeError:
        return False
    return True
