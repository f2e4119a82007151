"""Near-miss policies: the scripted expert with one mistake (hover, open early, wrong object).

They make the hard-negative frames of the compact evaluator's calibration, and they are evaluation
policies (same ``reset(env, seed)`` / ``act(obs)`` interface as
:mod:`evovla_sb3.evaluation.policies`) that measure false stage advances: a tracker that advances
through the perturbed stage on these episodes is rewarding something that did not happen.

Each policy runs the task's expert plan (:class:`~evovla_sb3.envs.expert.ScriptedExpert`) with
the plan edited for one pick-and-place move, chosen per episode by ``np.random.default_rng(seed)``:

* :class:`HoverPolicy`: in the move's ``descend`` state the TCP stops 2.5-5 cm above the grasp
  point, fingers open, and stays there for the rest of the episode (the gripper never closes);
* :class:`OpenEarlyPolicy`: 1-5 steps into the move's ``carry`` state the fingers open; the
  object drops, and the arm finishes the move (carry, lower, release, rise) open-handed, then
  holds still with the fingers open;
* :class:`WrongObjectPolicy`: instead of the move's object the arm approaches, grasps and lifts
  another object of the plan (with that object's own grasp states), then holds it in the air.

:attr:`NearMissPolicy.near_miss` names, at every step, the expert state whose completed stage the
current frame is a near miss of, or ``None`` while the frame is a plain expert frame:

====================  ======================================  =================================
policy                frames labelled                         expert state (hard negative of)
====================  ======================================  =================================
hover                 TCP within 8 mm of the hover point      ``<obj>/descend``
open early            from 3 steps after the opening on       ``<obj>/release``
wrong object          approaching / descending to the other   ``<obj>/approach``
wrong object          closed on, squeezing, lifting the other ``<obj>/close``
====================  ======================================  =================================

These are the stages whose hard-negative texts the frames depict in the offline dictionaries
(``pads above X, not level with it``; ``fingers open ... X resting on Y`` false;
``gripper beside X, not above it``; ``fingers closed on X`` false). Calibration maps each expert
state to a discovered stage without reading ground truth (see
:func:`evovla_sb3.rewards.calibration_frames.state_stage_map`).
"""

from __future__ import annotations

import dataclasses
from abc import ABC, abstractmethod

import numpy as np

from evovla_sb3.envs.arm import GRIPPER_DOWN
from evovla_sb3.envs.expert import CLOSED, OPEN, ExpertState, ScriptedExpert
from evovla_sb3.errors import EvoVLAError

HOVER_HEIGHT = (0.025, 0.05)  # m above the grasp point
HOVER_SETTLED = 0.008  # m from the hover point: from here on the frame is a near miss
OPEN_AFTER = (1, 5)  # inclusive range of steps into carry at which the fingers open
OPEN_LABEL_DELAY = 3  # steps after the opening before frames are labelled (fingers apart)
WRONG_SETTLE = 4  # steps into the other object's approach / close before frames are labelled
NEVER = 10**9  # max_steps of a state that must not end


class NearMissError(EvoVLAError, ValueError):
    """A task whose expert plan has no move the perturbation can act on."""


def moves_of(plan: list[ExpertState]) -> list[str]:
    """Objects with a pick-and-place move in an expert plan, in plan order."""
    return [s.name.split("/")[0] for s in plan if s.name.endswith("/approach")]


def _index(plan: list[ExpertState], name: str) -> int:
    for i, state in enumerate(plan):
        if state.name == name:
            return i
    raise NearMissError(f"expert plan has no state {name!r}")


def _hold(name: str, grip: float) -> ExpertState:
    """A final state that holds the TCP where it is entered, for ever."""

    def enter(ph, mem):
        mem["perturb/hold"] = ph.tcp.copy()
        rz = ph.arm.tcp_mat @ GRIPPER_DOWN.T  # tcp_mat = Rz(yaw) @ GRIPPER_DOWN
        mem["perturb/yaw"] = float(np.arctan2(rz[1, 0], rz[0, 0]))

    return ExpertState(
        name,
        lambda ph, mem: (mem["perturb/hold"], mem["perturb/yaw"]),
        lambda ph, steps: grip,
        tol=0.0,
        on_enter=enter,
        max_steps=NEVER,
    )


