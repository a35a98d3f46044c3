"""Local point descriptors of registration (method.md §6): FPFH, which needs no weights.

Registration matches the descriptors of two instances (or, in the full-cloud fallback, of two
whole clouds) by mutual nearest neighbour and fits RANSAC. All radii are metric: a non-metric
capture must be brought to the reference's scale first (:mod:`prose.stages.registration.scale`
does it when it estimates Sim(3)). FPFH is computed here with numpy and scipy's k-d tree, as
Open3D computes it: importing Open3D cost 0.9 s of CPU per process, a fifth of a whole pair's
registration on the CPU path.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from scipy import sparse
from scipy.spatial import cKDTree

from prose.normals import estimate_normals, hybrid_neighbours
from prose.stages.voxels import voxel_centroids, voxel_keys

#: The descriptor registration uses (reported as the result's ``backends.descriptor``).
DESCRIPTOR = "fpfh"

#: Neighbour caps of the normal and FPFH searches (Open3D's usual 30 / 100).
NORMAL_MAX_NN = 30
FPFH_MAX_NN = 100


def descriptor_voxel(point_sets: Sequence[np.ndarray], voxel: float, max_points: int) -> float:
    """The descriptor voxel of one pair: ``voxel``, enlarged by steps of 1.25x until every set
    (N_i, 3) occupies at most ``max_points`` cells (at most 12 steps, ~14x). Both instances of
    a pair must be described alike, so the voxel is shared. Open3D's FPFH costs grow with all
    points of the cloud (each needs its own histogram), not only with the keypoints, so this,
    not a keypoint subset, bounds the time of a large instance."""
    for _ in range(12):
        if all(len(np.unique(voxel_keys(np.asarray(p, np.float64), voxel))) <= max_points for p in point_sets):
            break
        voxel *= 1.25
    return voxel


def fpfh_features(
    points: np.ndarray, voxel: float, max_points: int | None = None, seed: int = 0
) -> tuple[np.ndarray, np.ndarray]:
    """FPFH descriptors of a cloud.

    points: (N, 3). The cloud is voxel-downsampled at ``voxel`` (centroids on the fixed grid of
    :mod:`prose.stages.voxels`); normals come from a hybrid search of radius 2 * voxel and are
    oriented away from the cloud's centroid (a rotation-invariant rule, so both captures orient
    the same surface alike); FPFH uses radius 5 * voxel (:func:`fpfh`). When more than
    ``max_points`` points remain, descriptors are computed only at a seeded random subset of
    that many (each still over its full neighbourhood).
    Returns ``(points_down (M, 3) float64, features (M, 33) float64)``; points whose descriptor
    is all zero (no neighbours) are dropped. Fewer than 3 points give two empty arrays.
    """
    pts = np.asarray(points, np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or not np.isfinite(pts).all():
        raise ValueError(f"fpfh_features points: expected a finite (N, 3) array, got shape {pts.shape}")
    empty = (np.zeros((0, 3)), np.zeros((0, 33)))
    if voxel <= 0:
        raise ValueError(f"fpfh_features: voxel must be positive, got {voxel}")
    if len(pts) < 3:
        return empty
    down = voxel_centroids(pts, voxel)
    if len(down) < 3:
        return empty
    normals = estimate_normals(down, 2.0 * voxel, NORMAL_MAX_NN)
    outward = np.einsum("ni,ni->n", down - down.mean(axis=0), normals) < 0
    normals[outward] *= -1.0
    keys = np.arange(len(down))
    if max_points is not None and len(down) > max_points:
        keys = np.sort(np.random.default_rng(seed).choice(len(down), int(max_points), replace=False))
    feats = fpfh(down, normals, 5.0 * voxel, FPFH_MAX_NN, keys)
    keep = np.isfinite(feats).all(axis=1) & (np.abs(feats).sum(axis=1) > 0)
    return down[keys[keep]], feats[keep]


_BINS = 11  # per angle: 3 x 11 = 33 values
_ROWS = 2048  # points per block of pair features (their (rows, max_nn, 3) temporaries stay small)


def fpfh(points: np.ndarray, normals: np.ndarray, radius: float, max_nn: int, keys: np.ndarray) -> np.ndarray:
    """(len(keys), 33) FPFH (Rusu et al. 2009, as Open3D computes it) of ``points[keys]``, with
    the neighbourhoods of a hybrid search (``max_nn`` nearest within ``radius``).

    The simplified histogram (SPFH) of a point bins, over its neighbours, the three angles of
    each pair (:func:`pair_features`) into 11 bins each, every neighbour adding 100 / (their
    number). A key's FPFH is the sum of its neighbours' SPFH weighted by 1 / squared distance,
    each 11-bin group scaled to sum to 100, plus its own SPFH; a point without neighbours has
    zeros."""
    tree = cKDTree(points)
    idx, d2, found = hybrid_neighbours(tree, points[keys], radius, max_nn)
    found[:, 0] = False  # the nearest is the point itself
    spfh = np.zeros((len(points), 3 * _BINS))
    for start in range(0, len(keys), _ROWS):
        part = slice(start, start + _ROWS)
        spfh[keys[part]] = _spfh(points, normals, keys[part], idx[part], found[part])
    others = np.setdiff1d(idx[found], keys)  # neighbours of keys that are not keys: their SPFH too
    for start in range(0, len(others), _ROWS):
        rows = others[start : start + _ROWS]
        nb, _, near = hybrid_neighbours(tree, points[rows], radius, max_nn)
        near[:, 0] = False
        spfh[rows] = _spfh(points, normals, rows, nb, near)
    # The weighted sum over neighbours as one sparse product (row i: its neighbours in search
    # order, weight 1 / squared distance); a coincident or missing neighbour adds nothing.
    counted = found & (d2 > 0)
    rows, cols = np.nonzero(counted)
    weights = sparse.csr_matrix(
        (1.0 / d2[rows, cols], idx[rows, cols], np.searchsorted(rows, np.arange(len(keys) + 1))),
        shape=(len(keys), len(points)),
    )
    acc = weights @ spfh
    groups = acc.reshape(len(keys), 3, _BINS)
    total = groups.sum(axis=2, keepdims=True)
    groups *= np.where(total != 0, 100.0 / np.where(total != 0, total, 1.0), 0.0)
    out = groups.reshape(len(keys), 3 * _BINS) + spfh[keys]
    out[~found.any(axis=1)] = 0.0
    return out


def _spfh(points: np.ndarray, normals: np.ndarray, rows: np.ndarray, idx: np.ndarray, found: np.ndarray) -> np.ndarray:
    """(len(rows), 33) SPFH of ``points[rows]`` (:func:`fpfh`), given their hybrid neighbours
    ``idx`` (rows, K) and the mask ``found`` of those to count (the point itself excluded)."""
    count = found.sum(axis=1)
    r, k = np.nonzero(found)  # the pairs that count, row-major: no work on the padding
    a, b = rows[r], idx[r, k]
    angles = pair_features(points[a], normals[a], points[b], normals[b])
    incr = (100.0 / np.maximum(count, 1))[r]
    lows, spans = (-np.pi, -1.0, -1.0), (2 * np.pi, 2.0, 2.0)
    flat = np.zeros(len(rows) * 3 * _BINS)
    for g, (angle, low, span) in enumerate(zip(angles, lows, spans)):
        bins = np.clip(np.floor(_BINS * (angle - low) / span), 0, _BINS - 1).astype(np.int64)
        flat += np.bincount(r * 3 * _BINS + g * _BINS + bins, weights=incr, minlength=len(flat))
    return flat.reshape(len(rows), 3 * _BINS)


def pair_features(
    p1: np.ndarray, n1: np.ndarray, p2: np.ndarray, n2: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The three FPFH angles of point pairs (broadcast (..., 3) arrays): theta in [-pi, pi],
    alpha and phi in [-1, 1]. The pair is read from the point whose normal is closer to
    perpendicular to the line joining them (Darboux frame u = its normal, v = d x u / |d x u|,
    w = u x v); coincident points, or a normal along the line, give zeros. Written per
    coordinate: the (rows, neighbours) planes stay contiguous (np.cross and einsum on a last axis
    of 3 cost twice as much)."""
    p1, n1, p2, n2 = np.broadcast_arrays(p1, n1, p2, n2)
    dx, dy, dz = (p2[..., i] - p1[..., i] for i in range(3))
    length = np.sqrt(dx * dx + dy * dy + dz * dz)
    safe = np.where(length > 0, length, 1.0)
    a1 = (n1[..., 0] * dx + n1[..., 1] * dy + n1[..., 2] * dz) / safe
    a2 = (n2[..., 0] * dx + n2[..., 1] * dy + n2[..., 2] * dz) / safe
    swap = np.arccos(np.minimum(np.abs(a1), 1.0)) > np.arccos(np.minimum(np.abs(a2), 1.0))
    sign = np.where(swap, -1.0, 1.0)
    ux, uy, uz = (np.where(swap, n2[..., i], n1[..., i]) for i in range(3))
    ox, oy, oz = (np.where(swap, n1[..., i], n2[..., i]) for i in range(3))
    dx, dy, dz = dx * sign, dy * sign, dz * sign
    phi = np.where(swap, -a2, a1)
    vx, vy, vz = dy * uz - dz * uy, dz * ux - dx * uz, dx * uy - dy * ux  # v = d x u
    v_norm = np.sqrt(vx * vx + vy * vy + vz * vz)
    degenerate = (length == 0) | (v_norm == 0)
    scale = 1.0 / np.where(v_norm > 0, v_norm, 1.0)
    vx, vy, vz = vx * scale, vy * scale, vz * scale
    wx, wy, wz = uy * vz - uz * vy, uz * vx - ux * vz, ux * vy - uy * vx  # w = u x v
    alpha = vx * ox + vy * oy + vz * oz
    theta = np.arctan2(wx * ox + wy * oy + wz * oz, ux * ox + uy * oy + uz * oz)
    return tuple(np.where(degenerate, 0.0, x) for x in (theta, alpha, phi))  # type: ignore[return-value]
