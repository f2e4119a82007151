"""``EvoVLA/SparsePusher-v0``: gymnasium's Pusher with a sparse success reward, adapted.

The shipped example of the any-env path (docs/any_env.md): a gymnasium MuJoCo task we do not
own, declared to the pipeline by an :class:`~evovla_sb3.integrations.adapter.EnvAdapter` the way
a user declares theirs. The env is :func:`~evovla_sb3.integrations.pusher_task.
make_sparse_pusher` (reward 1 on the step the cylinder reaches the goal, which ends the
episode); poses come from the simulator through
:class:`~evovla_sb3.integrations.gymnasium_mujoco.PusherPoseProvider` (``tips_arm``, the
cylinder ``object`` and the ``goal``); frames from ``env.render()`` (one 64 px view); the
scripted expert is :class:`~evovla_sb3.integrations.pusher_task.PusherExpert`. Pusher has no
gripper and no ground-truth stages, so discovery finds contact and motion events only and the
Hallucination Rate is undefined (NaN).

Importing this module registers the id and its adapter (``adapter_for`` imports it).

Example::

    from evovla_sb3.integrations.adapter import make_adapted_env
    env = make_adapted_env("EvoVLA/SparsePusher-v0")
    obs, info = env.reset(seed=0)
    info["poses"]["object"], info["is_success"]     # (7,), False
"""

from __future__ import annotations

import gymnasium as gym

from evovla_sb3.integrations.adapter import EnvAdapter, register_adapter

__all__ = ["SPARSE_PUSHER_ADAPTER", "SPARSE_PUSHER_ID"]

SPARSE_PUSHER_ID = "EvoVLA/SparsePusher-v0"


def _pose_provider():
    from evovla_sb3.integrations.gymnasium_mujoco import PusherPoseProvider

    return PusherPoseProvider(objects={"object": 1, "goal": 1})


def _expert(env, rng):
    from evovla_sb3.integrations.pusher_expert import make_pusher_expert

    return make_pusher_expert(env, rng)


SPARSE_PUSHER_ADAPTER = EnvAdapter(
    objects=("object", "goal"),
    instruction="push the cylinder onto the goal",
    pose_provider=_pose_provider,
    expert=_expert,
    final_info_keys=("object_goal_distance",),
)

if SPARSE_PUSHER_ID not in gym.registry:
    # the factory applies Pusher's own TimeLimit; none on top
    gym.register(
        SPARSE_PUSHER_ID,
        entry_point="evovla_sb3.integrations.pusher_task:make_sparse_pusher",
        disable_env_checker=True,
    )
register_adapter(SPARSE_PUSHER_ID, SPARSE_PUSHER_ADAPTER)
