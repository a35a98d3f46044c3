"""Threads of the CPU stages: BLAS on one, and how many a stage's own thread pool may use.

Every BLAS product of the CPU stages is tall and thin: (n, 3) points times a 3 x 3 rotation,
plane hypotheses times points, 3 x 3 covariances. OpenBLAS splits such a product over its
threads, which then spin-wait for the next; measured on the 2-core machine under load, a
(300 000, 3) x (3, 3) float32 product took 85 ms of CPU on 2 threads and 10 ms on one, with the
same bits (the kernel per output element is the same). So the stages run with one BLAS thread.
"""

from __future__ import annotations

import functools
import os
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import TypeVar

from threadpoolctl import threadpool_limits

T = TypeVar("T")


@contextmanager
def one_thread() -> Iterator[None]:
    """BLAS (OpenBLAS, MKL, BLIS) on one thread inside the block; the previous limits after it."""
    with threadpool_limits(1, user_api="blas"):
        yield


def single_threaded(fn: Callable[..., T]) -> Callable[..., T]:
    """``fn`` run inside :func:`one_thread`."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs) -> T:
        with one_thread():
            return fn(*args, **kwargs)

    return wrapper


#: How many processes share this one's cores (:func:`share_cores`).
_SHARING = 1


def cpu_threads() -> int:
    """Threads a stage's own pool (decoding frames) may use: ``OMP_NUM_THREADS`` where set (a
    worker sets it from ``PROSE_CPU_THREADS``, default 1, so workers sharing a machine do not
    oversubscribe it), else the cores this process may run on, at most 4; divided among the
    processes that share them (:func:`share_cores`), at least 1."""
    value = os.environ.get("OMP_NUM_THREADS", "").strip()
    if value.isdigit() and int(value) >= 1:
        return max(1, int(value) // _SHARING)
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return max(1, min(cores, 4) // _SHARING)


@contextmanager
def share_cores(processes: int) -> Iterator[None]:
    """Inside the block (and in a process forked inside it) :func:`cpu_threads` counts this
    process's cores as shared by ``processes`` (two captures parsed side by side)."""
    global _SHARING
    before, _SHARING = _SHARING, processes
    try:
        yield
    finally:
        _SHARING = before
