"""Voxel grids of point clouds: cell keys, the voxel of every point, and means per voxel.

Every grid here is the fixed grid ``floor(x / voxel)``: keys do not depend on which points are
passed, so subsets of one cloud share voxels. Voxels always come out sorted by key (x, then y,
then z), the order ``np.unique`` of the keys gives, and sums run over the points in their
order, so :func:`voxel_index` returns exactly what ``np.unique`` would, several times faster.
"""

from __future__ import annotations

import numpy as np

_OFFSET = 1 << 20  # keys hold x, y, z as 21-bit fields: +-2^20 voxels around the origin
_PACK_BITS = 62  # a point's cell in the bounding box and its index share one int64 sort key
_BLOCK = 1 << 18  # points per block of key computation (its temporaries stay in cache)
#: Bounding boxes up to this many cells are indexed with a dense table (5 bytes a cell, 40 MB)
#: instead of a sort; 8 frames of a room walk at 2 cm are about 2 M cells.
_DENSE_CELLS = 1 << 23


def voxel_keys(points: np.ndarray, voxel: float) -> np.ndarray:
    """(N,) int64 key of each point's voxel on the fixed grid ``floor(x / voxel)``."""
    return _keys_of_cells(_cells(points, voxel), voxel)


def _cells(points: np.ndarray, voxel: float) -> np.ndarray:
    return np.floor(points / voxel).astype(np.int64)


def _keys_of_cells(cells: np.ndarray, voxel: float) -> np.ndarray:
    grid = cells + _OFFSET
    if len(grid) and (grid.min() < 0 or grid.max() >= 1 << 21):
        raise ValueError(f"points lie beyond ±{_OFFSET * voxel:.0f} m of the origin at voxel {voxel} m")
    return (grid[:, 0] << 42) | (grid[:, 1] << 21) | grid[:, 2]


def voxel_centroids(points: np.ndarray, voxel: float) -> np.ndarray:
    """(M, 3) float64 centroids of the occupied ``voxel`` cells of ``points`` (sorted by cell)."""
    points = np.asarray(points, np.float64).reshape(-1, 3)
    if len(points) == 0:
        return points
    inverse, counts = voxel_index(points, voxel)
    return cell_means(points, inverse, counts)


