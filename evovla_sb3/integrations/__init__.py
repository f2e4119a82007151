"""The EvoVLA shaping stack on envs we do not own: robosuite's Lift and gymnasium's Pusher.

Each integration is an env factory, an image provider and a pose provider (the interfaces of
:mod:`evovla_sb3.wrappers.providers`), plus a small stage dictionary shipped in
``integrations/dictionaries/``. With them, :func:`~evovla_sb3.wrappers.stack.shape_env` and
:class:`~evovla_sb3.wrappers.vec.VecEvoVLAReward` run unchanged:

* :mod:`~evovla_sb3.integrations.robosuite_env`: ``make_robosuite_lift``,
  ``RobosuiteImageProvider`` (2 views), ``RobosuitePoseProvider`` (observation-reading).
* :mod:`~evovla_sb3.integrations.gymnasium_mujoco`: ``make_pusher``,
  ``GymMujocoImageProvider`` (1 rendered view), ``PusherPoseProvider`` (simulator-reading).

The submodules import lazily: ``import evovla_sb3.integrations`` does not import robosuite
(which takes a second or two and logs warnings); the first use of one of its names does.

Example::

    from evovla_sb3.integrations import load_integration_dictionary, make_pusher
    dictionary = load_integration_dictionary("pusher")   # 3 stages, targets "object"
"""

from __future__ import annotations

import importlib
from pathlib import Path

from evovla_sb3.errors import EvoVLAError
from evovla_sb3.stages.dictionary import StageDictionary, load_dictionary

__all__ = [
    "DICTIONARY_DIR",
    "INTEGRATION_DICTIONARIES",
    "GymMujocoImageProvider",
    "PusherPoseProvider",
    "RobosuiteImageProvider",
    "RobosuitePoseProvider",
    "UnknownIntegrationError",
    "load_integration_dictionary",
    "make_pusher",
    "make_robosuite_lift",
]

DICTIONARY_DIR = Path(__file__).resolve().parent / "dictionaries"
INTEGRATION_DICTIONARIES = ("lift", "pusher")

# public name -> submodule that defines it (imported on first access, see __getattr__)
_LAZY = {
    "make_robosuite_lift": "robosuite_env",
    "RobosuiteImageProvider": "robosuite_env",
    "RobosuitePoseProvider": "robosuite_env",
    "make_pusher": "gymnasium_mujoco",
    "GymMujocoImageProvider": "gymnasium_mujoco",
    "PusherPoseProvider": "gymnasium_mujoco",
}


class UnknownIntegrationError(EvoVLAError, ValueError):
    """A dictionary name that is not one of the integrations' shipped dictionaries."""


def _load_triton_before_egl() -> None:
    """Load triton's LLVM before any EGL context exists (Mesa's llvmpipe loads its own LLVM).

    Measured here: once an EGL context is current, the first ``torch.optim.Adam(...)`` of the
    process imports ``torch._dynamo`` -> ``triton._C.libtriton`` and segfaults (two LLVMs in one
    process). POE builds its Adam when the shaping is built, often after the env has rendered
    (robosuite renders at construction), so the integrations load triton first (~0.2 s).
    """
    try:
        import triton  # noqa: F401
    except ImportError:  # torch builds without triton have nothing to clash with
        pass


_load_triton_before_egl()


def load_integration_dictionary(name: str) -> StageDictionary:
    """The shipped stage dictionary of an integration: ``"lift"`` (robosuite) or ``"pusher"``."""
    if name not in INTEGRATION_DICTIONARIES:
        raise UnknownIntegrationError(
            f"no integration dictionary {name!r}; shipped ones: {list(INTEGRATION_DICTIONARIES)} "
            f"(files in {DICTIONARY_DIR}); load your own with "
            "evovla_sb3.stages.dictionary.load_dictionary(path)"
        )
    return load_dictionary(DICTIONARY_DIR / f"{name}.json")


def __getattr__(name: str):
    if name in _LAZY:
        module = importlib.import_module(f"{__name__}.{_LAZY[name]}")
        return getattr(module, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
