"""Optional dependencies: import one, or say in one line which ``pip install`` brings it.

The core install (``pip install evovla-sb3``) trains, shapes and evaluates on the built-in tasks;
each feature below needs its extra (``pip install "evovla-sb3[all]"`` brings every one):

========== ======================== ===================================================
extra      packages                 for
========== ======================== ===================================================
robosuite  robosuite                the robosuite Lift integration
gemini     google-genai             ``evovla stages discover --backend gemini``
vision     torchvision              the ``resnet18`` policy backbone
openclip   open_clip_torch          :class:`~evovla_sb3.rewards.openclip_scorer.OpenCLIPScorer`
deploy     pupil-apriltags          AprilTag object poses in ``evovla deploy``
ray        ray[tune]                ``evovla compare --backend ray`` (the default backend)
study      rliable                  the IQM column of a study's aggregate (n >= 5 seeds)
track      wandb                    ``evovla train --track wandb``
========== ======================== ===================================================

Example::

    from evovla_sb3.extras import require
    genai = require("google.genai", extra="gemini", feature="the gemini stage backend")
"""

from __future__ import annotations

import importlib
from types import ModuleType

from evovla_sb3.errors import EvoVLAError

__all__ = ["EXTRAS", "MissingExtraError", "install_hint", "require"]

# extra -> the distributions it adds (pyproject.toml's [project.optional-dependencies])
EXTRAS = {
    "robosuite": ("robosuite",),
    "gemini": ("google-genai",),
    "vision": ("torchvision",),
    "openclip": ("open_clip_torch",),
    "deploy": ("pupil-apriltags",),
    "ray": ("ray[tune]",),
    "study": ("rliable",),
    "track": ("wandb",),
}


class MissingExtraError(EvoVLAError, ImportError):
    """A feature's optional dependency is not installed; the message names the pip install."""


def install_hint(extra: str) -> str:
    """The command that installs ``extra``, e.g. ``pip install "evovla-sb3[gemini]"``."""
    if extra not in EXTRAS:
        raise ValueError(f"unknown extra {extra!r}; choose one of {sorted(EXTRAS)}")
    return f'pip install "evovla-sb3[{extra}]"'


def require(module: str, extra: str, feature: str) -> ModuleType:
    """Import ``module`` (dotted), or raise :class:`MissingExtraError` naming ``extra``.

    Args:
        module: the module to import, e.g. ``"pupil_apriltags"`` or ``"ray.tune"``.
        extra: the extra of pyproject.toml that installs it (a key of :data:`EXTRAS`).
        feature: what needs it, for the message ("AprilTag detection").

    Only a missing ``module`` (or one of its parent packages) becomes the one-line error: an
    ImportError raised from inside an installed package (a broken install, an incompatible
    numpy) propagates unchanged, since reinstalling the extra would not fix it.
    """
    hint = install_hint(extra)
    # the package first, then each submodule: a submodule already in sys.modules would not
    # tell that its package is gone
    parts = module.split(".")
    names = [".".join(parts[: i + 1]) for i in range(len(parts))]
    try:
        for name in names:
            imported = importlib.import_module(name)
        return imported
    except ImportError as err:
        missing = err.name or ""
        if missing not in names:
            raise
        message = f"{feature} needs {missing!r}, which is not installed: {hint}"
        raise MissingExtraError(message) from err
