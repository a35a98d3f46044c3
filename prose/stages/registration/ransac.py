"""RANSAC rigid fits over putative point correspondences (method.md §6), and what they need.

Kabsch / Umeyama least-squares fits, one or many sets at once; seeded 3-point RANSAC with the
standard adaptive stopping bound; mutual nearest neighbours in descriptor space, which make the
putative correspondences. Everything is deterministic for a seed and independent of the thread
count: the fits are einsum (no BLAS), the nearest-neighbour queries single-threaded.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from prose.transforms import as_points, transform_points

#: Residual matrix entries (hypotheses x correspondences) evaluated at once in RANSAC; bounds
#: memory (~8 bytes each, a few temporaries) and does not change the result.
RANSAC_CHUNK_ELEMENTS = 1 << 20

#: RANSAC evaluates its pre-drawn samples in blocks of this many and checks the adaptive
#: stopping bound after each block; fixed, so the result does not depend on memory chunking.
RANSAC_BLOCK = 500


def kabsch_batch(
    src: np.ndarray, dst: np.ndarray, weights: np.ndarray | None = None, with_scale: bool = False
) -> np.ndarray:
    """Least-squares rigid (or, ``with_scale``, similarity) transforms of many sets at once.

    src, dst: (N, K, 3), ``dst[n, k]`` corresponds to ``src[n, k]``; weights: (N, K) >= 0 or None.
    Returns (N, 4, 4) float64 ``[[s R, t], [0, 1]]`` with ``dst ~ s R @ src + t``, det(R) = +1
    (the sign of the smallest singular direction is flipped when the plain SVD solution would
    be a reflection: planar or mirrored data) and s = 1 unless ``with_scale`` (Umeyama: s =
    trace(D S) / weighted variance of src). Uses einsum (no BLAS) so results do not depend on
    the thread count.
    """
    src = np.asarray(src, np.float64)
    dst = np.asarray(dst, np.float64)
    if src.ndim != 3 or src.shape[-1] != 3 or src.shape != dst.shape:
        raise ValueError(f"kabsch_batch: src and dst must both be (N, K, 3), got {src.shape} and {dst.shape}")
    n, k, _ = src.shape
    w = np.ones((n, k)) if weights is None else np.asarray(weights, np.float64)
    if w.shape != (n, k) or (w < 0).any() or not np.isfinite(w).all():
        raise ValueError(f"kabsch_batch: weights must be finite, non-negative, shape {(n, k)}")
    total = w.sum(axis=1, keepdims=True)
    if k == 0 or (total <= 0).any():
        raise ValueError("kabsch_batch: every set needs at least one correspondence with positive weight")
    w = w / total
    c_src = np.einsum("nk,nki->ni", w, src)
    c_dst = np.einsum("nk,nki->ni", w, dst)
    centred = src - c_src[:, None]
    cov = np.einsum("nk,nki,nkj->nij", w, centred, dst - c_dst[:, None])
    u, sing, vt = np.linalg.svd(cov)
    sign = np.sign(np.linalg.det(u) * np.linalg.det(vt))
    sign[sign == 0] = 1.0
    diag = np.ones((n, 3))
    diag[:, 2] = sign
    rot = np.einsum("nji,nj,nkj->nik", vt, diag, u)  # V diag(1, 1, s) U^T
    if with_scale:
        var = np.einsum("nk,nki,nki->n", w, centred, centred)
        scale = np.where(var > 0, (sing * diag).sum(axis=1) / np.where(var > 0, var, 1.0), 1.0)
        rot = rot * scale[:, None, None]
    out = np.tile(np.eye(4), (n, 1, 1))
    out[:, :3, :3] = rot
    out[:, :3, 3] = c_dst - np.einsum("nij,nj->ni", rot, c_src)
    return out


def kabsch(src: np.ndarray, dst: np.ndarray, weights: np.ndarray | None = None, with_scale: bool = False) -> np.ndarray:
    """(4, 4) transform minimising sum w_k |s R src_k + t - dst_k|^2 (s = 1 unless
    ``with_scale``: Umeyama). src, dst: (K, 3) corresponding points, K >= 1 (K >= 3
    non-collinear for a unique answer); weights: (K,) >= 0 or None. Never returns a reflection.
    """
    src = as_points(src, "kabsch src")
    dst = as_points(dst, "kabsch dst")
    if src.shape != dst.shape:
        raise ValueError(f"kabsch: src {src.shape} and dst {dst.shape} must have the same shape")
    w = None if weights is None else np.asarray(weights, np.float64)[None]
    return kabsch_batch(src[None], dst[None], w, with_scale)[0]


def _draw_triplets(rng: np.random.Generator, n: int, count: int) -> np.ndarray:
    """(count, 3) int64 triplets of distinct indices in [0, n), uniformly, drawn at once."""
    a = rng.integers(0, n, count)
    b = rng.integers(0, n - 1, count)
    b += b >= a
    c = rng.integers(0, n - 2, count)
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    c += c >= lo
    c += c >= hi
    return np.stack([a, b, c], axis=1)


def _plausible_triplets(ps: np.ndarray, pd: np.ndarray, threshold: float) -> np.ndarray:
    """Mask of minimal samples worth fitting. ps, pd: (S, 3, 3) sampled source / target points.

    Rejects collinear samples (triangle height below threshold / 2 on either side: the rotation
    about their line is unconstrained) and samples whose side lengths differ by more than
    2 * threshold (a rigid motion preserves lengths, so such a triplet holds an outlier; no
    all-inlier triplet is ever rejected by this test).
    """
    masks = []
    lengths = []
    for p in (ps, pd):
        edges = p[:, [1, 2, 0]] - p
        length = np.sqrt((edges**2).sum(-1))
        area2 = np.sqrt((np.cross(edges[:, 0], -edges[:, 2]) ** 2).sum(-1))
        height = area2 / np.maximum(length.max(axis=1), 1e-12)
        masks.append(height >= 0.5 * threshold)
        lengths.append(length)
    consistent = (np.abs(lengths[0] - lengths[1]) <= 2.0 * threshold).all(axis=1)
    return masks[0] & masks[1] & consistent


def _count_inliers(candidates: np.ndarray, src: np.ndarray, dst: np.ndarray, threshold: float) -> np.ndarray:
    """(H,) int64 inlier counts of H candidate transforms over K correspondences, chunked.

    The residuals of a whole chunk come from one broadcast product of the stacked rotations with
    the points, written element-wise (no BLAS) so counts are identical for any thread count.
    """
    thr2 = threshold * threshold
    counts = np.zeros(len(candidates), np.int64)
    chunk = max(1, RANSAC_CHUNK_ELEMENTS // max(len(src), 1))
    for start in range(0, len(candidates), chunk):
        rot = candidates[start : start + chunk, :3, :3]
        trans = candidates[start : start + chunk, :3, 3]
        r2 = np.zeros((len(rot), len(src)))
        for i in range(3):
            diff = (
                rot[:, i, 0, None] * src[None, :, 0]
                + rot[:, i, 1, None] * src[None, :, 1]
                + rot[:, i, 2, None] * src[None, :, 2]
                + (trans[:, i, None] - dst[None, :, i])
            )
            r2 += diff * diff
        counts[start : start + chunk] = (r2 <= thr2).sum(axis=1)
    return counts


def inlier_mask(T: np.ndarray, src: np.ndarray, dst: np.ndarray, threshold: float) -> np.ndarray:
    """(K,) bool: correspondences ``src[k] <-> dst[k]`` (K, 3) that ``T`` brings within ``threshold``."""
    return ((transform_points(T, src) - dst) ** 2).sum(-1) <= threshold * threshold


def ransac_iterations_needed(inlier_ratio: float, confidence: float, sample_size: int = 3) -> float:
    """The standard adaptive RANSAC bound: samples needed to draw at least one all-inlier
    minimal sample with probability ``confidence`` when a fraction ``inlier_ratio`` of the
    correspondences are inliers: log(1 - p) / log(1 - w^m). inf when p = 1 or w = 0."""
    if confidence >= 1.0 or inlier_ratio <= 0.0:
        return float("inf")
    good = min(inlier_ratio, 1.0) ** sample_size
    if good >= 1.0:
        return 1.0
    return float(np.log1p(-confidence) / np.log1p(-good))


def ransac_rigid(
    src_pts: np.ndarray,
    dst_pts: np.ndarray,
    iterations: int,
    threshold: float,
    seed: int,
    confidence: float = 1.0,
    info: dict | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Robust rigid fit over putative correspondences ``src_pts[k] <-> dst_pts[k]`` (K, 3).

    All ``iterations`` 3-point minimal samples are drawn up front from
    ``np.random.default_rng(seed)`` and evaluated in order, in blocks of :data:`RANSAC_BLOCK`:
    degenerate and length-inconsistent ones are rejected, the rest are fitted with
    :func:`kabsch_batch` and counted. After each block the search stops once the samples seen
    reach :func:`ransac_iterations_needed` for the best inlier ratio so far and ``confidence``
    (1 = never stop early; ``iterations`` stays the cap). The candidate with most inliers
    (first on ties) is refitted on its inliers while that does not lose inliers.
    Returns ``(T (4, 4), inlier_mask (K,) bool)``; identity and an all-False mask when K < 3 or
    no sample is usable. ``info``, when given, receives ``iterations`` (samples evaluated).
    Deterministic for a seed, independent of chunking and thread count.
    """
    src = as_points(src_pts, "ransac_rigid src_pts")
    dst = as_points(dst_pts, "ransac_rigid dst_pts")
    if src.shape != dst.shape:
        raise ValueError(f"ransac_rigid: src_pts {src.shape} and dst_pts {dst.shape} must have the same shape")
    if threshold <= 0:
        raise ValueError(f"ransac_rigid: threshold must be positive, got {threshold}")
    none = (np.eye(4), np.zeros(len(src), bool))
    if info is not None:
        info["iterations"] = 0
    if len(src) < 3 or iterations < 1:
        return none
    samples = _draw_triplets(np.random.default_rng(seed), len(src), int(iterations))
    best, best_count, seen = None, -1, 0
    for start in range(0, len(samples), RANSAC_BLOCK):
        block = samples[start : start + RANSAC_BLOCK]
        seen = start + len(block)
        block = block[_plausible_triplets(src[block], dst[block], threshold)]
        if len(block):
            candidates = kabsch_batch(src[block], dst[block])
            counts = _count_inliers(candidates, src, dst, threshold)
            i = int(np.argmax(counts))
            if counts[i] > best_count:
                best, best_count = candidates[i], int(counts[i])
        if best_count > 0 and seen >= ransac_iterations_needed(best_count / len(src), confidence):
            break
    if info is not None:
        info["iterations"] = seen
    if best is None:
        return none
    return _refit_on_inliers(best, src, dst, threshold)


