"""``evovla deploy``: run a checkpoint on a robot under the safety monitor, and the unseen-task
protocol (demos -> dictionary -> evaluator -> BC -> PPO on the robot).

:func:`deploy_checkpoint` builds one :class:`~evovla_sb3.deploy.env.RobotEnv` around the robot
(safety monitor, AprilTag watchdog, recorder, intervention log), puts the checkpoint's training
stack on it (normalization, shaping with POE reading the tags, the policy) and runs seeded
episodes: SR with its 95% interval, HR where the robot knows ground truth, per-stage progress,
the stop reasons, the intervention counts and the videos.

:func:`finetune_on_robot` is the paper's protocol for a task the checkpoint has not seen: the
"before" deployment, then ``evovla train``'s pipeline with the robot as its env source
(demonstrations of the new task, offline stage discovery, evaluator calibration, BC starting
from the checkpoint's weights, PPO through the monitor), then the "after" figures. In simulation
the demonstrations come from the scripted expert; on a real robot pass teleoperated ones
(``demos_dir``, a folder in our Minari layout, see docs/data.md).
"""

from __future__ import annotations

import importlib
import time
from dataclasses import dataclass, field
from pathlib import Path

from rich.console import Console

from evovla_sb3.deploy.safety import SafetyLimits, SafetyMonitor
from evovla_sb3.envs import env_id
from evovla_sb3.errors import EvoVLAError
from evovla_sb3.evaluation.checkpoint import EVAL_SEED_OFFSET
from evovla_sb3.fileio import atomic_savefig

__all__ = ["DeployError", "DeploySettings", "deploy_checkpoint", "finetune_on_robot", "make_robot"]


class DeployError(EvoVLAError, ValueError):
    """A deployment request that cannot run (unknown robot, tags on a robot without them...)."""


@dataclass
class DeploySettings:
    """How to deploy.

    Attributes:
        robot: ``sim`` (our simulator) or ``module:Class`` of your :class:`Robot` subclass,
            built as ``Class(task=, image_size=, tag_scene=, seed=)``.
        episodes: episodes to run, int >= 1.
        seed: first episode's seed offset; episode ``i`` resets with ``EVAL_SEED_OFFSET + seed
            + i`` (held out from demos and training, the same seeds as ``evovla train``'s
            final evaluation).
        record: folder for videos (``episode_<k>_{third_person,wrist}.mp4``), or None.
        log: the intervention log (JSON lines); None: ``record/interventions.jsonl`` when
            recording, else no file (the counts are still reported).
        tags: give POE its object poses from AprilTags on a tag camera (``sim`` adds them to the
            scene) and watch for lost tags; False reads the simulator's poses.
        occlude_tags_at: in simulation, block the tag camera from this step of every episode
            (exercises the watchdog), or None.
        limits: the safety limits.
        video_size: recorded frame size, px (16-aligned).
        trust_pickle: load a checkpoint whose files need unpickling (the user trusts it;
            ``--trust-pickle``).
    """

    robot: str = "sim"
    episodes: int = 10
    seed: int = 0
    record: Path | None = None
    log: Path | None = None
    tags: bool = True
    occlude_tags_at: int | None = None
    limits: SafetyLimits = field(default_factory=SafetyLimits)
    video_size: tuple[int, int] = (256, 256)
    trust_pickle: bool = False

    def __post_init__(self) -> None:
        if self.episodes < 1:
            raise DeployError(f"episodes={self.episodes}: must be >= 1")
        if self.occlude_tags_at is not None and (self.occlude_tags_at < 0 or not self.tags):
            raise DeployError(
                f"occlude_tags_at={self.occlude_tags_at} needs tags=True and a step >= 0"
            )
        if self.log is None and self.record is not None:
            self.log = Path(self.record) / "interventions.jsonl"


def robot_class(spec: str) -> type:
    """The :class:`Robot` class named by ``spec``: ``sim`` or an import path ``module:Class``."""
    from evovla_sb3.deploy.robot import Robot, SimRobot

    if spec == "sim":
        return SimRobot
    module, _, name = spec.partition(":")
    try:
        cls = getattr(importlib.import_module(module), name)
    except (ImportError, AttributeError, ValueError) as err:
        raise DeployError(
            f"--robot {spec!r}: not 'sim' and not an importable 'module:Class' ({err}); write a "
            "Robot subclass (evovla_sb3.deploy.robot) and pass its import path"
        ) from None
    if not (isinstance(cls, type) and issubclass(cls, Robot)):
        raise DeployError(f"--robot {spec!r} is not a subclass of evovla_sb3.deploy.robot.Robot")
    return cls


def make_robot(spec: str, task: str, image_size: int, tag_scene=None, seed: int = 0):
    """The robot named by ``spec`` (see :func:`robot_class`), built for ``task``."""
    return robot_class(spec)(task=task, image_size=image_size, tag_scene=tag_scene, seed=seed)


