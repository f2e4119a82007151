"""Exploration budget: the exploration terms pay at most a fixed amount per stage of an episode.

POE's curiosity ``r_cur`` (and the memory-gated progress ``r_prog`` built on the world models'
learning progress) is positive at every step the relative pose is hard to predict. Summed over
an episode it grows with the episode's length, not with what the episode achieves: measured on
Stack through the shipped shaping with world models trained on 3 expert episodes, uniform random
actions earned 22.8 of intrinsic return over 400 steps against the expert's 8.3 over 192, and a
discounted shaped return 2.6 times the expert's (docs/rewards.md, "Exploration budget and reward
probes"). An agent that maximizes such a return keeps moving and never finishes.

The budget bounds it: per env, what ``r_cur + r_prog`` has paid since the active stage began is
counted, and once it exceeds ``budget`` the excess is taken back by the ``r_budget`` term
(<= 0), until the tracker advances to the next stage, which opens a new budget. Exploration
still pays where it is new (the first steps around each stage's object), but an episode can
earn at most ``budget`` per stage it reaches, so what it collects grows with its progress:
the expert, passing all K stages, can collect up to ``K * budget``; random motion that never
completes a stage at most one budget (or a few, through false advances).

``r_budget`` is its own reported term (``info["reward_budget"]``) and counts in
``reward_intrinsic``; ``r_cur`` and ``r_prog`` stay reported as the paper defines them.

Example::

    budget = ExplorationBudget(n_envs=2, budget=0.5)
    r_budget = budget.step(r_cur + r_prog, advanced)   # (2,), <= 0
"""

from __future__ import annotations

import math
import numbers

import numpy as np

from evovla_sb3.errors import InvalidConfigError

__all__ = ["DEFAULT_BUDGET", "ExplorationBudget", "check_budget"]

#: the default budget per stage (``ShapingConfig.exploration_budget``): with it the reward probes
#: rank the expert above every scripted non-solution on all three tasks, with fresh and with
#: trained world models, in both returns (docs/rewards.md, "Exploration budget and reward
#: probes"); None is the paper's uncapped reward
DEFAULT_BUDGET = 0.5


def check_budget(budget) -> float | None:
    """``budget`` as a float (finite >= 0), or None (no budget); else InvalidConfigError."""
    if budget is None:
        return None
    if isinstance(budget, bool) or not isinstance(budget, numbers.Real):
        raise InvalidConfigError(f"exploration_budget={budget!r}: must be a number >= 0 or None")
    if not 0 <= budget < math.inf:
        raise InvalidConfigError(f"exploration_budget={budget!r}: must be finite and >= 0")
    return float(budget)


class ExplorationBudget:
    """Per-env cap on the exploration reward paid within one stage of an episode.

    Args:
        n_envs: number of envs, int >= 1.
        budget: most ``r_cur + r_prog`` paid per stage, finite >= 0 (0: exploration pays
            nothing; a negative exploration reward is never refunded nor counted).
    """

    def __init__(self, n_envs: int, budget: float) -> None:
        self.budget = check_budget(budget)
        if self.budget is None:
            raise InvalidConfigError("ExplorationBudget needs a budget; leave it out for none")
        self.n_envs = int(n_envs)
        self.spent = np.zeros(self.n_envs)  # exploration paid since the active stage began

    def step(self, r_explore, advanced) -> np.ndarray:
        """``r_budget`` ``(n,)`` for this step's exploration reward ``r_explore`` ``(n,)``.

        ``advanced`` ``(n,)`` bool: the tracker passed a stage this step; the step is charged to
        the stage it ends, and the next stage starts with an empty account.
        """
        paid = np.maximum(np.asarray(r_explore, np.float64).reshape(self.n_envs), 0.0)
        room = np.maximum(self.budget - self.spent, 0.0)
        allowed = np.minimum(paid, room)
        self.spent += paid
        self.spent[np.asarray(advanced, bool).reshape(self.n_envs)] = 0.0
        return allowed - paid

    def reset(self, mask: np.ndarray | None = None) -> None:
        """Empty the accounts of the envs in ``mask`` (all when None): their episodes start."""
        if mask is None:
            self.spent[:] = 0.0
        else:
            self.spent[np.asarray(mask, bool)] = 0.0