def _refit_on_inliers(
    T: np.ndarray, src: np.ndarray, dst: np.ndarray, threshold: float
) -> tuple[np.ndarray, np.ndarray]:
    """RANSAC's local refit: least squares on the inliers of ``T``, repeated (at most 5 times)
    while it does not lose any. Returns ``(T, inlier_mask)``."""
    mask = inlier_mask(T, src, dst, threshold)
    for _ in range(5):
        if mask.sum() < 3:
            break
        refit = kabsch(src[mask], dst[mask])
        refit_mask = inlier_mask(refit, src, dst, threshold)
        if refit_mask.sum() < mask.sum():
            break
        converged = np.array_equal(refit_mask, mask)
        T, mask = refit, refit_mask
        if converged:
            break
    return T, mask


def mutual_nearest(feat_a: np.ndarray, feat_b: np.ndarray) -> np.ndarray:
    """(K, 2) int64 index pairs ``(i, j)`` where ``feat_b[j]`` is the nearest neighbour of
    ``feat_a[i]`` and ``feat_a[i]`` the nearest of ``feat_b[j]`` (Euclidean, exact: the distance
    matrix in BLAS blocks for up to 3 000 x 3 000 features, cKDTree both ways above).

    feat_a: (Na, D), feat_b: (Nb, D). Either empty gives (0, 2).
    """
    a = np.asarray(feat_a, np.float64)
    b = np.asarray(feat_b, np.float64)
    if a.ndim != 2 or b.ndim != 2 or a.shape[1] != b.shape[1]:
        raise ValueError(f"mutual_nearest: expected (Na, D) and (Nb, D) features, got {a.shape} and {b.shape}")
    if len(a) == 0 or len(b) == 0:
        return np.zeros((0, 2), np.int64)
    if not (np.isfinite(a).all() and np.isfinite(b).all()):
        raise ValueError("mutual_nearest: features contain NaN or infinite values")
    if len(a) * len(b) <= _EXHAUSTIVE_MAX:
        a_to_b, b_to_a = _nearest_both_ways(a, b)
    else:
        _, a_to_b = cKDTree(b, leafsize=32).query(a, k=1)
        _, b_to_a = cKDTree(a, leafsize=32).query(b, k=1)
    idx = np.arange(len(a))
    mutual = b_to_a[a_to_b] == idx
    return np.stack([idx[mutual], a_to_b[mutual]], axis=1).astype(np.int64)


