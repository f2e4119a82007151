"""Reward probes: what the shaped reward pays scripted behaviours, and whether it ranks them.

A shaped reward is only as good as the behaviour it prefers. :func:`probe_returns` rolls
scripted behaviours out through the full gymnasium shaping stack
(:func:`~evovla_sb3.wrappers.shape_env`: SAR, POE, LHM, the HR monitor) with a task's shipped
evaluator and dictionary, and reports per behaviour the discounted return the two kinds of PPO
optimise, ``r_e + rho r_i`` (the single-critic baselines) and ``(1 - rho) r_e + rho r_i``
(DualValuePPO, DESIGN section 6), the undiscounted intrinsic return and its terms, the tracker's
advances and the Hallucination Rate. :func:`ranking_violations` checks the order a reward that
teaches the task must give: the expert above every failure mode, and an honest partial policy
above doing nothing.

Behaviours (``BEHAVIOURS``): ``expert``; ``idle`` (hold still, fingers open); ``random``
(uniform actions); ``hover`` (the expert, stopping 2.5-5 cm above its first grasp for good);
``wrong_object`` (grasps and lifts another object instead, at the first move);
``grasp_drop`` (the expert until its first grasp is secure, then opening and closing the
fingers in place for the rest of the episode); ``partial`` (the expert until its first
pick-and-place move is done, then idle).

Ground truth is read here (``partial`` and ``grasp_drop`` switch on ``info["stage_gt"]``): this
is evaluation code.

Example::

    rows = probe_returns("stack", episodes=3)
    ranking_violations(rows)    # [] when the reward ranks every behaviour as it should
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from evovla_sb3.evaluation.policies import make_policy

__all__ = ["BEHAVIOURS", "ProbeRow", "probe_returns", "ranking_violations"]

BEHAVIOURS = ("expert", "idle", "random", "hover", "wrong_object", "grasp_drop", "partial")
#: the order a reward must give: (better, worse) pairs of behaviours
MUST_RANK = (
    *(("expert", b) for b in ("idle", "random", "hover", "wrong_object", "grasp_drop")),
    ("partial", "idle"),
)
GAMMA = 0.995  # DualValuePPO's and the default PPO's discount (TrainConfig.ppo.gamma)
PROBE_SEED = 20_000  # held out: demos, calibration and evaluation use other seeds


class _Switching:
    """The expert until ``info["stage_gt"]`` reaches ``switch_at``, then ``after``."""

    def __init__(self, switch_at, after):
        self._expert, self._switch_at, self._after = make_policy("expert"), switch_at, after

    def reset(self, env, seed: int) -> None:
        self._expert.reset(env, seed)
        self._t, self._switched = 0, False
        self._threshold = self._switch_at(env.unwrapped)

    def observe(self, info: dict) -> None:
        self._switched |= int(info.get("stage_gt", -1)) >= self._threshold

    def act(self, obs) -> np.ndarray:
        self._t += 1
        return self._after(self._t) if self._switched else self._expert.act(obs)


def _idle(_t: int) -> np.ndarray:
    action = np.zeros(7, np.float32)
    action[-1] = 1.0
    return action


def _open_close(t: int) -> np.ndarray:
    action = np.zeros(7, np.float32)
    action[-1] = 1.0 if (t // 8) % 2 == 0 else -1.0  # 8 steps open, 8 closed, ...
    return action


def _first_grasp_secured(task) -> int:
    """Ground-truth index of the first ``<object>/secure`` stage (the first firm grasp)."""
    return next(i for i, n in enumerate(task.stage_names) if n.endswith("/secure"))


def _first_move_done(task) -> int:
    """Ground-truth index of the last stage of the task's first pick-and-place move."""
    names = task.stage_names
    first = names[0].split("/")[0]
    return max(i for i, n in enumerate(names) if n.split("/")[0] == first)


def make_behaviour(name: str):
    """A probe behaviour by name (:data:`BEHAVIOURS`), with ``reset(env, seed)`` / ``act``."""
    from evovla_sb3.envs import perturbations

    if name in ("expert", "idle", "random"):
        return make_policy(name)
    if name == "hover":
        # at the first move: a policy that stalls there, whatever the task's length
        return perturbations.HoverPolicy(move=0)
    if name == "wrong_object":
        return perturbations.WrongObjectPolicy(move=0)
    if name == "grasp_drop":
        return _Switching(_first_grasp_secured, _open_close)
    if name == "partial":
        return _Switching(_first_move_done, _idle)
    raise ValueError(f"unknown behaviour {name!r}; choose from {', '.join(BEHAVIOURS)}")


@dataclass
class ProbeRow:
    """One behaviour's figures, means over its episodes."""

    behaviour: str
    episodes: int
    return_single: float  # discounted sum of r_e + rho r_i
    return_dual: float  # discounted sum of (1 - rho) r_e + rho r_i
    intrinsic: float  # undiscounted sum of r_i
    terms: dict[str, float] = field(default_factory=dict)  # undiscounted sum per reward term
    advances: float = 0.0
    success_rate: float = 0.0
    length: float = 0.0
    hr: float | None = None  # None: no step scored above theta (undefined)
    above_theta: int = 0

    def to_json(self) -> dict:
        return dict(vars(self))


