"""Train SB3's PPO on any gymnasium env, with the EvoVLA shaping (``shape_env``) or without.

The built-in tasks' main job (:mod:`evovla_sb3.training.pipeline`) clones a scripted expert
and fine-tunes a VLA-style policy; an env of yours has neither, so this is the plain path a
researcher starts from: stable-baselines3's ``PPO`` on the env's own observation, its reward
either the env's (``shaped = false``) or the env's plus ``rho`` times the EvoVLA intrinsic reward
(SAR, POE, LHM, the exploration budget), from a stage dictionary and a calibrated evaluator
(``evovla stages discover --env``, ``evovla calibrate --env``). By default the policy sees the
env's observation only (``keep_observation``), so shaped and unshaped runs differ in the reward
alone.

Periodic evaluations (deterministic policy, held-out seeds ``eval_seed + i``, the env's own
success flag and return) go to ``report.json``, ``evaluations.npz`` (SB3 EvalCallback's layout)
and ``learning_curve.png``. The Hallucination Rate needs ground-truth stages: an env whose
adapter declares no ``stage_key`` reports it as NaN ("undefined"); one that does is measured on
the evaluation episodes of shaped runs (the tracker runs there).

Example::

    from evovla_sb3.training.env_training import EnvTrainConfig, train_env
    report = train_env(EnvTrainConfig(env_id="EvoVLA/SparsePusher-v0",
                                      dictionary="pusher.json", evaluator="pusher.pt",
                                      total_steps=20_000), out="runs/pusher_shaped")
    report["final"]["success_rate"]
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Annotated, Literal

import gymnasium as gym
import numpy as np
from pydantic import Field, model_validator

from evovla_sb3.fileio import atomic_savefig, atomic_write_text
from evovla_sb3.rewards.shaping import ShapingConfig
from evovla_sb3.settings import ConfigError, Settings

__all__ = ["EnvPPOSettings", "EnvTrainConfig", "make_env_factory", "train_env"]


class EnvPPOSettings(Settings):
    """SB3 ``PPO`` hyper-parameters of the any-env path (SB3's meanings and defaults, except
    ``n_steps`` 512 per env and a [64, 64] network).

    Attributes:
        learning_rate: Adam step size, in (0, 1).
        n_steps: steps per env per rollout, int in [8, 65536].
        batch_size: minibatch size, int in [2, 65536].
        n_epochs: passes over each rollout, int in [1, 100].
        gamma: discount in [0, 1].
        gae_lambda: GAE lambda in [0, 1].
        ent_coef: entropy bonus weight, finite >= 0.
        clip_range: PPO's clip, in (0, 1).
        net_arch: hidden layer widths of the actor and the critic, each in [1, 4096].
    """

    _what = "ppo"
    learning_rate: float = Field(3e-4, gt=0, lt=1, allow_inf_nan=False)
    n_steps: int = Field(512, ge=8, le=65536)
    batch_size: int = Field(64, ge=2, le=65536)
    n_epochs: int = Field(10, ge=1, le=100)
    gamma: float = Field(0.99, ge=0, le=1, allow_inf_nan=False)
    gae_lambda: float = Field(0.95, ge=0, le=1, allow_inf_nan=False)
    ent_coef: float = Field(0.0, ge=0, allow_inf_nan=False)
    clip_range: float = Field(0.2, gt=0, lt=1, allow_inf_nan=False)
    net_arch: list[Annotated[int, Field(ge=1, le=4096)]] = Field(default_factory=lambda: [64, 64])


class EnvTrainConfig(Settings):
    """What ``evovla train --env`` runs (module docstring).

    Attributes:
        env_id: gymnasium id with a registered EnvAdapter (``module:ID`` imports ``module``).
        shaped: add the EvoVLA intrinsic reward (needs ``dictionary`` and ``evaluator``).
        dictionary: stage dictionary JSON (``evovla stages discover --env``).
        evaluator: compact evaluator checkpoint (``evovla calibrate --env``).
        keep_observation: the policy sees only the env's observation (the shaping's ``stage``,
            ``instruction`` and ``memory`` keys are dropped), so shaped and unshaped runs
            differ in the reward alone; False gives the policy those keys too.
        total_steps: PPO environment steps, all envs together, int >= 0.
        n_envs: parallel envs, int in [1, 64].
        vec_env: ``"dummy"`` (one process) or ``"subproc"`` (one process per env).
        seed: seeds PPO, the envs and the shaping, int >= 0.
        eval_every: environment steps between evaluations, int >= 1 (also one at 0 and one
            at the end).
        eval_episodes: episodes per evaluation, int in [1, 1000].
        eval_seed: evaluation episode ``i`` resets with seed ``eval_seed + i`` (held out: keep it
            apart from training seeds), int >= 0.
        device: torch device of PPO (``cpu``, ``cuda``, ``auto``).
        ppo: :class:`EnvPPOSettings`.
        shaping: :class:`~evovla_sb3.rewards.shaping.ShapingConfig` (``rho``, SAR, POE, LHM).
    """

    _what = "env train config"
    env_id: str
    shaped: bool = True
    dictionary: str | None = None
    evaluator: str | None = None
    keep_observation: bool = True
    total_steps: int = Field(50_000, ge=0)
    n_envs: int = Field(4, ge=1, le=64)
    vec_env: Literal["dummy", "subproc"] = "dummy"
    seed: int = Field(0, ge=0)
    eval_every: int = Field(10_000, ge=1)
    eval_episodes: int = Field(20, ge=1, le=1000)
    eval_seed: int = Field(1_000_000, ge=0)
    device: str = "cpu"
    ppo: EnvPPOSettings = Field(default_factory=EnvPPOSettings)
    shaping: ShapingConfig = Field(default_factory=ShapingConfig)

    @model_validator(mode="after")
    def _shaping_inputs(self):
        if self.shaped and (self.dictionary is None or self.evaluator is None):
            raise ValueError(
                "shaped = true needs dictionary and evaluator files (--dictionary FILE "
                "--evaluator FILE), or set shaped = false for the env's own reward"
            )
        return self


class _BaseObservation(gym.ObservationWrapper):
    """Hands the policy the env's own observation, without the keys the shaping added."""

    def __init__(self, env: gym.Env, space: gym.Space, keys: tuple[str, ...] | None) -> None:
        super().__init__(env)
        self.observation_space, self._keys = space, keys

    def observation(self, obs):
        from evovla_sb3.wrappers.observation import BASE_KEY

        return obs[BASE_KEY] if self._keys is None else {k: obs[k] for k in self._keys}