#: Largest Na x Nb searched by the distance matrix. Measured on FPFH features of the default
#: suite, one thread: 800 x 800 7 ms against the trees' 11, 3 000 x 3 000 101 against 132, the
#: fallback's 20 000 x 20 000 1.4 s against 0.65 (the trees prune better in large sets).
_EXHAUSTIVE_MAX = 3000 * 3000
_BLOCK_ROWS = 1024  # rows of ``a`` per block of the distance matrix (at most 1024 x 3 000 float64)


def _nearest_both_ways(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Nearest row of ``b`` for every row of ``a`` and of ``a`` for every row of ``b``, exhaustive:
    squared distances |a|^2 + |b|^2 - 2 a.b in blocks of one BLAS product each; ties go to the
    lower index."""
    bb = np.einsum("ij,ij->i", b, b)
    a_to_b = np.empty(len(a), np.int64)
    best_b = np.full(len(b), np.inf)
    b_to_a = np.zeros(len(b), np.int64)
    for start in range(0, len(a), _BLOCK_ROWS):
        block = a[start : start + _BLOCK_ROWS]
        d2 = bb[None, :] - 2.0 * (block @ b.T)
        d2 += np.einsum("ij,ij->i", block, block)[:, None]
        a_to_b[start : start + len(block)] = np.argmin(d2, axis=1)
        rows = np.argmin(d2, axis=0)
        col_best = d2[rows, np.arange(len(b))]
        better = col_best < best_b
        best_b[better], b_to_a[better] = col_best[better], rows[better] + start
    return a_to_b, b_to_a