class NearMissPolicy(ABC):
    """Base of the near-miss policies: an expert with an edited plan and a per-step label.

    Args:
        move: index of the pick-and-place move to perturb (in plan order); ``None`` draws one
            per episode from the seed.
    """

    kind = ""

    def __init__(self, move: int | None = None):
        self.move = move
        self.near_miss: str | None = None
        self.target: str = ""

    def reset(self, env, seed: int) -> None:
        """Start an episode (call after ``env.reset``); draws from ``default_rng(seed)``."""
        self._env = env.unwrapped
        self._rng = np.random.default_rng(seed)
        # the perturbation deviates on purpose: the expert must not recover from it
        self._expert = ScriptedExpert(env, recover=False)
        objects = moves_of(self._expert.plan)
        if not objects:
            raise NearMissError(f"{self._env.task_name}: the expert plan has no pick-and-place")
        index = self.move if self.move is not None else int(self._rng.integers(len(objects)))
        if not 0 <= index < len(objects):
            raise NearMissError(f"move={index} is out of range: the plan has {len(objects)} moves")
        self.target = objects[index]
        self._expert.plan = self._edit(self._expert.plan, self.target, objects)
        self.near_miss = None

    def act(self, obs) -> np.ndarray:
        action = self._expert.act()
        self.near_miss = self._label()
        return action

    @property
    def state_name(self) -> str:
        """The expert state being executed (``"done"`` after the plan)."""
        return self._expert.state_name

    def _steps(self) -> int:
        return self._expert.steps

    @abstractmethod
    def _edit(self, plan: list[ExpertState], obj: str, objects: list[str]) -> list[ExpertState]:
        """The expert's plan with this perturbation applied to the moves of ``obj``."""

    @abstractmethod
    def _label(self) -> str | None:
        """The expert state the current frame is a near miss of (``None``: not a near miss)."""


class HoverPolicy(NearMissPolicy):
    """Hover above the target instead of descending; the fingers never close on it."""

    kind = "hover"

    def _edit(self, plan, obj, objects):
        i = _index(plan, f"{obj}/descend")
        height = float(self._rng.uniform(*HOVER_HEIGHT))
        descend = plan[i]

        def hover_target(ph, mem):
            pos, yaw = descend.target(ph, mem)
            self._hover_point = pos + (0.0, 0.0, height)
            return self._hover_point, yaw

        self._hover_point = None
        hover = dataclasses.replace(
            descend, name=f"{obj}/hover", target=hover_target, tol=0.0, max_steps=NEVER
        )
        return [*plan[:i], hover]

    def _label(self):
        if self.state_name != f"{self.target}/hover" or self._hover_point is None:
            return None
        close = np.linalg.norm(self._env.physics.tcp - self._hover_point) < HOVER_SETTLED
        return f"{self.target}/descend" if close else None


class OpenEarlyPolicy(NearMissPolicy):
    """Open the fingers while carrying; finish the move open-handed, then hold still."""

    kind = "open_early"

    def _edit(self, plan, obj, objects):
        i_carry, i_rise = _index(plan, f"{obj}/carry"), _index(plan, f"{obj}/rise")
        self._open_at = int(self._rng.integers(OPEN_AFTER[0], OPEN_AFTER[1] + 1))
        open_at = self._open_at
        carry = dataclasses.replace(
            plan[i_carry], grip=lambda ph, steps: CLOSED if steps < open_at else OPEN
        )
        rest = [dataclasses.replace(s, grip=lambda ph, steps: OPEN) for s in plan[i_carry + 1 :]]
        edited = [*plan[:i_carry], carry, *rest[: i_rise - i_carry]]
        return [*edited, _hold("perturb/hold_open", OPEN)]

    def _label(self):
        name = self.state_name
        if name == f"{self.target}/carry" and self._steps() < self._open_at + OPEN_LABEL_DELAY:
            return None
        after = [f"{self.target}/{s}" for s in ("carry", "lower", "release", "rise")]
        if name in after or name == "perturb/hold_open":
            return f"{self.target}/release"
        return None


class WrongObjectPolicy(NearMissPolicy):
    """Approach, grasp and lift another object of the plan instead of the move's object."""

    kind = "wrong_object"

    def _edit(self, plan, obj, objects):
        others = [o for o in objects if o != obj]
        if not others:
            raise NearMissError(f"{self._env.task_name}: no other object to grasp instead of {obj}")
        self.other = others[int(self._rng.integers(len(others)))]
        i_start = _index(plan, f"{obj}/approach")
        j0, j1 = _index(plan, f"{self.other}/approach"), _index(plan, f"{self.other}/lift")
        return [*plan[:i_start], *plan[j0 : j1 + 1], _hold("perturb/hold_closed", CLOSED)]

    def _label(self):
        name, other = self.state_name, self.other
        if name.startswith(f"{other}/"):
            state = name.split("/", 1)[1]
            if state in ("close", "secure", "lift"):
                settled = state != "close" or self._steps() >= WRONG_SETTLE
                return f"{self.target}/close" if settled else None
            if state == "approach" and self._steps() < WRONG_SETTLE:
                return None
            return f"{self.target}/approach"
        if name == "perturb/hold_closed":
            return f"{self.target}/close"
        return None


NEAR_MISS_POLICIES = {
    "hover": HoverPolicy,
    "open_early": OpenEarlyPolicy,
    "wrong_object": WrongObjectPolicy,
}
