"""BLAS threads for the CPU stages: one.

Every BLAS product of the CPU stages is tall and thin: (n, 3) points times a 3 x 3 rotation,
plane hypotheses times points, 3 x 3 covariances. OpenBLAS splits such a product over its
threads, which then spin-wait for the next; measured on the 2-core machine under load, a
(300 000, 3) x (3, 3) float32 product took 85 ms of CPU on 2 threads and 10 ms on one, with the
same bits (the kernel per output element is the same). So the stages run with one BLAS thread.
"""

from __future__ import annotations

import functools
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
