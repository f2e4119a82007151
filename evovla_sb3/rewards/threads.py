"""Torch intra-op threads for the reward models: few, because their ops are tiny.

The reward models run batches of 8-128 rows through layers 128-384 wide: each op is a few
microseconds of arithmetic, and waking a second OpenMP thread for it costs more than it saves
(with ``OMP_WAIT_POLICY=PASSIVE`` the wake-up is tens of microseconds per parallel region; with
active waiting the spinning threads starve the simulator's renderer instead). Measured on the
2-core development machine (``bench/shaping_overhead.py``, 8 envs): the batched shaping took
~37 ms per step with torch's default 2 threads and ~29 ms with 1.

:func:`intra_op_threads` sets the count for one block and restores it after; :func:`worker`
builds the single-thread executor the world models and the memory run their gradient steps in
(OpenMP's thread count is per calling thread, so the worker's setting leaves the caller's alone).

>>> import torch
>>> before = torch.get_num_threads()
>>> with intra_op_threads(1):
...     torch.get_num_threads()
1
>>> torch.get_num_threads() == before
True
"""

from __future__ import annotations

import contextlib
import numbers
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor

import torch

from evovla_sb3.errors import InvalidConfigError

__all__ = ["REWARD_THREADS", "check_threads", "intra_op_threads", "worker"]

# default intra-op threads of the reward models (module doc: why 1)
REWARD_THREADS = 1


def check_threads(threads) -> int | None:
    """``threads`` as an int >= 1, or None (leave torch's setting); else InvalidConfigError."""
    if threads is None:
        return None
    if isinstance(threads, bool) or not isinstance(threads, numbers.Integral) or threads < 1:
        raise InvalidConfigError(
            f"torch_threads={threads!r}: must be an int >= 1, or None to keep torch's setting"
        )
    return int(threads)


@contextlib.contextmanager
def intra_op_threads(threads: int | None) -> Iterator[None]:
    """Run the block with ``threads`` torch intra-op threads (None: unchanged), then restore."""
    if threads is None or threads == torch.get_num_threads():
        yield
        return
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def worker(name: str, threads: int | None = REWARD_THREADS) -> ThreadPoolExecutor:
    """A one-thread executor whose torch ops use ``threads`` intra-op threads."""

    def init() -> None:
        if threads is not None:
            torch.set_num_threads(threads)

    return ThreadPoolExecutor(max_workers=1, thread_name_prefix=name, initializer=init)
