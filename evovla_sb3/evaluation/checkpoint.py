"""Evaluation of trained policies: batched seeded episodes, SR with a 95% interval, HR, stages.

:func:`evaluate_model` rolls an SB3 model out on a VecEnv built like its training envs
(:func:`evovla_sb3.training.envs.make_venv`), episode ``i`` from seed ``seed + i`` (the envs of
the VecEnv run episodes side by side, one batch at a time; an env whose episode ended idles
until its batch is done). Per step it counts the Hallucination Rate (DESIGN section 5): the
evaluator's score ``u`` of the active (discovered) stage against the ground-truth completion of
the stage the IoU map assigns it (``stage_map``; identity when none is given). With shaping in
the VecEnv the scores come from its infos; without (the baselines), a separate
:class:`~evovla_sb3.rewards.terms.StageTerm` probe scores the same frames. Ground truth
(``info["stage_complete"]``) is read here only: this is evaluation.

:func:`evaluate_bundle` is ``evovla eval --policy BUNDLE``: it rebuilds the bundle's env,
shaping and normalization and adds the training report's sample efficiency.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from evovla_sb3.errors import EvoVLAError
from evovla_sb3.evaluation.statistics import sample_efficiency, wilson
from evovla_sb3.rewards.hallucination import HallucinationMeter

__all__ = [
    "CheckpointEvalError",
    "PolicyEval",
    "evaluate_bundle",
    "evaluate_model",
]

#: held-out evaluation seeds start here (+ the run's seed): apart from demos and training envs
EVAL_SEED_OFFSET = 1_000_000


class CheckpointEvalError(EvoVLAError, ValueError):
    """A checkpoint evaluation request that does not fit the bundle (e.g. another task)."""


@dataclass
class PolicyEval:
    """Outcome of :func:`evaluate_model`; :meth:`to_json` holds every figure as plain JSON."""

    seed: int
    num_stages: int
    successes: list[bool] = field(default_factory=list)
    lengths: list[int] = field(default_factory=list)
    returns: list[float] = field(default_factory=list)
    stages_completed: list[int] = field(default_factory=list)
    stage_progress: list[float] = field(default_factory=list)
    hr: float = math.nan
    hr_above: int = 0
    hr_hallucinated: int = 0
    hr_steps: int = 0
    hr_stage_map: str = "identity"
    videos: list[str] = field(default_factory=list)

    @property
    def success_rate(self) -> float:
        return float(np.mean(self.successes)) if self.successes else 0.0

    def to_json(self) -> dict:
        lo, hi = wilson(int(sum(self.successes)), len(self.successes))
        return {
            "episodes": len(self.successes),
            "seed": self.seed,
            "num_stages": self.num_stages,
            "success_rate": self.success_rate,
            "success_rate_ci95": [lo, hi],
            "successes": [bool(s) for s in self.successes],
            "episode_lengths": self.lengths,
            "episode_returns": self.returns,
            "stages_completed": self.stages_completed,
            "stage_progress": self.stage_progress,
            "hr": None if math.isnan(self.hr) else self.hr,
            "hr_above_theta": self.hr_above,
            "hr_hallucinated": self.hr_hallucinated,
            "hr_steps": self.hr_steps,
            "hr_stage_map": self.hr_stage_map,
        }


class _StageProbe:
    """SAR scores of frames for a VecEnv without shaping (for the baselines' HR)."""

    def __init__(self, evaluator, dictionary, n: int, sar_config=None) -> None:
        from evovla_sb3.rewards.terms import StageTerm

        self.term = StageTerm(evaluator, dictionary, n, sar_config)
        self.views = ("image", "wrist_image")[: max(1, evaluator.num_views)]

    def step(self, obs: dict, infos: list, dones: np.ndarray):
        n = len(dones)
        frames = []
        for i in range(n):
            src = infos[i]["terminal_observation"] if dones[i] else {k: obs[k][i] for k in obs}
            frames.append(np.stack([np.asarray(src[k]) for k in self.views]))
        out = self.term.step(np.stack(frames))
        self.term.reset(np.asarray(dones, bool))
        return out["u_kappa"], out["kappa_scored"]


def _recorders(venv, video_dir) -> list:
    """One :class:`~evovla_sb3.evaluation.video.EpisodeRecorder` per env of ``venv``, or []."""
    if video_dir is None:
        return []
    from stable_baselines3.common.vec_env import DummyVecEnv

    from evovla_sb3.evaluation.video import EpisodeRecorder

    base = venv.unwrapped
    if not isinstance(base, DummyVecEnv):
        raise CheckpointEvalError(
            f"video_dir: recording renders each env in this process, which "
            f"{type(base).__name__} does not allow; evaluate on a DummyVecEnv"
        )
    return [EpisodeRecorder(video_dir) for _ in range(base.num_envs)]


def evaluate_model(
    model,
    venv,
    episodes: int,
    seed: int,
    stage_map: dict[int, int] | None = None,
    theta: float = 0.7,
    probe: tuple | None = None,
    deterministic: bool = True,
    on_episode=None,
    executor: str = "first",
    score: bool = True,
    video_dir: str | Path | None = None,
) -> PolicyEval:
    """Roll ``model`` out for ``episodes`` seeded episodes on ``venv``; SR, HR, stage progress.

    Args:
        model: an SB3 model (``predict``) trained on ``venv``'s observation space.
        venv: the VecEnv (see :func:`evovla_sb3.training.envs.make_venv`); it is reset here.
        episodes: number of episodes, int >= 1; episode ``i`` uses seed ``seed + i``.
        seed: first seed (use held-out seeds: demos and training use others).
        stage_map: discovered -> ground-truth stage index for HR (None: identity).
        theta: HR's high-score threshold (paper 0.7).
        probe: ``(evaluator, dictionary, sar_config)`` for a VecEnv without shaping (HR from a
            separate StageTerm); None reads the shaping's infos.
        deterministic: act with the Gaussian's mean (True) or sample.
        on_episode: optional callback ``(result_so_far)`` after each finished episode.
        executor: how the action chunk is executed (:mod:`evovla_sb3.evaluation.executors`):
            ``"first"`` (the chunk's first action, what PPO trains) or ``"ensemble"``
            (temporal ensembling, deterministic).
        score: measure the Hallucination Rate (False for envs without cameras: HR is then
            reported undefined, with no step above theta).
        video_dir: when given, both cameras of every episode as MP4s there
            (``episode_seed<k>_third_person.mp4``, ``..._wrist.mp4``; :attr:`PolicyEval.videos`);
            needs a DummyVecEnv of our envs underneath.

    Episode returns (:attr:`PolicyEval.returns`) sum the extrinsic reward (the task's; with
    shaping, ``info["reward_extrinsic"]``).
    """
    from evovla_sb3.evaluation.executors import make_executor

    if episodes < 1:
        raise CheckpointEvalError(f"episodes={episodes} must be >= 1")
    n = venv.num_envs
    meter = HallucinationMeter(theta)
    num_stages = None
    result = PolicyEval(
        seed=seed, num_stages=0, hr_stage_map="identity" if not stage_map else "iou"
    )
    finals = []
    stage_probe = None if probe is None else _StageProbe(probe[0], probe[1], n, probe[2])
    kwargs = {"deterministic": deterministic} if executor == "first" else {}
    act = make_executor(executor, model, **kwargs)
    recorders = _recorders(venv, video_dir)
    for start in range(0, episodes, n):
        active = np.arange(n) < min(n, episodes - start)
        venv.seed(seed + start)
        obs = venv.reset()
        finished = np.zeros(n, bool)
        length = np.zeros(n, int)
        returns = np.zeros(n)
        act.reset(n)
        for i in np.flatnonzero(active) if recorders else ():
            recorders[i].clear()
            recorders[i].capture(venv.unwrapped.envs[i])
        while not finished[active].all():
            obs, rewards, dones, infos = venv.step(act(obs))
            dones = np.asarray(dones, bool)
            act.episode_done(dones)
            counting = active & ~finished
            for i in np.flatnonzero(counting):
                returns[i] += float(infos[i].get("reward_extrinsic", rewards[i]))
                if recorders and not dones[i]:  # a done env has already reset
                    recorders[i].capture(venv.unwrapped.envs[i])
            if not score:  # no camera to score (the privileged-state policy): HR undefined
                u, k_scored = np.zeros(n), np.zeros(n, int)
            elif stage_probe is not None:
                u, k_scored = stage_probe.step(obs, infos, dones)
            else:
                u = np.array([float(info["stage_score"]) for info in infos])
                k_scored = np.array([int(info["stage_scored"]) for info in infos])
            completed, counted = np.zeros(n, bool), counting.copy()
            for i in range(n):
                complete = np.asarray(infos[i]["stage_complete"], bool)
                num_stages = len(complete)
                gt = int(k_scored[i]) if not stage_map else stage_map.get(int(k_scored[i]))
                if gt is None or gt >= len(complete):
                    counted[i] = False
                else:
                    completed[i] = bool(complete[gt])
            meter.update(np.clip(u, 0.0, 1.0), completed, counted)
            length[counting] += 1
            for i in np.flatnonzero(dones & counting):
                finished[i] = True
                complete = np.asarray(infos[i]["stage_complete"], bool)
                finals.append(complete)
                result.successes.append(bool(infos[i]["is_success"]))
                result.lengths.append(int(length[i]))
                result.returns.append(float(returns[i]))
                if recorders:
                    stem = f"episode_seed{seed + start + i}"
                    result.videos += [str(p) for p in recorders[i].save(stem)]
                result.stages_completed.append(int(complete.sum()))
                if on_episode is not None:
                    on_episode(result)
    hr = meter.result()
    result.num_stages = int(num_stages or 0)
    result.stage_progress = [float(v) for v in np.mean(finals, axis=0)] if finals else []
    result.hr, result.hr_above = hr.hr, hr.above
    result.hr_hallucinated, result.hr_steps = hr.hallucinated, hr.steps
    return result


def evaluate_bundle(
    path: str | Path,
    task: str,
    episodes: int,
    seed: int,
    on_episode=None,
    source=None,
    other_task: bool = False,
    executor: str | None = None,
    video_dir: str | Path | None = None,
    trust_pickle: bool = False,
) -> tuple[dict, PolicyEval]:
    """Evaluate a checkpoint bundle on ``task``: ``(json dict, PolicyEval)``.

    ``executor`` (``first`` or ``ensemble``) defaults to the one the bundle was trained and
    evaluated with (its config's ``executor``).

    ``source`` (an :class:`~evovla_sb3.training.envs.EnvSource`) runs it on other envs than our
    simulator (a robot, one env); ``other_task`` allows a task the bundle was not trained on (the
    unseen-task protocol's "before" figure: the bundle's own dictionary, normalization and HR
    stage map, of its own task). ``video_dir``: MP4s of both cameras per episode there.
    ``trust_pickle``: load a bundle whose files need unpickling (the user trusts it).

    Raises:
        BundleError: ``path`` is not a bundle, or one that needs unpickling (without
            ``trust_pickle``).
        CheckpointEvalError: the bundle was trained on another task (and not ``other_task``).
    """
    from evovla_sb3.training.bundle import load_bundle, restore_shaping
    from evovla_sb3.training.envs import make_venv, shaping_of

    bundle = load_bundle(path, trust_pickle)
    if bundle.task != task and not other_task:
        raise CheckpointEvalError(
            f"{path} is a checkpoint for task {bundle.task!r}, not {task!r}; pass --task "
            f"{bundle.task} or a bundle trained on {task}"
        )
    cfg = bundle.config
    executor = executor or cfg.executor
    evaluator, dictionary = bundle.load_evaluator(), bundle.load_dictionary()
    venv = make_venv(
        task,
        1 if source is not None else min(episodes, cfg.n_envs),
        cfg.image_size,
        bundle.stats,
        bundle.shaping_config,
        evaluator,
        dictionary,
        cfg.max_episode_steps,
        source,
        privileged=getattr(cfg, "privileged", False),
    )
    try:
        restore_shaping(shaping_of(venv), bundle.shaping_state(), episodes=False)
        model = bundle.load_model(device="cpu")
        stage_map = {int(k): int(v) for k, v in (bundle.meta.get("hr_stage_map") or {}).items()}
        probe = None
        privileged = getattr(cfg, "privileged", False)
        if bundle.shaping_config is None and not privileged:
            from evovla_sb3.rewards.sar import SARConfig

            probe = (evaluator, dictionary, SARConfig())
        result = evaluate_model(
            model,
            venv,
            episodes,
            seed,
            stage_map or None,
            probe=probe,
            on_episode=on_episode,
            executor=executor,
            score=not privileged,
            video_dir=video_dir,
        )
    finally:
        venv.close()
    out = {
        "task": task,
        "policy": str(path),
        "baseline": cfg.baseline,
        "step": bundle.step,
        "executor": executor,
        **result.to_json(),
        "videos": result.videos,
        "sample_efficiency": sample_efficiency(bundle.history.get("evals", []), bundle.step),
    }
    return out, result
