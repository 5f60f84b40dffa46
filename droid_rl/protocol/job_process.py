"""What every job of the protocol does to its own process (droid_rl.protocol.jobs.run_job): its
global RNGs seeded from the unit's seed, its BLAS pinned to one thread, and its memory handed back
after it, so that a job's result and footprint depend on its arguments only, not on the jobs that
ran before it in the same process (the local backend, or a reused Ray worker)."""

from __future__ import annotations

import contextlib
import ctypes
import gc
import random
from collections.abc import Iterator

import numpy as np
import torch

__all__ = ["released_after", "seed_unit", "single_threaded_blas"]


def seed_unit(seed: int) -> None:
    """Every global RNG a job may touch, seeded from the unit's own seed: a job's result depends
    on its inputs only, not on which jobs ran before it in the same process (local backend, or a
    reused Ray worker)."""
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def single_threaded_blas() -> None:
    """numpy's and scipy's BLAS (and OpenMP) on one thread in this process, whatever
    ``OMP_NUM_THREADS`` was when they loaded: a multi-threaded BLAS sums in another order and
    changes the last digit of, e.g., the reward correlations, so a job run inside another program
    (a test, a notebook) that loaded numpy first would not match a Ray worker."""
    from threadpoolctl import threadpool_limits

    threadpool_limits(1)


def _trim_heap() -> None:
    try:
        ctypes.CDLL(None).malloc_trim(0)
    except (AttributeError, OSError):
        pass


@contextlib.contextmanager
def released_after() -> Iterator[None]:
    """Run a job, then collect the reference cycles it left and trim the heap, scanning only the
    objects created inside.

    Two things kept a local sweep's resident memory growing from job to job (measured by
    ``benchmarks/mars_memory.py``; docs/speed.md "Memory"): each downstream CQL run leaves its
    replay buffer in reference cycles, which Python's collector frees only when it next runs, and
    glibc keeps freed heap memory mapped. A collection and a ``malloc_trim`` after every job bring
    the process back to its baseline (where the C library has no ``malloc_trim``, not glibc, only
    the collection runs).

    A full collection walks every object the process holds: torch's, scipy's and matplotlib's
    modules make that about a quarter of a second, which is nothing beside a job of the paper's
    sizes but about half of a tiny protocol run's sweep (56 jobs; docs/speed.md). Everything alive when the job starts
    is frozen out of the collector's way meanwhile (``gc.freeze``, so the collection sees the
    job's objects only) and thawed after; it is collected as usual later on. A process that froze
    objects itself (e.g. before forking) keeps them frozen: then the collection is a full one."""
    own = gc.get_freeze_count() == 0  # thawing must not undo a freeze that is not ours
    if own:
        gc.freeze()
    try:
        yield
    finally:
        gc.collect()
        if own:
            gc.unfreeze()
        _trim_heap()
