"""Image augmentation for learning from a few demonstrations: random shifts.

Both learners that fit images to demonstrations use it: the compact evaluator's calibration
(:mod:`evovla_sb3.rewards.calibration`) and behaviour cloning (:mod:`evovla_sb3.training.bc`).
A random translation by a few pixels (DrQ-style: pad by repeating the edge, crop back) keeps
what is in the frame and where things are relative to each other, and stops a small CNN from
memorising the exact pixels of 20 demonstrations.

>>> import torch
>>> x = torch.arange(16.0).reshape(1, 1, 4, 4)
>>> random_shift(x, 0, torch.Generator()).equal(x)
True
>>> random_shift(x, 1, torch.Generator().manual_seed(0)).shape
torch.Size([1, 1, 4, 4])
"""

from __future__ import annotations

import torch
from torch.nn import functional as F

__all__ = ["random_shift"]


def random_shift(x: torch.Tensor, shift: int, gen: torch.Generator) -> torch.Tensor:
    """Translate each image of ``x`` (``(..., C, H, W)`` float) by its own random offset of up
    to ``shift`` px in each direction, edge pixels repeated; ``shift = 0`` returns ``x``.

    Offsets are drawn from ``gen`` (one ``(dy, dx)`` per image over the leading axes), so the
    same generator state gives the same batch.
    """
    if shift <= 0:
        return x
    *lead, c, h, w = x.shape
    flat = x.reshape(-1, c, h, w)
    padded = F.pad(flat, (shift,) * 4, mode="replicate")
    off = torch.randint(0, 2 * shift + 1, (len(flat), 2), generator=gen)
    out = torch.stack([padded[i, :, a : a + h, b : b + w] for i, (a, b) in enumerate(off.tolist())])
    return out.reshape(*lead, c, h, w)
