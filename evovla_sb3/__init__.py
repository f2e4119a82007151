"""EvoVLA-SB3: long-horizon robot RL with stage-aligned rewards on stable-baselines3.

Importing the package registers the Discoverse-L gymnasium environments
(``EvoVLA/Stack-v0``, ``EvoVLA/JujubeCup-v0``, ``EvoVLA/BlockBridge-v0``).
"""

import os

# Offscreen rendering without a display: EGL works on CPUs (Mesa) and GPUs alike. Must be set
# before mujoco is first imported; a user's own MUJOCO_GL wins.
os.environ.setdefault("MUJOCO_GL", "egl")
# The reward models run many tiny torch ops between env steps; OpenMP's default active waiting
# makes each one spin for the other core, which the renderer and the simulator also need
# (measured: 25x slower POE updates on a loaded 2-core machine). Read when torch first loads.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

from evovla_sb3.envs import TASKS, make_env, register_envs  # noqa: E402

__version__ = "0.1.0"
__all__ = ["TASKS", "make_env", "register_envs", "__version__"]
