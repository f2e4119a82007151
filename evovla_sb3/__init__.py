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
# Mesa's llvmpipe (EGL on a CPU) hands every frame to LP_NUM_THREADS rasterizer threads (default:
# one per core); for our small frames the hand-off costs more than it saves, and the threads
# compete with the reward models' workers. 0 rasterizes in the rendering thread: measured on the
# 2-core development machine, a Stack step with both 128 px cameras took 2.9 ms against 5.4 ms,
# and a 640x480 frame 8.9 against 10.2 ms. Read when the first EGL context is made; GPU EGL
# ignores it; a user's own setting wins.
os.environ.setdefault("LP_NUM_THREADS", "0")

from evovla_sb3.envs import TASKS, make_env, register_envs  # noqa: E402

__version__ = "0.1.0"
__all__ = ["TASKS", "make_env", "register_envs", "__version__"]