def finetune_config(
    bundle, task: str, steps: int, episodes: int, base=None, demos_dir=None, robot: str = "sim"
):
    """The fine-tuning run's validated TrainConfig: ``base``'s fields (None: the defaults) with
    what the protocol fixes: the task, ``steps`` PPO steps, one env (one robot), the bundle's
    policy architecture (BC starts from its weights), ``episodes`` final episodes, no DAgger.
    A robot other than ``sim`` needs ``demos_dir`` (demonstrations recorded on it)."""
    from evovla_sb3.training.checkpoints import POLICY_FIELDS
    from evovla_sb3.training.config import TrainConfig, config_from_dict

    theirs = bundle.config.to_dict()
    data = (base or TrainConfig()).to_dict()
    data.update({key: theirs[key] for key in POLICY_FIELDS})
    # no DAgger: a robot has no scripted expert to label what the policy visits
    data.update(
        task=task, total_steps=int(steps), n_envs=1, eval_episodes=int(episodes), dagger_rounds=0
    )
    if demos_dir is not None:
        data["demos_dir"] = str(demos_dir)
    if robot != "sim" and data.get("demos_dir") is None:
        raise DeployError(
            f"--robot {robot} --finetune-steps: the new task's demonstrations must come from "
            "that robot (teleoperation); record them in our Minari layout and pass --demos DIR"
        )
    return config_from_dict(data, "the fine-tuning config + evovla deploy")


class _RobotSource:
    """The robot envs of one deployment: an EnvSource factory that keeps what they report."""

    def __init__(self, settings: DeploySettings, task: str, image_size: int, record: bool):
        from evovla_sb3.deploy.env import InterventionLog

        self.settings, self.task, self.image_size = settings, task, image_size
        self.record = record and settings.record is not None
        self.log = InterventionLog(settings.log)  # counts always; a file when settings.log
        self.envs = []
        self._providers = []  # POE's, one per env made, in order
        self._tags = []  # the tag providers among them (detection counts)
        self._served = 0

    def make_env(self, max_episode_steps):
        from evovla_sb3.deploy.env import RobotEnv
        from evovla_sb3.deploy.provider import AprilTagPoseProvider
        from evovla_sb3.deploy.robot import SimRobot
        from evovla_sb3.deploy.sim_tags import TagScene
        from evovla_sb3.deploy.tags import AprilTagPoseEstimator
        from evovla_sb3.envs import TASKS
        from evovla_sb3.evaluation.video import EpisodeRecorder
        from evovla_sb3.wrappers.providers import DiscoversePoseProvider

        s = self.settings
        scene = TagScene() if s.tags and s.robot == "sim" else None
        robot = make_robot(s.robot, self.task, self.image_size, scene, seed=s.seed)
        tags = None
        if s.tags:
            config = getattr(robot, "tag_config", None) or (scene.config() if scene else None)
            if config is None:
                raise DeployError(
                    f"--robot {s.robot}: tags are on but the robot has no tag_config (a "
                    "TagConfig: camera intrinsics, extrinsics, tags); set it or pass --no-tags"
                )
            tags = AprilTagPoseProvider.for_robot_env(AprilTagPoseEstimator(config))
            self._providers.append(tags)
            self._tags.append(tags)
        elif isinstance(robot, SimRobot):  # POE reads the simulator's true poses
            self._providers.append(DiscoversePoseProvider(robot.env))
        else:
            raise DeployError(
                f"--robot {s.robot} with --no-tags: POE needs object poses and only the "
                "simulator knows them without tags; give the robot a tag_config and use --tags"
            )
        recorder = None
        if self.record:
            recorder = EpisodeRecorder(Path(s.record) / "videos", size=s.video_size)
        on_step = None
        if s.occlude_tags_at is not None:
            at = s.occlude_tags_at

            def on_step(env, step):
                env.robot.occlude_tags(step >= at)

        env = RobotEnv(
            robot,
            SafetyMonitor(s.limits),
            tags=tags,
            max_episode_steps=max_episode_steps or TASKS[self.task][2],
            recorder=recorder,
            log=self.log,
            on_step=on_step,
        )
        self.envs.append(env)
        return env

    def pose_provider(self):
        # make_venv makes its envs, then asks for one provider per env, in the same order: the
        # k-th request gets the k-th env's provider (one detection per frame serves both)
        provider = self._providers[self._served]
        self._served += 1
        return provider

    def env_source(self):
        from evovla_sb3.deploy.sim_tags import TagScene
        from evovla_sb3.training.envs import EnvSource

        # the simulated robot's demonstrations are rendered in its scene (tags on the cubes)
        edits = (TagScene(),) if self.settings.tags and self.settings.robot == "sim" else ()
        return EnvSource(self.make_env, self.pose_provider, edits)

    def summary(self) -> dict:
        stops = [reason for env in self.envs for reason in env.stops]
        kinds = {}
        for reason in stops:
            kind = reason.split(":")[0]
            kinds[kind] = kinds.get(kind, 0) + 1
        return {
            "robot": self.settings.robot,
            "tags": self.settings.tags,
            "stops": stops,
            "stop_counts": kinds,
            "interventions": dict(self.log.counts),
            "intervention_log": str(self.log.path) if self.log.path is not None else None,
            "videos": [v for env in self.envs for v in env.videos],
            "tag_detections": sum(p.detections for p in self._tags),
            "tag_lost_requests": sum(p.lost for p in self._tags),
        }


