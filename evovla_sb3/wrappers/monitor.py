"""HallucinationMonitor: the evaluation-only Hallucination Rate of a shaped env, as a wrapper."""

from __future__ import annotations

import gymnasium as gym
import numpy as np

from evovla_sb3.rewards.hallucination import HallucinationMeter, HRResult

__all__ = ["HallucinationMonitor"]


class HallucinationMonitor(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Counts steps whose active stage scores above theta without being truly complete.

    Reads ``info["stage_scored"]`` and ``info["stage_score"]`` from a :class:`StageAlignedReward`
    below it and the ground-truth ``info["stage_complete"]`` of our tasks (evaluation only:
    never train on it). A discovered stage is judged by the ground-truth stage the IoU map
    assigns it (:func:`evovla_sb3.stages.recall.stage_recall`'s ``stage_map``); steps of a stage
    the map leaves out are not counted. Adds ``info["hallucinated"]`` (this step) and exposes
    :meth:`result` (HR over every step since construction or :meth:`clear`).

    Args:
        env: a shaped env over one of our tasks.
        stage_map: discovered stage index -> ground-truth stage index (default: identity, for a
            dictionary whose stages are the ground-truth ones).
        theta: the "high score" threshold in [0, 1) (paper: 0.7).

    Example:
        >>> env = HallucinationMonitor(StageAlignedReward(make_env("stack", obs_mode="both"),
        ...                            scorer, dictionary), stage_map=recall.stage_map)
        >>> # ... run episodes ...
        >>> env.result().hr  # NaN when no step scored above theta
    """

    def __init__(
        self, env: gym.Env, stage_map: dict[int, int] | None = None, theta: float = 0.7
    ) -> None:
        gym.utils.RecordConstructorArgs.__init__(self, stage_map=stage_map, theta=theta)
        gym.Wrapper.__init__(self, env)
        self.stage_map = (
            None if stage_map is None else {int(k): int(v) for k, v in stage_map.items()}
        )
        self.meter = HallucinationMeter(theta)

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        missing = [k for k in ("stage_scored", "stage_score", "stage_complete") if k not in info]
        if missing:
            raise KeyError(
                f"HallucinationMonitor needs info keys {missing}: wrap a StageAlignedReward "
                "over one of our tasks (stage_complete is their ground truth)"
            )
        k = int(info["stage_scored"])
        gt = k if self.stage_map is None else self.stage_map.get(k)
        counted = gt is not None
        done = bool(np.asarray(info["stage_complete"])[gt]) if counted else False
        self.meter.update([info["stage_score"]], [done], [counted])
        info["hallucinated"] = bool(counted and info["stage_score"] > self.meter.theta and not done)
        return obs, reward, terminated, truncated, info

    def result(self) -> HRResult:
        """The Hallucination Rate so far (NaN, with ``above == 0``, when undefined)."""
        return self.meter.result()

    def clear(self) -> None:
        """Forget the counts (e.g. between evaluation runs)."""
        self.meter.reset()
