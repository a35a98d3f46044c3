"""Surface normals of point clouds: the smallest principal axis of each point's neighbourhood.

A neighbourhood is a hybrid search, as Open3D's ``KDTreeSearchParamHybrid``: the ``max_nn``
nearest points within ``radius``, the point itself included (scipy's ``cKDTree``). Normals are
unoriented (their sign is arbitrary); callers orient them by their own rule.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree


def hybrid_neighbours(
    tree: cKDTree, queries: np.ndarray, radius: float, max_nn: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Indices (M, K) int64, squared distances (M, K) float64 and a mask (M, K) of the ``max_nn``
    nearest points of ``tree`` within ``radius`` of each query, nearest first (K = max_nn; where
    fewer are near the rest are masked, index 0 and distance inf)."""
    dist, idx = tree.query(queries, k=max_nn, distance_upper_bound=radius)
    dist, idx = dist.reshape(len(queries), max_nn), idx.reshape(len(queries), max_nn)
    found = idx < tree.n
    return np.where(found, idx, 0), np.where(found, dist * dist, np.inf), found


def estimate_normals(points: np.ndarray, radius: float, max_nn: int) -> np.ndarray:
    """(N, 3) float64 unit normals of ``points`` (N, 3) over each point's hybrid neighbourhood
    (:func:`neighbourhood_normals`)."""
    pts = np.asarray(points, np.float64)
    if len(pts) == 0:
        return np.zeros((0, 3))
    idx, _, found = hybrid_neighbours(cKDTree(pts), pts, radius, max_nn)
    return neighbourhood_normals(pts, idx, found)


def neighbourhood_normals(points: np.ndarray, idx: np.ndarray, found: np.ndarray) -> np.ndarray:
    """(M, 3) unit normals from neighbourhoods ``idx`` (M, K) into ``points`` masked by ``found``
    (:func:`hybrid_neighbours`): the eigenvector of the smallest eigenvalue of each
    neighbourhood's covariance; fewer than 3 neighbours (the point itself included) give +z."""
    n = found.sum(axis=1)
    w = found / np.maximum(n, 1)[:, None]
    nbrs = points[idx]  # (M, K, 3)
    mean = np.einsum("nk,nki->ni", w, nbrs)
    centred = nbrs - mean[:, None, :]
    cov = np.einsum("nk,nki,nkj->nij", w, centred, centred)
    normals = np.linalg.eigh(cov)[1][:, :, 0]  # eigenvalues ascending: column 0 is the smallest axis
    normals[n < 3] = (0.0, 0.0, 1.0)
    return normals / np.linalg.norm(normals, axis=1, keepdims=True)