def cell_means(values: np.ndarray, inverse: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """(Q, 3) float64 mean of ``values`` (N, 3) per cell ``inverse`` (N,)."""
    q = counts.size
    sums = np.stack([np.bincount(inverse, weights=values[:, i], minlength=q) for i in range(3)], axis=1)
    return sums / counts[:, None]


def voxel_index(points: np.ndarray, voxel: float) -> tuple[np.ndarray, np.ndarray]:
    """inverse (N,) int32 voxel of each point, counts (Q,) int64 points per voxel: exactly
    ``np.unique(voxel_keys(points, voxel), return_inverse=True, return_counts=True)[1:]``
    (:func:`voxel_cells` also gives the voxels' keys)."""
    inverse, counts, _ = voxel_cells(points, voxel)
    return inverse, counts


def voxel_cells(points: np.ndarray, voxel: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """inverse (N,) int32, counts (Q,) int64 and keys (Q,) int64 of the occupied voxels, sorted:
    exactly ``np.unique(voxel_keys(points, voxel), return_inverse=True, return_counts=True)``
    with the keys last.

    Why not that: its index sort (argsort) of millions of keys runs out of cache. Here each
    point's cell within the cloud's bounding box and its index are packed into one int64, so a
    value sort (several times faster) gives the same order; keys are built in blocks so no
    (N, 3) integer copy is made. A box of at most :data:`_DENSE_CELLS` cells (a chunk of frames
    at the geometry's voxel) needs no sort at all (:func:`_dense_cells`); a box too large to
    pack falls back to ``np.unique``.
    """
    n = len(points)
    if n == 0:
        return np.zeros(0, np.int32), np.zeros(0, np.int64), np.zeros(0, np.int64)
    lo, hi = _cell_bounds(points, voxel)
    shape = hi - lo + 1
    if float(np.prod(shape, dtype=np.float64)) <= _DENSE_CELLS:
        return _dense_cells(points, voxel, lo, shape)
    index_bits = max(int(n - 1).bit_length(), 1)
    if int(np.prod(shape, dtype=np.float64) - 1).bit_length() + index_bits > _PACK_BITS:
        keys, inverse, counts = np.unique(voxel_keys(points, voxel), return_inverse=True, return_counts=True)
        return inverse.astype(np.int32).ravel(), counts, keys
    packed = np.empty(n, np.int64)
    for start in range(0, n, _BLOCK):
        cells = _cells(points[start : start + _BLOCK], voxel) - lo
        linear = (cells[:, 0] * shape[1] + cells[:, 1]) * shape[2] + cells[:, 2]
        packed[start : start + len(cells)] = (linear << index_bits) | np.arange(start, start + len(cells))
    packed.sort()
    order = packed & ((1 << index_bits) - 1)
    packed >>= index_bits  # now the sorted cells
    first = np.empty(n, bool)
    first[0] = True
    np.not_equal(packed[1:], packed[:-1], out=first[1:])
    inverse = np.empty(n, np.int32)
    inverse[order] = np.cumsum(first, dtype=np.int32) - 1
    starts = np.flatnonzero(first)
    linear = packed[starts]  # the occupied cells, linear in the box, increasing: so are their keys
    cells = np.stack(np.unravel_index(linear, tuple(int(x) for x in shape)), axis=1) + lo
    return inverse, np.diff(np.append(starts, n)), _keys_of_cells(cells, voxel)


def _dense_cells(
    points: np.ndarray, voxel: float, lo: np.ndarray, shape: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`voxel_cells` by marking the occupied cells of the bounding box (``shape`` cells
    from ``lo``) in a dense table: the marked cells in table order are the voxels sorted by key
    (the table is linear in x, then y, then z), and a cell's rank among them is its voxel."""
    n_cells = int(np.prod(shape))  # <= _DENSE_CELLS: linear ids and cells fit int32
    linear = np.empty(len(points), np.int32)
    base = lo.astype(points.dtype)
    ny, nz = np.int32(shape[1]), np.int32(shape[2])
    for start in range(0, len(points), _BLOCK):
        # floor(x / voxel) as _cells computes it, offset in floating point: whole numbers, exact.
        cells = (np.floor(points[start : start + _BLOCK] / voxel) - base).astype(np.int32)
        linear[start : start + len(cells)] = (cells[:, 0] * ny + cells[:, 1]) * nz + cells[:, 2]
    marked = np.zeros(n_cells, bool)
    marked[linear] = True
    occupied = np.flatnonzero(marked)
    rank = np.empty(n_cells, np.int32)  # read only where marked
    rank[occupied] = np.arange(len(occupied), dtype=np.int32)
    inverse = rank[linear]
    cells = np.stack(np.unravel_index(occupied, tuple(int(x) for x in shape)), axis=1) + lo
    return inverse, np.bincount(inverse, minlength=len(occupied)), _keys_of_cells(cells, voxel)


def _cell_bounds(points: np.ndarray, voxel: float) -> tuple[np.ndarray, np.ndarray]:
    """Lowest and highest cell (3,) int64 of ``points``; refuses cells beyond the key range.
    floor(x / voxel) is monotone in x, so the extreme cells are those of the extreme coordinates."""
    lo = _cells(np.array([[points[:, i].min() for i in range(3)]], points.dtype), voxel)[0]
    hi = _cells(np.array([[points[:, i].max() for i in range(3)]], points.dtype), voxel)[0]
    if lo.min() < -_OFFSET or hi.max() >= _OFFSET:
        raise ValueError(f"points lie beyond ±{_OFFSET * voxel:.0f} m of the origin at voxel {voxel} m")
    return lo, hi


class VoxelAccumulator:
    """Voxel means of a cloud that arrives in chunks (frames): memory grows with the voxels, not
    with the points, so a capture's cost in memory is bounded by the room, not by its length.

    :meth:`add` gives each point of a chunk its voxel's provisional id (order of first sight);
    :meth:`finish` gives the table from provisional ids to the final voxels, which are sorted by
    key as :func:`voxel_index` sorts them, with their centroids, mean colours and counts.
    """

    def __init__(self, voxel: float):
        self.voxel = voxel
        self._keys = np.zeros(0, np.int64)  # every key seen, sorted
        self._ids = np.zeros(0, np.int32)  # provisional id of each of those keys
        # Per provisional id: x, y, z, r, g, b sums and counts, in buffers that grow by doubling
        # (one copy per doubling, not one per chunk); the first n_voxels rows are used.
        self._sums = np.zeros((0, 6), np.float64)
        self._counts = np.zeros(0, np.int64)
        self._n = 0

    @property
    def n_voxels(self) -> int:
        return self._n

    def _grow(self, n: int) -> None:
        if n > len(self._counts):
            size = max(n, 2 * len(self._counts), 1024)
            sums, counts = np.zeros((size, 6), np.float64), np.zeros(size, np.int64)
            sums[: self._n], counts[: self._n] = self._sums[: self._n], self._counts[: self._n]
            self._sums, self._counts = sums, counts
        self._n = n

    def add(self, points: np.ndarray, colors: np.ndarray) -> np.ndarray:
        """(n,) int32 provisional voxel id of each of ``points`` (n, 3) with ``colors`` (n, 3)."""
        if len(points) == 0:
            return np.zeros(0, np.int32)
        inverse, _, chunk_keys = voxel_cells(points, self.voxel)  # cells in key order, as np.unique gives them
        pos = np.searchsorted(self._keys, chunk_keys)
        seen = pos < len(self._keys)
        seen[seen] = self._keys[pos[seen]] == chunk_keys[seen]
        ids = np.empty(len(chunk_keys), np.int32)
        ids[seen] = self._ids[pos[seen]]
        new = ~seen
        start = self.n_voxels
        ids[new] = np.arange(start, start + int(new.sum()), dtype=np.int32)
        self._keys = np.insert(self._keys, pos[new], chunk_keys[new])  # positions of the old array: stays sorted
        self._ids = np.insert(self._ids, pos[new], ids[new])
        self._grow(start + int(new.sum()))
        m = len(chunk_keys)
        self._counts[ids] += np.bincount(inverse, minlength=m)
        for c in range(3):
            self._sums[ids, c] += np.bincount(inverse, weights=points[:, c], minlength=m)
            self._sums[ids, 3 + c] += np.bincount(inverse, weights=colors[:, c], minlength=m)
        return ids[inverse]

    def finish(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """table (V,) int32 final voxel of each provisional id, centroids (V, 3) float32, mean
        colours (V, 3) uint8 and counts (V,) int32, voxels sorted by key."""
        table = np.empty(self.n_voxels, np.int32)
        table[self._ids] = np.arange(self.n_voxels, dtype=np.int32)
        counts = self._counts[: self._n][self._ids]
        means = self._sums[: self._n][self._ids] / np.maximum(counts, 1)[:, None]
        colors = np.clip(np.round(means[:, 3:]), 0, 255).astype(np.uint8)
        return table, means[:, :3].astype(np.float32), colors, counts.astype(np.int32)