def deploy_checkpoint(
    checkpoint: str | Path,
    task: str,
    settings: DeploySettings,
    console: Console | None = None,
    record: bool = True,
) -> dict:
    """Run ``checkpoint`` (a bundle) on ``settings.robot`` for ``task``; returns the report."""
    from evovla_sb3.evaluation.checkpoint import evaluate_bundle
    from evovla_sb3.training.bundle import load_bundle
    from evovla_sb3.training.pipeline import _progress

    console = console or Console(stderr=True)
    bundle = load_bundle(checkpoint, settings.trust_pickle)
    env_id(task)  # UnknownTaskError names the tasks; any task: the bundle's or an unseen one
    source = _RobotSource(settings, task, bundle.config.image_size, record)
    t0 = time.perf_counter()
    with _progress(console) as progress:
        bar = progress.add_task(f"deploy {task} ({settings.robot})", total=settings.episodes)
        out, _ = evaluate_bundle(
            checkpoint,
            task,
            settings.episodes,
            EVAL_SEED_OFFSET + settings.seed,
            on_episode=lambda res: progress.update(bar, advance=1),
            source=source.env_source(),
            other_task=True,
            trust_pickle=settings.trust_pickle,
        )
    out.pop("sample_efficiency", None)
    return {
        **out,
        "checkpoint_task": bundle.task,
        **source.summary(),
        "wall_s": round(time.perf_counter() - t0, 1),
    }


def finetune_on_robot(
    checkpoint: str | Path,
    task: str,
    steps: int,
    out: str | Path,
    settings: DeploySettings,
    config=None,
    cache: str | Path | None = None,
    console: Console | None = None,
) -> dict:
    """The unseen-task protocol on the robot; returns ``{"before", "after", "training"}``.

    Args:
        checkpoint: the bundle to start from (trained on another task, or the same).
        task: the task to learn on the robot.
        steps: PPO steps on the robot, int >= 1.
        out: the fine-tuning run's folder (``evovla train``'s layout: bundles, report, plots).
        settings: the deployment settings (the same for both evaluations and the training).
        config: the training's TrainConfig from :func:`finetune_config` (None: built from the
            defaults there).
        cache: the cache for the new task's demos, dictionary and evaluator.
    """
    from evovla_sb3.training.bundle import load_bundle
    from evovla_sb3.training.pipeline import run_training

    if steps < 1:
        raise DeployError(f"finetune steps={steps}: must be >= 1")
    console = console or Console(stderr=True)
    bundle = load_bundle(checkpoint, settings.trust_pickle)
    env_id(task)
    theirs = bundle.config
    config = config or finetune_config(bundle, task, steps, settings.episodes, robot=settings.robot)
    console.print(f"[bold]before[/]: {checkpoint} (trained on {bundle.task}) on {task}")
    before = deploy_checkpoint(checkpoint, task, settings, console, record=False)
    console.print(f"before: SR {before['success_rate']:.0%}; fine-tuning {steps} steps")
    source = _RobotSource(settings, task, theirs.image_size, record=False)
    t0 = time.perf_counter()
    report = run_training(
        config,
        out,
        cache,
        console=console,
        source=source.env_source(),
        init_from=checkpoint,
        trust_pickle=settings.trust_pickle,
    )
    training = {
        "wall_s": round(time.perf_counter() - t0, 1),
        "report": str(Path(out) / "report.json"),
        "phases_s": report["wall_time_s"],
        "demos": config.demos_dir or f"{config.demos} scripted-expert demos (simulation)",
        **source.summary(),
    }
    after = report["final"]
    if settings.record is not None:  # the fine-tuned policy on video (the same seeds)
        after = deploy_checkpoint(Path(out) / "final", task, settings, console)
    figure = write_stage_figure(before, after, Path(out) / "finetune_stages.png", task)
    return {"task": task, "checkpoint": str(checkpoint), "steps": int(steps), "before": before,
            "after": after, "training": training, "figure": str(figure)}  # fmt: skip


def write_stage_figure(before: dict, after: dict, path: Path, task: str) -> Path:
    """Bar chart of the fraction of episodes past each ground-truth stage, before and after."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    fig, ax = plt.subplots(figsize=(8, 3.2))
    for shift, label, result in ((-0.2, "before", before), (0.2, "after", after)):
        progress = result["stage_progress"]
        sr = result["success_rate"]
        ax.bar(np.arange(len(progress)) + shift, progress, 0.4, label=f"{label} (SR {sr:.0%})")
    ax.set_xticks(np.arange(len(before["stage_progress"])))
    ax.set_xlabel("ground-truth stage")
    ax.set_ylabel("episodes past it")
    ax.set_ylim(0, 1)
    ax.set_title(f"{task}: fine-tuning on the robot")
    ax.legend()
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_savefig(fig, path, dpi=100)
    plt.close(fig)
    return path