class _GroundTruthStages(gym.Wrapper):
    """Copies the env's ground-truth stage flags to ``info["stage_complete"]`` (the key the
    evaluation-only :class:`~evovla_sb3.wrappers.monitor.HallucinationMonitor` reads)."""

    def __init__(self, env: gym.Env, key: str) -> None:
        super().__init__(env)
        self._key = key

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        if self._key not in info:
            raise KeyError(f"the EnvAdapter declares stage_key={self._key!r}, but info lacks it")
        return obs, reward, terminated, truncated, {**info, "stage_complete": info[self._key]}


def make_env_factory(config: EnvTrainConfig, rank: int, evaluation: bool = False):
    """A picklable-enough factory of one training (or evaluation) env: adapted, monitored and,
    for shaped runs, shaped (it loads the evaluator inside, so subprocesses load their own)."""

    def make() -> gym.Env:
        from stable_baselines3.common.monitor import Monitor

        from evovla_sb3.integrations.adapter import adapter_for, make_adapted_env

        adapter = adapter_for(config.env_id)
        env = make_adapted_env(config.env_id, adapter)
        env = Monitor(env, info_keywords=(adapter.success_key,))
        if not config.shaped:
            return env
        monitor = evaluation and adapter.stage_key is not None
        if monitor:
            env = _GroundTruthStages(env, adapter.stage_key)
        from evovla_sb3.rewards.compact import CompactEvaluator
        from evovla_sb3.stages.dictionary import load_dictionary
        from evovla_sb3.wrappers import shape_env

        space = env.observation_space
        keys = tuple(space.spaces) if isinstance(space, gym.spaces.Dict) else None
        shaping = config.shaping.replace(seed=config.shaping.seed + config.seed * 1000 + rank)
        env = shape_env(
            env,
            CompactEvaluator.load(config.evaluator),
            load_dictionary(config.dictionary),
            shaping,
            image_provider=adapter.image_provider(),
            pose_provider=adapter.info_pose_provider(),
            monitor=monitor,
        )
        return _BaseObservation(env, space, keys) if config.keep_observation else env

    return make


def _evaluate(model, env: gym.Env, config: EnvTrainConfig, adapter, step: int) -> dict:
    """``eval_episodes`` deterministic episodes on held-out seeds: success, return, length and
    the mean last-step value of the adapter's ``final_info_keys``."""
    successes, returns, lengths = [], [], []
    finals: dict[str, list[float]] = {k: [] for k in adapter.final_info_keys}
    for i in range(config.eval_episodes):
        obs, info = env.reset(seed=config.eval_seed + i)
        done = False
        while not done:
            action, _ = model.predict(obs, deterministic=True)
            obs, _, terminated, truncated, info = env.step(action)
            done = terminated or truncated
        episode = info["episode"]  # SB3's Monitor sits below the shaping: the env's own return
        successes.append(bool(info.get(adapter.success_key, False)))
        returns.append(float(episode["r"]))
        lengths.append(int(episode["l"]))
        for k in finals:
            finals[k].append(float(info[k]))
    return {
        "step": int(step),
        "episodes": config.eval_episodes,
        "success_rate": float(np.mean(successes)),
        "mean_return": float(np.mean(returns)),
        "episode_returns": returns,
        "episode_lengths": lengths,
        "successes": successes,
        **{f"final_{k}": float(np.mean(v)) for k, v in finals.items()},
    }


