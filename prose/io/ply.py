"""Coloured point clouds as binary little-endian PLY (what viewers such as MeshLab and Open3D
open): ``x, y, z`` float32 and ``red, green, blue`` uint8 per vertex, nothing else."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from prose.io.artifacts import write_bytes

_VERTEX = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1")])
_HEADER = (
    "ply\nformat binary_little_endian 1.0\nelement vertex {n}\n"
    "property float x\nproperty float y\nproperty float z\n"
    "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n"
)


def write_ply(path: str | Path, points: np.ndarray, colors: np.ndarray) -> Path:
    """Write (N, 3) points (metres) with (N, 3) uint8 colours; atomic."""
    points, colors = np.asarray(points), np.asarray(colors)
    if points.ndim != 2 or points.shape[1] != 3 or colors.shape != points.shape:
        raise ValueError(f"write_ply: points {points.shape} and colors {colors.shape} must both be (N, 3)")
    rec = np.empty(len(points), dtype=_VERTEX)
    for i, axis in enumerate("xyz"):
        rec[axis] = points[:, i]
    for i, channel in enumerate(("red", "green", "blue")):
        rec[channel] = colors[:, i]
    return write_bytes(path, _HEADER.format(n=len(points)).encode("ascii") + rec.tobytes())


def read_ply(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """(points (N, 3) float32, colors (N, 3) uint8) of a file written by :func:`write_ply`."""
    data = Path(path).read_bytes()
    end = data.find(b"end_header\n")
    header = data[:end].decode("ascii", errors="replace").splitlines() if end >= 0 else []
    counts = [line.split()[2] for line in header if line.startswith("element vertex ")]
    if not counts or _HEADER.format(n=counts[0]).encode("ascii") != data[: end + len("end_header\n")]:
        raise ValueError(f"{path}: not a PLY file of the layout write_ply writes")
    rec = np.frombuffer(data, dtype=_VERTEX, count=int(counts[0]), offset=end + len("end_header\n"))
    points = np.stack([rec[a] for a in "xyz"], axis=1)
    colors = np.stack([rec[c] for c in ("red", "green", "blue")], axis=1)
    return points, colors
