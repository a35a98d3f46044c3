"""Artifact I/O: JSON documents and NPZ arrays, written atomically (temp file + rename).

Stages exchange only these two formats (never pickles): a reader can open any artifact with
``json`` and ``numpy.load(..., allow_pickle=False)``.
"""

from __future__ import annotations

import json
import os
import tempfile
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


def write_npz(path: str | Path, compress: bool = False, **arrays: np.ndarray) -> Path:
    """Write named arrays as ``.npz`` (object arrays refused); atomic like :func:`write_json`."""
    path = Path(path)
    for name, arr in arrays.items():
        if np.asarray(arr).dtype == object:
            raise TypeError(f"{path.name}: array {name!r} has dtype object; artifacts hold plain arrays only")
    tmp = _atomic_target(path)
    try:
        with open(tmp, "wb") as fh:
            (np.savez_compressed if compress else np.savez)(fh, **arrays)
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
