"""The SB3 callback of ``evovla train``: reward terms, periodic evaluation, checkpoints, progress.

Periodic evaluation and checkpoints happen at the start of a rollout, i.e. right after PPO's
update of the previous one: the saved model has learned from every step it counts, so a resumed
run loses only the episodes in progress. Reward terms are averaged per rollout from the infos
(``r_e`` from the env reward where the infos carry no ``reward_extrinsic``, the baselines), and
summed per tracker stage (``info["stage"]``) into ``history["terms_by_stage"]``.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback

from evovla_sb3.rewards.shaping import TERM_KEYS

__all__ = ["TrainCallback"]


def _next_due(step: int, every: int) -> float:
    return (step // every + 1) * every if every > 0 else float("inf")


class TrainCallback(BaseCallback):
    """Records reward terms per rollout, evaluates and checkpoints every so many steps.

    Args:
        history: the run's history dict (``rollouts`` is appended to).
        evaluate: ``() -> eval json`` run every ``eval_every`` steps (its result is recorded by
            the caller's function into the history; the SR it returns shows on the bar).
        checkpoint: ``() -> None`` run every ``checkpoint_every`` steps.
        eval_every: steps between periodic evaluations, 0 for none.
        checkpoint_every: steps between checkpoints, 0 for none.
        progress: optional ``(rich Progress, task id)`` showing steps, SR and step rate.
        phase_time: ``(name, seconds) -> None`` to account evaluation time apart from PPO's.
    """

    def __init__(
        self,
        history: dict,
        evaluate: Callable[[], dict],
        checkpoint: Callable[[], None],
        eval_every: int,
        checkpoint_every: int,
        progress=None,
        phase_time: Callable[[str, float], None] | None = None,
    ) -> None:
        super().__init__(verbose=0)
        self.history = history
        self._evaluate, self._checkpoint = evaluate, checkpoint
        self.eval_every, self.checkpoint_every = eval_every, checkpoint_every
        self.progress = progress
        self.phase_time = phase_time or (lambda name, seconds: None)
        self._sums: dict[str, float] = {}
        self._count = 0
        self.last_sr = None

    def _on_training_start(self) -> None:
        step = self.num_timesteps
        self._next_eval = _next_due(step, self.eval_every)
        self._next_ckpt = _next_due(step, self.checkpoint_every)
        self._t0, self._s0 = time.perf_counter(), step
        evals = self.history.get("evals", [])
        self.last_sr = evals[-1]["success_rate"] if evals else None
        self._show()

    def _show(self) -> None:
        if self.progress is None:
            return
        bar, task = self.progress
        seconds = max(time.perf_counter() - self._t0, 1e-6)
        rate = (self.num_timesteps - self._s0) / seconds
        sr = "-" if self.last_sr is None else f"{self.last_sr:.0%}"
        bar.update(task, completed=self.num_timesteps, sr=sr, rate=rate)

    def _on_step(self) -> bool:
        infos = self.locals.get("infos", [])
        rewards = np.asarray(self.locals.get("rewards", np.zeros(len(infos))), dtype=np.float64)
        for i, info in enumerate(infos):
            if "reward_extrinsic" not in info:
                self._sums["reward_extrinsic"] = self._sums.get("reward_extrinsic", 0.0) + float(
                    rewards[i]
                )
            for key in TERM_KEYS:
                if key in info:
                    self._sums[key] = self._sums.get(key, 0.0) + float(info[key])
            if "stage" in info:  # the terms per tracker stage, summed over the whole run
                by_stage = self.history.setdefault("terms_by_stage", {})
                row = by_stage.setdefault(str(int(info["stage"])), {"steps": 0})
                row["steps"] += 1
                for key in TERM_KEYS:
                    if key in info:
                        row[key] = row.get(key, 0.0) + float(info[key])
            if "episode" in info:
                self._sums["episodes"] = self._sums.get("episodes", 0.0) + 1
                self._sums["successes"] = self._sums.get("successes", 0.0) + float(
                    bool(info.get("is_success", False))
                )
        self._count += len(infos)
        self._show()
        return True

    def _on_rollout_end(self) -> None:
        row: dict = {"step": int(self.num_timesteps)}
        episodes = self._sums.pop("episodes", 0.0)
        successes = self._sums.pop("successes", 0.0)
        for key, total in self._sums.items():
            row[key] = total / max(self._count, 1)
        row["episodes_ended"] = int(episodes)
        row["train_success_rate"] = successes / episodes if episodes else None
        if "reward_extrinsic" in row and "rollout/reward_extrinsic" not in getattr(
            self.logger, "name_to_value", {}
        ):
            self.logger.record("rollout/reward_extrinsic", row["reward_extrinsic"])
        self.history["rollouts"].append(row)
        self._sums, self._count = {}, 0

    def _on_rollout_start(self) -> None:
        step = self.num_timesteps
        if step >= self._next_eval:
            t0 = time.perf_counter()
            result = self._evaluate()
            self.phase_time("eval", time.perf_counter() - t0)
            self.last_sr = result["success_rate"]
            self.logger.record("eval/success_rate", result["success_rate"])
            if result.get("hr") is not None:
                self.logger.record("eval/hallucination_rate", result["hr"])
            self._next_eval = _next_due(step, self.eval_every)
        if step >= self._next_ckpt:
            self._checkpoint()
            self._next_ckpt = _next_due(step, self.checkpoint_every)
        self._show()
