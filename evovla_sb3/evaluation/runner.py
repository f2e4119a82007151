"""Evaluation runner: roll a policy out on a task for N seeded episodes and summarize.

Episode ``i`` resets the env with seed ``seed + i``, so two runs with the same arguments are
identical and disjoint seed ranges give held-out initial conditions. Ground-truth stages are read
from ``info`` here, which is what they exist for (evaluation only).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from evovla_sb3.envs import make_env
from evovla_sb3.evaluation.policies import make_policy
from evovla_sb3.evaluation.video import EpisodeRecorder


@dataclass
class EpisodeResult:
    """Outcome of one episode."""

    seed: int
    success: bool
    length: int
    stages_completed: int
    episode_return: float
    unstable: int


@dataclass
class EvalSummary:
    """Outcome of an evaluation run; :meth:`to_json` is what ``evovla eval --json`` prints."""

    task: str
    policy: str
    seed: int
    num_stages: int
    episodes: list[EpisodeResult] = field(default_factory=list)
    videos: list[str] = field(default_factory=list)

    @property
    def success_rate(self) -> float:
        return float(np.mean([e.success for e in self.episodes])) if self.episodes else 0.0

    def to_json(self) -> dict:
        return {
            "task": self.task,
            "policy": self.policy,
            "seed": self.seed,
            "episodes": len(self.episodes),
            "num_stages": self.num_stages,
            "success_rate": self.success_rate,
            "successes": [e.success for e in self.episodes],
            "episode_lengths": [e.length for e in self.episodes],
            "stages_completed": [e.stages_completed for e in self.episodes],
            "returns": [e.episode_return for e in self.episodes],
            "unstable_episodes": sum(e.unstable > 0 for e in self.episodes),
            "videos": self.videos,
            "per_episode": [asdict(e) for e in self.episodes],
        }


def run_episode(env, policy, seed: int, recorder: EpisodeRecorder | None = None) -> EpisodeResult:
    """Roll ``policy`` out on ``env`` from ``env.reset(seed=seed)`` until it ends."""
    obs, info = env.reset(seed=seed)
    policy.reset(env, seed)
    total, length, unstable = 0.0, 0, 0
    if recorder is not None:
        recorder.capture(env)
    while True:
        obs, reward, terminated, truncated, info = env.step(policy.act(obs))
        total += float(reward)
        length += 1
        unstable = max(unstable, int(info["unstable"]))
        if recorder is not None:
            recorder.capture(env)
        if terminated or truncated:
            break
    return EpisodeResult(
        seed=seed,
        success=bool(info["is_success"]),
        length=length,
        stages_completed=int(info["stage_complete"].sum()),
        episode_return=total,
        unstable=unstable,
    )


def evaluate(
    task: str,
    policy: str,
    episodes: int,
    seed: int = 0,
    video_dir: str | Path | None = None,
    console: Console | None = None,
    obs_mode: str = "state",
) -> EvalSummary:
    """Evaluate a reference policy (``expert``, ``random``, ``idle``) on a task.

    Args:
        task: CLI task name (``stack``, ``jujube_cup``, ``block_bridge``).
        policy: policy name.
        episodes: number of episodes (>= 1); episode ``i`` uses seed ``seed + i``.
        seed: first seed.
        video_dir: when given, MP4s of both cameras per episode are written there.
        console: where the progress bar goes (a stderr console by default).
        obs_mode: observation mode of the env (the reference policies need none of the pixels).
    """
    pol = make_policy(policy)
    env = make_env(task, obs_mode=obs_mode)
    summary = EvalSummary(task, policy, seed, env.unwrapped.num_stages)
    recorder = EpisodeRecorder(video_dir) if video_dir is not None else None
    console = console or Console(stderr=True)
    columns = (
        TextColumn(f"[bold]{task}[/] {policy}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("SR {task.fields[sr]:.0%}"),
        TimeElapsedColumn(),
    )
    try:
        with Progress(*columns, console=console, transient=False) as progress:
            bar = progress.add_task("episodes", total=episodes, sr=0.0)
            for i in range(episodes):
                result = run_episode(env, pol, seed + i, recorder)
                summary.episodes.append(result)
                if recorder is not None:
                    stem = f"{task}_{policy}_seed{seed + i}"
                    summary.videos += [str(p) for p in recorder.save(stem)]
                progress.update(bar, advance=1, sr=summary.success_rate)
    finally:
        env.close()
    return summary
