"""The calibration's committed training state: what a killed `evovla calibrate` continues from.

:func:`~evovla_sb3.rewards.calibration.train_evaluator` commits the tower, optimizer, scheduler,
random generator and loss history to :attr:`EpochState.path` after every epoch (one atomic
rename, tensors only) and, on a rerun with the same inputs and settings (:func:`inputs_key`),
continues after the last committed epoch with the same result as an uninterrupted run.

Example::

    state = EpochState(Path("stack.pt.partial"))
    train_evaluator(evaluator, dictionary, frames, near_misses, config, epoch_state=state)
    state.resumed_at  # epochs found committed (0: started afresh)
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from evovla_sb3.fileio import atomic_write

__all__ = ["EpochState", "inputs_key", "partial_path"]


def partial_path(checkpoint: Path) -> Path:
    """Where the epochs of the evaluator checkpoint ``checkpoint`` are committed while it is
    calibrated (``CKPT.partial``; removed once the checkpoint is written)."""
    return checkpoint.with_name(checkpoint.name + ".partial")


def inputs_key(config: dict, texts, images, stage, is_nm) -> str:
    """Hash of everything the training depends on: a committed state continues only these."""
    digest = hashlib.sha256(json.dumps(config, sort_keys=True, default=str).encode())
    digest.update(np.ascontiguousarray(texts).tobytes())
    for array in (images, stage.numpy(), is_nm.numpy()):
        digest.update(str(array.shape).encode())
        digest.update(np.ascontiguousarray(array).tobytes())
    return digest.hexdigest()


@dataclass
class EpochState:
    """Where the calibration commits its state after each epoch and continues from.

    ``key`` is the :func:`inputs_key` of the run (set by the trainer before :meth:`restore`);
    ``resumed_at`` the epochs :meth:`restore` found committed (0 when it started afresh).
    """

    path: Path
    resumed_at: int = 0
    key: str = ""

    def restore(self, parts: dict[str, Any]) -> list[float]:
        """Load the committed state into ``parts`` (modules, optimizer, scheduler: their
        ``state_dict``; a ``torch.Generator``: its state); returns the committed loss history
        ([] when nothing was committed for these inputs)."""
        state = self._committed()
        if state is None:
            return []
        for name, part in parts.items():
            if isinstance(part, torch.Generator):
                part.set_state(state[name])
            else:
                part.load_state_dict(state[name])
        self.resumed_at = len(state["history"])
        return list(state["history"])

    def commit(self, parts: dict[str, Any], history: list[float]) -> None:
        """Commit ``parts`` and ``history`` (one atomic rename)."""
        state: dict[str, Any] = {"key": self.key, "history": list(history)}
        for name, part in parts.items():
            state[name] = (
                part.get_state() if isinstance(part, torch.Generator) else part.state_dict()
            )
        atomic_write(self.path, lambda tmp: torch.save(state, tmp))

    def _committed(self) -> dict | None:
        """The state committed for these inputs, or None (none, or other inputs)."""
        if not self.path.is_file():
            return None
        try:
            state = torch.load(self.path, map_location="cpu", weights_only=True)
        except Exception:  # written atomically, so only a foreign file; it is replaced
            return None
        return state if isinstance(state, dict) and state.get("key") == self.key else None
