"""The C allocator of the processes that run stages: freed memory kept for the next temporary.

The stages make and drop numpy temporaries of one to thirty megabytes, many times a capture
(decoded frames, voxel sums, neighbour lists, blocks of distance matrices). With glibc's
defaults such a block is either mapped for itself (``mmap``) and unmapped when freed, or it sits
at the top of the heap, which is given back to the kernel once more than the trim threshold is
free there. Either way the next temporary of that size has its pages faulted in and zeroed by
the kernel again: system CPU, which the stages' own timings do not show.
:func:`reuse_freed_memory` sets the mmap threshold to 32 MiB (the largest glibc accepts) and the
trim threshold to 1 GiB, so blocks under 32 MiB come from the heap and stay there when freed,
for the next one. Larger blocks are still mapped and unmapped.

Measured with ``prose register --one-process`` on default-suite pairs (docs/pipeline.md, "Sixth
round"): system CPU 0.40 to 0.41 s a pair against 0.54 to 0.66 s, the same user CPU and peak
RSS. Setting only one of the two is worse than setting neither: setting either ends glibc's
adjustment of both, so the other stays at its 128 KiB start.

A process that runs many jobs and keeps its memory between them (the GPU worker) gives the free
heap back after each job (:func:`release_free_memory`). Nothing is changed where the C library
is not glibc, or where the environment already sets the allocator (``GLIBC_TUNABLES`` with a
``glibc.malloc`` setting, or ``MALLOC_MMAP_THRESHOLD_`` / ``MALLOC_TRIM_THRESHOLD_``): a
deployment's own choice wins.
"""

from __future__ import annotations

import ctypes
import os

#: mallopt parameters (glibc's malloc.h)
M_TRIM_THRESHOLD = -1
M_MMAP_THRESHOLD = -3

MMAP_THRESHOLD_BYTES = 32 << 20
TRIM_THRESHOLD_BYTES = 1 << 30

_ENV_SETTINGS = ("MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_", "MALLOC_TOP_PAD_")


def _glibc() -> ctypes.CDLL | None:
    try:
        if not os.confstr("CS_GNU_LIBC_VERSION"):
            return None
    except (ValueError, OSError, AttributeError):  # not glibc, or no confstr on this platform
        return None
    return ctypes.CDLL(None)


def environment_sets_allocator(environ: dict[str, str] | os._Environ[str] = os.environ) -> bool:
    """Whether the environment already chooses glibc's malloc settings."""
    return "glibc.malloc." in environ.get("GLIBC_TUNABLES", "") or any(k in environ for k in _ENV_SETTINGS)


def reuse_freed_memory() -> bool:
    """Keep freed blocks under 32 MiB for reuse (module docstring); True when the settings were
    made, False where nothing was changed (not glibc, or the environment's own settings)."""
    libc = _glibc()
    if libc is None or environment_sets_allocator():
        return False
    return bool(libc.mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES)) and bool(
        libc.mallopt(M_TRIM_THRESHOLD, TRIM_THRESHOLD_BYTES)
    )


def release_free_memory() -> None:
    """Give the heap's free memory back to the kernel (glibc's ``malloc_trim``); nothing elsewhere."""
    libc = _glibc()
    if libc is not None:
        libc.malloc_trim(0)
