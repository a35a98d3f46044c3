"""Per-frame arrays on disk: :class:`FrameStack` reads a ``.npy`` artifact of shape (F, ...) a
window of frames at a time, and :class:`FrameWriter` writes one frame after another.

A long capture's frames (1 000 frames of 640 x 480 RGB, depth and masks are 3.4 GB) never
need to be in memory together: every stage reads them a frame or a window at a time. A
memory map would read them lazily too, but each page it touches stays in the process's resident
set until the map is dropped, so a pass over all frames ends with all of them resident; a
:class:`FrameStack` reads with ``pread`` into a fresh array, and what the caller lets go is
freed. The files are plain ``.npy`` (``numpy.load`` opens them).
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path
from typing import Any

import numpy as np


class FrameStack:
    """A read-only (F, ...) array in a C-order ``.npy`` file, read on indexing.

    Indexing takes what the stages use: ``stack[i]``, ``stack[a:b]`` (any step), an integer
    array of frames, and a tuple whose first entry is one of those followed by any numpy index
    on the frames (``stack[f, ::2, ::2]``, ``stack[:, y0:y1]``), applied frame by frame so
    only the result is ever allocated. ``np.asarray(stack)`` reads every frame. The file stays
    open while the stack lives, so it can be read after its folder is removed (POSIX).
    """

    def __init__(self, path: str | Path):
        self.path = Path(path)
        with open(self.path, "rb") as fh:
            version = np.lib.format.read_magic(fh)
            if version == (1, 0):
                shape, fortran, dtype = np.lib.format.read_array_header_1_0(fh)
            else:
                shape, fortran, dtype = np.lib.format.read_array_header_2_0(fh)
            self._offset = fh.tell()
        if fortran or dtype.hasobject or len(shape) < 1:
            raise ValueError(f"{self.path.name}: not a C-order array of plain frames")
        self.shape: tuple[int, ...] = tuple(int(n) for n in shape)
        self.dtype = np.dtype(dtype)
        self._frame_bytes = int(np.prod(self.shape[1:], dtype=np.int64)) * self.dtype.itemsize
        self._fd: int | None = os.open(self.path, os.O_RDONLY)
        if os.fstat(self._fd).st_size < self._offset + self._frame_bytes * self.shape[0]:
            self.close()
            raise ValueError(f"{self.path.name}: shorter than its header's {self.shape} {self.dtype}")

    # --- array-like surface
    @property
    def ndim(self) -> int:
        return len(self.shape)

    @property
    def nbytes(self) -> int:
        return self._frame_bytes * self.shape[0]

    def __len__(self) -> int:
        return self.shape[0]

    def __repr__(self) -> str:
        return f"FrameStack({str(self.path)!r}, shape={self.shape}, dtype={self.dtype})"

    def __array__(self, dtype: Any = None, copy: bool | None = None) -> np.ndarray:
        out = self.read(0, len(self))
        return out if dtype is None else out.astype(dtype, copy=False)

    def __getitem__(self, key: Any) -> np.ndarray:
        first, rest = (key[0], key[1:]) if isinstance(key, tuple) else (key, ())
        n = len(self)
        if isinstance(first, (int, np.integer)):
            f = int(first) + n if int(first) < 0 else int(first)
            if not 0 <= f < n:
                raise IndexError(f"frame {int(first)} out of range for {n} frames")
            frame = self.read(f, f + 1)[0]
            return frame[rest] if rest else frame
        if isinstance(first, slice):
            start, stop, step = first.indices(n)
            if step == 1 and not rest:
                return self.read(start, max(start, stop))
            frames = range(start, stop, step)
        elif first is Ellipsis:
            raise TypeError("FrameStack: index the frames first (stack[:, ...])")
        else:
            picked = np.asarray(first)
            if picked.dtype == bool:
                if picked.shape != (n,):
                    raise IndexError(f"boolean index of {picked.shape} for {n} frames")
                picked = np.flatnonzero(picked)
            if picked.ndim != 1 or not np.issubdtype(picked.dtype, np.integer):
                raise TypeError(f"FrameStack: unsupported frame index {first!r}")
            return self._gather([int(f) + n if f < 0 else int(f) for f in picked], rest)
        return self._gather(list(frames), rest)

    def _gather(self, frames: list[int], rest: tuple) -> np.ndarray:
        out: np.ndarray | None = None
        for i, f in enumerate(frames):
            frame = self[(f, *rest)]
            if out is None:
                out = np.empty((len(frames), *frame.shape), frame.dtype)
            out[i] = frame
        if out is None:  # no frame: the shape the index would give on an empty stack
            return np.empty((0, *self.shape[1:]), self.dtype)[(slice(None), *rest)]
        return out

    # --- reading
    def read(self, start: int, stop: int) -> np.ndarray:
        """Frames ``start:stop`` as a new array (one ``pread`` per call)."""
        if self._fd is None:
            raise ValueError(f"{self.path.name}: the stack is closed")
        start, stop = max(0, start), min(len(self), stop)
        out = np.empty((max(0, stop - start), *self.shape[1:]), self.dtype)
        view = out.reshape(-1).view(np.uint8).data
        done, where = 0, self._offset + start * self._frame_bytes
        while done < len(view):
            got = _pread_into(self._fd, view[done:], where + done)
            if got <= 0:
                raise OSError(f"{self.path.name}: file ended inside frame data")
            done += got
        return out

    def copy_to(self, path: str | Path) -> None:
        """This stack's file at ``path``: a hard link where the file system allows, else a copy
        (read through the open file, so it works after the original was removed)."""
        path = Path(path)
        try:
            if path.exists() and os.path.samefile(path, self.path):
                return
            os.link(self.path, path)
            return
        except OSError:
            pass
        if self._fd is None:
            raise ValueError(f"{self.path.name}: the stack is closed")
        with os.fdopen(os.dup(self._fd), "rb") as src, open(path, "wb") as dst:
            src.seek(0)
            shutil.copyfileobj(src, dst, 1 << 22)

    def close(self) -> None:
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None

    def __del__(self) -> None:
        self.close()


def _pread_into(fd: int, view: memoryview, offset: int) -> int:
    """Read into ``view`` from ``offset`` without moving the file position: ``preadv`` straight
    into the array (Linux, BSD), else ``pread`` and a copy (macOS)."""
    if hasattr(os, "preadv"):
        return os.preadv(fd, [view], offset)
    data = os.pread(fd, len(view), offset)
    view[: len(data)] = data
    return len(data)


class FrameWriter:
    """Writes an (F, ...) ``.npy`` file one frame after another (:meth:`add`), so a decoder never
    holds more than the frame it is on; :meth:`finish` checks that all F came and returns the
    file as a :class:`FrameStack`. ``transform`` runs on each frame before it is written."""

    def __init__(self, path: str | Path, shape: tuple[int, ...], dtype: Any):
        self.path, self.shape, self.dtype = Path(path), tuple(int(n) for n in shape), np.dtype(dtype)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fh = open(self.path, "wb")
        header = {"descr": np.lib.format.dtype_to_descr(self.dtype), "fortran_order": False, "shape": self.shape}
        np.lib.format.write_array_header_2_0(self._fh, header)
        self.written = 0

    def add(self, frame: np.ndarray) -> None:
        if self.written >= self.shape[0]:
            raise ValueError(f"{self.path.name}: more than {self.shape[0]} frames")
        frame = np.ascontiguousarray(frame, self.dtype)
        if frame.shape != self.shape[1:]:
            raise ValueError(f"{self.path.name}: frame {frame.shape}, the stack's are {self.shape[1:]}")
        self._fh.write(frame.reshape(-1).view(np.uint8).data)
        self.written += 1

    def finish(self) -> FrameStack:
        self._fh.close()
        if self.written != self.shape[0]:
            raise ValueError(f"{self.path.name}: {self.written} of {self.shape[0]} frames written")
        return FrameStack(self.path)

    def abort(self) -> None:
        self._fh.close()
        self.path.unlink(missing_ok=True)


#: What a capture's per-frame arrays are: in memory, or on disk (read a window at a time).
Frames = np.ndarray | FrameStack
