"""Typed exceptions for user input: each message names the value, the valid options and the fix."""

from __future__ import annotations


class EvoVLAError(Exception):
    """Base class for every error this package raises on bad user input."""


class UnknownTaskError(EvoVLAError, ValueError):
    """A task name that is not one of the registered Discoverse-L tasks."""


class InvalidObsModeError(EvoVLAError, ValueError):
    """An ``obs_mode`` that is not ``state``, ``pixels`` or ``both``."""


class InvalidActionError(EvoVLAError, ValueError):
    """An action of the wrong shape, or one holding NaN or infinite values."""


class InvalidConfigError(EvoVLAError, ValueError):
    """A configuration value out of its documented range."""


class RenderingError(EvoVLAError, RuntimeError):
    """Offscreen rendering is unavailable (no EGL library, or MUJOCO_GL set too late)."""
