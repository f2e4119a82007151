"""Training configuration: one validated dataclass, loaded from TOML or JSON, baselines by name.

Every field has a documented range; :func:`load_config` refuses unknown keys and out-of-range
values before any work starts, naming the file, the key and the fix. ``baseline`` selects the
paper's comparison rows, all configs of the same code:

* ``evovla``: BC warm start, then DualValuePPO with the full shaping (SAR + POE + LHM);
* ``bc_ppo``: BC warm start, then PPO on the extrinsic reward only (the "OpenVLA-OFT" row: the
  same backbone without our shaping);
* ``ppo``: PPO from scratch on the extrinsic reward (no demonstrations).

``ablations`` (``no_hard_negatives``, ``no_smoothing``, ``no_memory``, ``no_poe``) apply to
``evovla`` (see :class:`~evovla_sb3.rewards.shaping.ShapingConfig`).

Example ``train.toml``::

    task = "stack"
    total_steps = 20000
    ablations = ["no_memory"]
    [ppo]
    learning_rate = 3e-4
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from evovla_sb3.envs import TASKS
from evovla_sb3.errors import EvoVLAError
from evovla_sb3.rewards.shaping import ABLATIONS

__all__ = ["BASELINES", "ConfigError", "PPOSettings", "TrainConfig", "load_config"]

BASELINES = ("evovla", "bc_ppo", "ppo")
HR_EVALUATORS = ("shipped", "run")


class ConfigError(EvoVLAError, ValueError):
    """A training config with an unknown key, a wrong type or an out-of-range value."""


@dataclass
class PPOSettings:
    """PPO hyperparameters (paper Table 7 where it gives them).

    Attributes:
        learning_rate: Adam step size, (0, 1) (paper 3e-4; default 1e-4: fine-tuning a clone,
            Adam moves every weight by about this much per update whatever the gradient's
            size, and 3e-4 undid the clone within 64 updates, docs/training.md).
        n_steps: rollout length per env, int >= 8.
        batch_size: minibatch size, int >= 8 (paper 256).
        n_epochs: optimization epochs per rollout, int >= 1.
        gamma: discount in (0, 1] (paper 0.995).
        gae_lambda: GAE lambda in [0, 1] (paper 0.95).
        clip_range: PPO clip in (0, 1) (paper 0.2).
        ent_coef: entropy weight >= 0 (paper 0.01).
        vf_coef: value-loss weight >= 0.
        max_grad_norm: gradient clip > 0 (paper 0.5).
        rho: intrinsic weight in the advantage, [0, 1] (paper 0.6; evovla only).
        anchor_coef: weight of the clone anchor, a KL-style penalty on the action chunk's
            distance from the BC policy's at the rollout observations, finite >= 0 (0: none,
            the paper's PPO; default 1: measured to hold the Stack clone where plain PPO lost
            it; :class:`~evovla_sb3.algos.DualValuePPO`). Acts only after a BC phase.
        critic_warmup_steps: PPO environment steps (all envs) during which only the critics
            learn from the policy's own rollouts, int >= 0 (0: none).
        trainable: which policy parameters PPO moves: ``"all"`` (the paper) or ``"heads"``
            (the features extractor stays as BC left it).
        normalize_advantage: whether each minibatch's advantages are scaled to zero mean and
            unit variance, bool (SB3's default, true). Normalized, a rollout without any reward
            (most of them, for a sparse task at a few episodes per rollout) moves the policy as
            far as one with a success; false keeps the advantages' size, measured no better
            than true from four Stack clones (docs/training.md).
    """

    learning_rate: float = 1e-4
    n_steps: int = 128
    batch_size: int = 256
    n_epochs: int = 4
    gamma: float = 0.995
    gae_lambda: float = 0.95
    clip_range: float = 0.2
    ent_coef: float = 0.01
    vf_coef: float = 0.5
    max_grad_norm: float = 0.5
    rho: float = 0.6
    anchor_coef: float = 1.0
    critic_warmup_steps: int = 0
    trainable: str = "all"
    normalize_advantage: bool = True


# (low, high, low inclusive, high inclusive) for each numeric field
_PPO_RANGES = {
    "learning_rate": (0, 1, False, False),
    "gamma": (0, 1, False, True),
    "gae_lambda": (0, 1, True, True),
    "clip_range": (0, 1, False, False),
    "ent_coef": (0, math.inf, True, False),
    "vf_coef": (0, math.inf, True, False),
    "max_grad_norm": (0, math.inf, False, False),
    "rho": (0, 1, True, True),
    "anchor_coef": (0, math.inf, True, False),
}
_PPO_INTS = {"n_steps": 8, "batch_size": 8, "n_epochs": 1, "critic_warmup_steps": 0}


@dataclass
class TrainConfig:
    """What ``evovla train`` runs. Defaults are the embedded main job (Stack, ~20 min on 2 cores).

    Attributes:
        task: CLI task name (stack, jujube_cup, block_bridge).
        baseline: one of :data:`BASELINES`.
        total_steps: PPO environment steps (all envs together), int >= 0.
        seed: seeds demos, evaluator, BC, PPO and evaluation, int >= 0.
        n_envs: parallel envs (DummyVecEnv), int >= 1.
        image_size: camera resolution for training, int in [16, 256].
        demos: scripted demonstrations collected for BC and calibration, int >= 1.
        calibrate_epochs: compact-evaluator training epochs, int >= 1.
        bc_epochs: behaviour-cloning epochs, int >= 0 (0 skips BC).
        bc_shift: random-shift augmentation of the camera images during BC, px, int in [0, 16]
            (0, the default: none; measured at 4 px on Stack with 20 demos, docs/training.md).
        bc_lr: Adam learning rate of behaviour cloning (and of its DAgger refits), (0, 1).
        dagger_rounds: DAgger rounds after BC, int >= 0 (0: BC on the demos alone; default 2,
            which keeps the main job within 20 minutes; 4 rounds, with the expert in half the
            steps of every round and 4 epochs per refit, took the Stack pixel clone from 16% to
            70% ensembled in 11 minutes of BC: ``configs/clone_dagger4.toml``,
            docs/training.md). Each round
            rolls the policy out (mixed with the scripted expert), labels every visited state
            with the expert's action (:mod:`evovla_sb3.data.dagger`) and refits BC on the
            demos plus every round so far. Needs the simulator: 0 for runs on a robot.
        dagger_episodes: episodes rolled out per DAgger round, int >= 1.
        dagger_beta: share of the expert's actions executed in round 1, in [0, 1].
        dagger_beta_decay: factor on that share per later round, in [0, 1] (default 1: the
            same share every round; halving it, 5 rounds collapsed the Stack clone to 0%).
        dagger_epochs: BC epochs over the aggregate after each round, int >= 1 (default 4: with 8
            the Stack BC phase took 16 min instead of 11, at the same success rate).
        dagger_noise: DART noise std on the executed translation/rotation during DAgger
            rollouts (normalized action units), in [0, 1].
        privileged: the privileged-state diagnostic (and fast research mode): the policy sees
            ``proprio`` + the object poses ``state`` through MLPs, no cameras
            (``allow_privileged=True``); baselines ``bc_ppo`` and ``ppo`` only (the shaping's
            scorer needs pixels).
        policy_velocities: whether the policy reads all 28 ``proprio`` entries (True) or only the
            14 pose entries (False; :data:`~evovla_sb3.policies.extractor.PROPRIO_POLICY_INDICES`);
            None (the default) picks what measured best for each mode (docs/training.md, "What
            the policy reads"): True with cameras, False in the privileged mode, where a clone
            that sees the velocities copies them and stalls. The observation keeps all 28.
        bc_log_std: Gaussian log-std set after BC, in [-5, 1] (DESIGN: about -2).
        critic_warmup_epochs: value-head regression epochs after BC, int >= 0.
        eval_episodes: final evaluation episodes, int >= 1 (held-out seeds).
        bc_eval_episodes: episodes of the BC-only evaluation before PPO, int >= 1 (the final
            evaluation's held-out seeds, so BC-only and final SR compare episode by episode).
        executor: how the action chunk is executed: ``"ensemble"`` (the default: temporal
            ensembling, ACT; :mod:`evovla_sb3.evaluation.executors`) or ``"first"`` (its first
            action alone). Evaluations and PPO's rollouts act with it; PPO's Gaussian is over
            the newest chunk's first action either way, and with the ensemble its sample takes
            that action's place in the mean (:class:`~evovla_sb3.wrappers.VecTemporalEnsemble`).
        dagger_executor: how DAgger's rollouts execute the learner's chunk, ``"first"`` (the
            default: the 72% Stack pixel clone was rolled out so) or ``"ensemble"`` (the 94%
            privileged clone's recipe, ``configs/privileged_clone.toml``).
        eval_every: PPO steps between periodic evaluations, int >= 0 (0: only at the end).
        periodic_eval_episodes: episodes per periodic evaluation, int >= 1.
        checkpoint_every: PPO steps between checkpoint bundles, int >= 0 (0: only at the end).
        max_episode_steps: episode cap override for training and evaluation envs, int >= 8, or
            None for the task's cap (400; 1000 for block_bridge). For smoke tests; the paper's
            numbers use the task caps.
        near_miss_episodes: near-miss episodes per perturbation kind for calibration, int >= 0.
        demos_dir: an existing demonstration folder of the task to use instead of collecting
            ``demos`` into the cache (None: collect; all of its demos are used).
        ablations: names from ``ABLATIONS`` applied to the shaping.
        backbone: policy image backbone name (see ``evovla_sb3.policies``).
        features_dim: width of the policy's fused trunk, int in [8, 4096].
        device: torch device for the policy, world models and memory ("cpu", "cuda", "auto").
        exploration_budget: the shaping's exploration budget per stage (evovla only), finite
            >= 0, or None for the paper's uncapped curiosity (the default 0.5 is
            :data:`~evovla_sb3.rewards.budget.DEFAULT_BUDGET`: the reward probes rank right
            with it on every task, docs/rewards.md).
        hr_evaluator: the scorer of the evaluations' Hallucination Rate: ``"run"`` (the
            default: the run's own evaluator, through its shaping; the baselines' through a
            probe of it) or ``"shipped"`` (the task's shipped compact evaluator for every
            method, so HR compares across baselines and ablations, as the studies in
            ``configs/studies`` set it; a second scorer pass per evaluation step: +25% of the
            evaluation time for evovla).
        freeze_memory: whether the LHM memory stops learning once BC is done, bool. Its context
            tokens are policy inputs; trained on online, they drift under the cloned policy
            (docs/training.md, "PPO from the clone"). The memory still gates r_prog.
        ppo: :class:`PPOSettings`.
    """

    task: str = "stack"
    baseline: str = "evovla"
    # sized for <= 20 min on 2 CPU cores from an empty cache (docs/cli.md, "evovla train": the
    # phases' wall times as measured; a failed 400-step evaluation batch of 4 episodes ~21 s)
    total_steps: int = 12288
    seed: int = 0
    n_envs: int = 4
    image_size: int = 64
    demos: int = 50
    calibrate_epochs: int = 6
    bc_epochs: int = 20
    bc_shift: int = 0
    bc_lr: float = 1e-3
    dagger_rounds: int = 2
    dagger_episodes: int = 12
    dagger_beta: float = 0.5
    dagger_beta_decay: float = 1.0
    dagger_epochs: int = 4
    dagger_noise: float = 0.0
    privileged: bool = False
    policy_velocities: bool | None = None
    bc_log_std: float = -2.0
    critic_warmup_epochs: int = 3
    eval_episodes: int = 50
    bc_eval_episodes: int = 50
    executor: str = "ensemble"
    dagger_executor: str = "first"
    eval_every: int = 4096
    periodic_eval_episodes: int = 4
    checkpoint_every: int = 4096
    max_episode_steps: int | None = None
    near_miss_episodes: int = 4
    demos_dir: str | None = None
    ablations: list[str] = field(default_factory=list)
    backbone: str = "cnn"
    features_dim: int = 256
    device: str = "cpu"
    freeze_memory: bool = True
    hr_evaluator: str = "run"
    exploration_budget: float | None = 0.5

    @property
    def reads_velocities(self) -> bool:
        """Whether the policy reads proprio's velocities: ``policy_velocities``, or when unset
        True with cameras and False in the privileged mode."""
        if self.policy_velocities is None:
            return not self.privileged
        return self.policy_velocities

    ppo: PPOSettings = field(default_factory=PPOSettings)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


_INTS = {
    "total_steps": (0, None),
    "seed": (0, None),
    "n_envs": (1, 64),
    "image_size": (16, 256),
    "demos": (1, None),
    "calibrate_epochs": (1, None),
    "bc_epochs": (0, None),
    "bc_shift": (0, 16),
    "critic_warmup_epochs": (0, None),
    "dagger_rounds": (0, None),
    "dagger_episodes": (1, None),
    "dagger_epochs": (1, None),
    "eval_episodes": (1, None),
    "bc_eval_episodes": (1, None),
    "eval_every": (0, None),
    "periodic_eval_episodes": (1, None),
    "checkpoint_every": (0, None),
    "near_miss_episodes": (0, None),
    "features_dim": (8, 4096),
}


_REALS = {
    "bc_lr": (0, 1, False, False),
    "dagger_beta": (0, 1, True, True),
    "dagger_beta_decay": (0, 1, True, True),
    "dagger_noise": (0, 1, True, True),
}


def _where(source: str | None, key: str) -> str:
    return f"{source}: {key}" if source else key


def _check_int(value, key, low, high, source):
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise ConfigError(f"{_where(source, key)} = {value!r} must be an integer")
    if value < low or (high is not None and value > high):
        rng = f">= {low}" if high is None else f"in [{low}, {high}]"
        raise ConfigError(f"{_where(source, key)} = {value} is out of range: must be {rng}")
    return int(value)


def _check_bool(value, key, source) -> bool:
    if not isinstance(value, bool):
        raise ConfigError(f"{_where(source, key)} = {value!r} must be true or false")
    return value


def _check_real(value, key, spec, source):
    low, high, low_in, high_in = spec
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or not math.isfinite(value):
        raise ConfigError(f"{_where(source, key)} = {value!r} must be a finite number")
    ok_low = value >= low if low_in else value > low
    ok_high = value <= high if high_in else value < high
    if not (ok_low and ok_high):
        lo, hi = ("[" if low_in else "(") + str(low), str(high) + ("]" if high_in else ")")
        raise ConfigError(f"{_where(source, key)} = {value} is out of range: must be in {lo}, {hi}")
    return float(value)


def _ppo(data: Any, source: str | None) -> PPOSettings:
    if not isinstance(data, dict):
        raise ConfigError(f"{_where(source, 'ppo')} must be a table of PPO settings")
    known = {f.name for f in dataclasses.fields(PPOSettings)}
    unknown = sorted(set(data) - known)
    if unknown:
        raise ConfigError(
            f"{_where(source, 'ppo')}: unknown key(s) {unknown}; valid keys: {sorted(known)}"
        )
    out = {}
    for key, value in data.items():
        name = f"ppo.{key}"
        if key in _PPO_INTS:
            out[key] = _check_int(value, name, _PPO_INTS[key], None, source)
        elif key == "trainable":
            from evovla_sb3.algos.dual_ppo import TRAINABLE

            if value not in TRAINABLE:
                raise ConfigError(
                    f"{_where(source, name)} = {value!r}; choose one of {', '.join(TRAINABLE)}"
                )
            out[key] = value
        elif key == "normalize_advantage":
            out[key] = _check_bool(value, name, source)
        else:
            out[key] = _check_real(value, name, _PPO_RANGES[key], source)
    return PPOSettings(**out)


def config_from_dict(data: dict, source: str | None = None) -> TrainConfig:
    """Validate ``data`` (as read from a file or built in code) into a :class:`TrainConfig`."""
    if not isinstance(data, dict):
        raise ConfigError(f"{source or 'config'} must hold a table of settings at its top level")
    known = {f.name for f in dataclasses.fields(TrainConfig)}
    unknown = sorted(set(data) - known)
    if unknown:
        raise ConfigError(
            f"{source or 'config'}: unknown key(s) {unknown}; valid keys: {sorted(known)}"
        )
    out: dict[str, Any] = {}
    for key, value in data.items():
        if key in _INTS:
            out[key] = _check_int(value, key, *_INTS[key], source)
        elif key == "bc_log_std":
            out[key] = _check_real(value, key, (-5, 1, True, True), source)
        elif key in _REALS:
            out[key] = _check_real(value, key, _REALS[key], source)
        elif key == "policy_velocities" and value is None:
            out[key] = None
        elif key in ("privileged", "policy_velocities", "freeze_memory"):
            out[key] = _check_bool(value, key, source)
        elif key == "ppo":
            out[key] = _ppo(value, source)
        elif key == "task":
            if value not in TASKS:
                raise ConfigError(
                    f"{_where(source, 'task')} = {value!r} is not a task; choose one of "
                    f"{', '.join(TASKS)}"
                )
            out[key] = value
        elif key == "baseline":
            if value not in BASELINES:
                raise ConfigError(
                    f"{_where(source, 'baseline')} = {value!r}; choose one of "
                    f"{', '.join(BASELINES)}"
                )
            out[key] = value
        elif key == "ablations":
            if not isinstance(value, list) or any(v not in ABLATIONS for v in value):
                raise ConfigError(
                    f"{_where(source, 'ablations')} = {value!r} must be a list of names from "
                    f"{', '.join(ABLATIONS)}"
                )
            out[key] = list(value)
        elif key == "exploration_budget":
            out[key] = (
                None
                if value is None
                else _check_real(value, key, (0, math.inf, True, False), source)
            )
        elif key == "max_episode_steps":
            out[key] = None if value is None else _check_int(value, key, 8, None, source)
        elif key == "demos_dir":
            if value is not None and (not isinstance(value, str) or not value):
                raise ConfigError(
                    f"{_where(source, key)} = {value!r} must be a folder path (or left out)"
                )
            out[key] = value
        elif key in ("executor", "dagger_executor"):
            from evovla_sb3.evaluation.executors import EXECUTORS

            if value not in EXECUTORS:
                raise ConfigError(
                    f"{_where(source, key)} = {value!r}; choose one of {', '.join(EXECUTORS)}"
                )
            out[key] = value
        elif key == "hr_evaluator":
            if value not in HR_EVALUATORS:
                raise ConfigError(
                    f"{_where(source, key)} = {value!r}; choose one of {', '.join(HR_EVALUATORS)}"
                )
            out[key] = value
        elif key in ("backbone", "device"):
            if not isinstance(value, str) or not value:
                raise ConfigError(f"{_where(source, key)} = {value!r} must be a non-empty string")
            out[key] = value
    cfg = TrainConfig(**out)
    if cfg.privileged and cfg.baseline == "evovla":
        raise ConfigError(
            f"{_where(source, 'privileged')} = true needs baseline 'bc_ppo' or 'ppo': the "
            "evovla shaping scores camera images, which the privileged-state policy has none of"
        )
    if cfg.ablations and cfg.baseline != "evovla":
        raise ConfigError(
            f"{_where(source, 'ablations')} apply to baseline 'evovla' only (got baseline "
            f"{cfg.baseline!r}); remove them or set baseline = 'evovla'"
        )
    return cfg


def load_config(path: str | Path) -> TrainConfig:
    """Read a TOML (``.toml``) or JSON (``.json``) training config, validated."""
    from evovla_sb3.configfile import read_mapping

    data = read_mapping(path, ConfigError, "config file")
    return config_from_dict(data, str(path))