def probe_returns(
    task: str,
    behaviours=BEHAVIOURS,
    episodes: int = 3,
    seed: int = PROBE_SEED,
    shaping_config=None,
    image_size: int = 64,
    max_episode_steps: int | None = None,
    warm_episodes: int = 0,
    gamma: float = GAMMA,
) -> list[ProbeRow]:
    """Roll each behaviour out ``episodes`` times through the shaping stack; one row each.

    Args:
        task: a Discoverse-L task.
        behaviours: names from :data:`BEHAVIOURS`.
        episodes: episodes per behaviour, >= 1; episode ``i`` of every behaviour resets with
            seed ``seed + i`` (the same scenes for all).
        shaping_config: :class:`~evovla_sb3.rewards.shaping.ShapingConfig` (default: the
            paper's).
        image_size: camera resolution (64: what RL sees).
        max_episode_steps: episode cap (None: the task's).
        warm_episodes: expert episodes run through each behaviour's fresh stack before it is
            measured, so that the world models and the memory have trained (0: measured fresh).
        gamma: discount of the returns.
    """
    from evovla_sb3.envs import make_env
    from evovla_sb3.rewards.compact import load_default_evaluator
    from evovla_sb3.rewards.shaping import ShapingConfig
    from evovla_sb3.stages.pipeline import load_shipped_dictionary
    from evovla_sb3.wrappers import shape_env

    if episodes < 1:
        raise ValueError(f"episodes={episodes} must be >= 1")
    cfg = shaping_config or ShapingConfig()
    scorer, dictionary = load_default_evaluator(task), load_shipped_dictionary(task)
    rows = []
    for name in behaviours:
        kwargs = {} if max_episode_steps is None else {"max_episode_steps": max_episode_steps}
        env = shape_env(
            make_env(task, obs_mode="both", image_size=image_size, **kwargs),
            scorer,
            dictionary,
            cfg,
            monitor=True,
        )
        for w in range(warm_episodes):
            _episode(env, make_behaviour("expert"), seed + 1_000 + w, gamma, cfg.rho)
        env.clear()  # HR of the measured episodes only
        results = [
            _episode(env, make_behaviour(name), seed + i, gamma, cfg.rho) for i in range(episodes)
        ]
        hr = env.result()
        env.close()
        rows.append(_row(name, results, hr))
    return rows


def _episode(env, policy, seed: int, gamma: float, rho: float) -> dict:
    obs, info = env.reset(seed=seed)
    policy.reset(env, seed)
    single = dual = 0.0
    discount = 1.0
    terms: dict[str, float] = {}
    advances = t = 0
    done = False
    while not done:
        obs, _, terminated, truncated, info = env.step(policy.act(obs))
        if hasattr(policy, "observe"):
            policy.observe(info)
        r_e, r_i = float(info["reward_extrinsic"]), float(info["reward_intrinsic"])
        single += discount * (r_e + rho * r_i)
        dual += discount * ((1 - rho) * r_e + rho * r_i)
        discount *= gamma
        for key, value in info.items():
            if key.startswith("reward_"):
                terms[key] = terms.get(key, 0.0) + float(value)
        advances += int(bool(info.get("stage_advanced", False)))
        t += 1
        done = terminated or truncated
    return {
        "single": single,
        "dual": dual,
        "terms": terms,
        "advances": advances,
        "success": bool(info.get("is_success", False)),
        "length": t,
    }


def _row(name: str, results: list[dict], hr) -> ProbeRow:
    keys = sorted({k for r in results for k in r["terms"]})
    return ProbeRow(
        behaviour=name,
        episodes=len(results),
        return_single=float(np.mean([r["single"] for r in results])),
        return_dual=float(np.mean([r["dual"] for r in results])),
        intrinsic=float(np.mean([r["terms"].get("reward_intrinsic", 0.0) for r in results])),
        terms={k: float(np.mean([r["terms"].get(k, 0.0) for r in results])) for k in keys},
        advances=float(np.mean([r["advances"] for r in results])),
        success_rate=float(np.mean([r["success"] for r in results])),
        length=float(np.mean([r["length"] for r in results])),
        hr=None if hr.above == 0 else float(hr.hr),
        above_theta=int(hr.above),
    )


def ranking_violations(rows: list[ProbeRow], key: str = "return_single") -> list[str]:
    """The :data:`MUST_RANK` pairs that ``rows`` order the wrong way by ``key``; [] if none."""
    value = {r.behaviour: getattr(r, key) for r in rows}
    return [
        f"{better} {value[better]:.3f} <= {worse} {value[worse]:.3f} ({key})"
        for better, worse in MUST_RANK
        if better in value and worse in value and value[better] <= value[worse]
    ]
