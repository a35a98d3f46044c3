"""Artifact I/O: JSON documents and NPY / NPZ arrays, written atomically (temp file + rename),
and the folder layout of stage artifacts (:class:`ArtifactCache`).

Stages exchange only these formats (never pickles): a reader can open any artifact with
``json`` and ``numpy.load(..., allow_pickle=False)``.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np


def _atomic_target(path: Path):
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    return Path(tmp)


def write_json(path: str | Path, doc: Any) -> Path:
    """Write ``doc`` as indented UTF-8 JSON; the file appears complete or not at all."""
    path = Path(path)
    tmp = _atomic_target(path)
    try:
        tmp.write_text(json.dumps(doc, indent=1, allow_nan=False) + "\n", encoding="utf-8")
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


#: False: :func:`write_npz` never compresses, in this process (a forked child that hands its
#: outputs to its parent through a private folder, :mod:`prose.fork`: zlib there costs time only).
COMPRESS = True


def write_npz(path: str | Path, compress: bool = False, **arrays: np.ndarray) -> Path:
    """Write named arrays as ``.npz`` (object arrays refused; ``compress``: zlib, where
    :data:`COMPRESS`); atomic like :func:`write_json`."""
    compress = compress and COMPRESS
    path = Path(path)
    for name, arr in arrays.items():
        if np.asarray(arr).dtype == object:
            raise TypeError(f"{path.name}: array {name!r} has dtype object; artifacts hold plain arrays only")
    tmp = _atomic_target(path)
    try:
        with open(tmp, "wb") as fh:
            # numpy's stubs take **arrays as possibly naming savez's own allow_pickle (a bool) keyword
            (np.savez_compressed if compress else np.savez)(fh, **arrays)  # type: ignore[arg-type]
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def read_npz(path: str | Path) -> dict[str, np.ndarray]:
    with np.load(Path(path), allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def write_bytes(path: str | Path, data: bytes) -> Path:
    """Write raw bytes (an encoded image next to a JSON artifact); atomic like :func:`write_json`."""
    path = Path(path)
    tmp = _atomic_target(path)
    try:
        tmp.write_bytes(data)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def write_npy(path: str | Path, array: np.ndarray) -> Path:
    """Write one array as ``.npy`` (object arrays refused); atomic like :func:`write_json`. Read it
    back with :func:`read_npy`, which maps it instead of reading it."""
    path = Path(path)
    if np.asarray(array).dtype == object:
        raise TypeError(f"{path.name}: dtype object; artifacts hold plain arrays only")
    tmp = _atomic_target(path)
    try:
        with open(tmp, "wb") as fh:
            np.save(fh, np.ascontiguousarray(array), allow_pickle=False)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def read_npy(path: str | Path) -> np.ndarray:
    """A read-only memory map of a ``.npy`` artifact, read from disk where used (per-frame arrays
    are read with :class:`prose.io.frames.FrameStack` instead, whose reads are freed after use)."""
    return np.load(Path(path), mmap_mode="r", allow_pickle=False)


class ArtifactCache:
    """Stage artifacts in ``root/<stage>/<key>/``, one folder per stage output (``key`` hashes the
    stage's inputs and configuration, ``prose.chain.stage_key``).

    A folder is published by renaming a finished staging folder onto its key, so it appears
    complete or not at all; an existing folder means the stage is done for those inputs and that
    configuration. ``prose register --artifacts DIR`` and the service's store (``jobs.store``) share
    this layout, so either reuses what the other computed.
    """

    def __init__(self, root: str | Path):
        self.root = Path(root).resolve()

    def path(self, stage: str, key: str) -> Path:
        return self.root / plain_name(stage, "stage") / plain_name(key, "artifact key")

    def has(self, stage: str, key: str) -> bool:
        return self.path(stage, key).is_dir()

    @contextmanager
    def publish(self, stage: str, key: str) -> Iterator[Path]:
        """Yield an empty staging folder; on success it becomes ``path(stage, key)`` atomically.
        When another process published the same key first, this output is discarded (both were
        computed from the same inputs and configuration)."""
        final = self.path(stage, key)
        final.parent.mkdir(parents=True, exist_ok=True)
        staging = final.parent / f".{key}.{uuid.uuid4().hex}.tmp"
        staging.mkdir()
        try:
            yield staging
            try:
                os.rename(staging, final)
            except OSError:
                if not final.is_dir():
                    raise
        finally:
            shutil.rmtree(staging, ignore_errors=True)


def plain_name(value: str, what: str) -> str:
    """``value`` when it is a single path component (no separator, not '.' or '..')."""
    if not value or any(c in value for c in "/\\\0") or value in (".", ".."):
        raise ValueError(f"invalid {what} {value!r}")
    return value