def train_env(config: EnvTrainConfig, out: str | Path, console=None) -> dict:
    """Train PPO as ``config`` says into the run folder ``out``; returns the report.

    Writes ``out/report.json`` (config, evaluations, final figures, HR, seconds),
    ``out/evaluations.npz``, ``out/learning_curve.png`` and ``out/model.zip`` (SB3's format).
    """
    from rich.console import Console
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

    from evovla_sb3.integrations.adapter import adapter_for
    from evovla_sb3.training.report import write_evaluations, write_report

    console = console or Console(stderr=True)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    adapter = adapter_for(config.env_id)
    for name in ("dictionary", "evaluator"):
        path = getattr(config, name)
        if config.shaped and not Path(path).is_file():
            raise ConfigError(f"{name} = {path!r}: no such file")
    start = time.perf_counter()
    factories = [make_env_factory(config, rank) for rank in range(config.n_envs)]
    venv = SubprocVecEnv(factories) if config.vec_env == "subproc" else DummyVecEnv(factories)
    venv.seed(config.seed)
    # the policy of a keep_observation run reads the env's own observation: evaluate it on the
    # plain env (no frames rendered, nothing scored) unless the tracker must run for HR
    measure_hr = config.shaped and adapter.stage_key is not None
    plain = config.keep_observation and not measure_hr
    eval_config = config.replace(shaped=False) if plain else config
    eval_env = make_env_factory(eval_config, rank=999, evaluation=True)()
    policy = (
        "MultiInputPolicy" if isinstance(venv.observation_space, gym.spaces.Dict) else "MlpPolicy"
    )
    ppo = config.ppo
    model = PPO(
        policy,
        venv,
        learning_rate=ppo.learning_rate,
        n_steps=ppo.n_steps,
        batch_size=ppo.batch_size,
        n_epochs=ppo.n_epochs,
        gamma=ppo.gamma,
        gae_lambda=ppo.gae_lambda,
        ent_coef=ppo.ent_coef,
        clip_range=ppo.clip_range,
        policy_kwargs={"net_arch": list(ppo.net_arch)},
        seed=config.seed,
        device=config.device,
        verbose=0,
    )
    evals = [_evaluate(model, eval_env, config, adapter, 0)]
    console.print(f"step 0: SR {evals[-1]['success_rate']:.0%}", highlight=False)

    class _Periodic(BaseCallback):
        def _on_step(self) -> bool:
            if self.num_timesteps - evals[-1]["step"] >= config.eval_every:
                evals.append(_evaluate(self.model, eval_env, config, adapter, self.num_timesteps))
                console.print(
                    f"step {self.num_timesteps}: SR {evals[-1]['success_rate']:.0%}",
                    highlight=False,
                )
            return True

    if config.total_steps:
        model.learn(config.total_steps, callback=_Periodic(), progress_bar=False)
    if evals[-1]["step"] != model.num_timesteps:
        evals.append(_evaluate(model, eval_env, config, adapter, model.num_timesteps))
    hr = _hallucination_rate(eval_env, adapter)
    venv.close()
    eval_env.close()
    model.save(out / "model.zip")
    report = {
        "env_id": config.env_id,
        "shaped": config.shaped,
        "config": config.to_dict(),
        "evaluations": evals,
        "final": evals[-1],
        "hallucination_rate": hr,
        "hallucination_rate_note": (
            "undefined: the env declares no ground-truth stages (EnvAdapter.stage_key)"
            if adapter.stage_key is None
            else "undefined: unshaped runs have no tracker"
            if not config.shaped
            else ""
        ),
        "seconds": round(time.perf_counter() - start, 1),
    }
    write_report(report, out)
    write_evaluations(evals, config.eval_episodes, out)
    plot_learning_curves({"this run": [evals]}, out / "learning_curve.png", config.env_id)
    atomic_write_text(out / "train_config.json", json.dumps(config.to_dict(), indent=1) + "\n")
    return report


def _hallucination_rate(eval_env: gym.Env, adapter) -> float:
    """HR of the evaluation episodes, NaN where it is undefined (no ground truth or tracker)."""
    if adapter.stage_key is None:
        return float("nan")
    from evovla_sb3.wrappers.monitor import HallucinationMonitor

    env = eval_env
    while isinstance(env, gym.Wrapper):
        if isinstance(env, HallucinationMonitor):
            return float(env.result().hr)
        env = env.env
    return float("nan")


def plot_learning_curves(
    runs: dict[str, list[list[dict]]], path: str | Path, title: str, key: str = "success_rate"
) -> Path:
    """Mean (line) and min-max band (shade) of ``key`` over the seeds of each labelled group."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 3.5))
    for label, seeds in runs.items():
        steps = sorted({e["step"] for evals in seeds for e in evals})
        table = np.array(
            [[next((e[key] for e in ev if e["step"] == s), np.nan) for s in steps] for ev in seeds]
        )
        mean = np.nanmean(table, axis=0)
        ax.plot(steps, mean, marker="o", label=f"{label} ({len(seeds)} seed(s))")
        if len(seeds) > 1:
            ax.fill_between(steps, np.nanmin(table, 0), np.nanmax(table, 0), alpha=0.2)
    ax.set_xlabel("environment steps")
    ax.set_ylabel(key.replace("_", " "))
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    atomic_savefig(fig, path, dpi=110)
    plt.close(fig)
    return Path(path)
