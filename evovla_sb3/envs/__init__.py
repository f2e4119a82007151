"""Discoverse-L tasks in MuJoCo, registered with gymnasium on import of :mod:`evovla_sb3`.

>>> import importlib

import gymnasium as gym
>>> env = gym.make("evovla_sb3:EvoVLA/Stack-v0", obs_mode="state")
>>> obs, info = env.reset(seed=0)
>>> sorted(obs)
['proprio', 'state']
"""

from __future__ import annotations

import importlib

import gymnasium as gym

from evovla_sb3.errors import UnknownTaskError

#: CLI task name -> (gymnasium id, entry point, episode cap in control steps)
TASKS: dict[str, tuple[str, str, int]] = {
    "stack": ("EvoVLA/Stack-v0", "evovla_sb3.envs.tasks.stack:StackEnv", 400),
    "jujube_cup": ("EvoVLA/JujubeCup-v0", "evovla_sb3.envs.tasks.jujube_cup:JujubeCupEnv", 400),
    "block_bridge": (
        "EvoVLA/BlockBridge-v0",
        "evovla_sb3.envs.tasks.block_bridge:BlockBridgeEnv",
        1000,
    ),
    "stack_reversed": (
        "EvoVLA/StackReversed-v0",
        "evovla_sb3.envs.tasks.stack:StackReversedEnv",
        400,
    ),
}


#: the paper's Discoverse-L tasks; each ships a stage dictionary and a compact evaluator (the
#: others are variants for the unseen-task protocol: they get theirs from their own demos)
DISCOVERSE_L = ("stack", "jujube_cup", "block_bridge")


def register_envs() -> None:
    """Register every task (idempotent)."""
    for env_id, entry_point, cap in TASKS.values():
        if env_id not in gym.registry:
            gym.register(id=env_id, entry_point=entry_point, max_episode_steps=cap)


def env_id(task: str) -> str:
    """Gymnasium id of a CLI task name (``stack``, ``jujube_cup``, ``block_bridge``)."""
    try:
        return TASKS[task][0]
    except KeyError:
        raise UnknownTaskError(
            f"unknown task {task!r}; valid tasks are: {', '.join(TASKS)}."
        ) from None


def task_class(task: str) -> type:
    """The env class of a CLI task name (its instruction, object names, stages), unbuilt."""
    env_id(task)  # validates the name
    module, name = TASKS[task][1].split(":")
    return getattr(importlib.import_module(module), name)


def make_env(task: str, **kwargs) -> gym.Env:
    """``gym.make`` a task by its CLI name; ``kwargs`` go to the env (obs_mode, image_size, ...)."""
    register_envs()
    return gym.make(env_id(task), **kwargs)


register_envs()
