"""Gravity-constrained pair hypotheses for registration (a project addition to method.md §6).

Both captures know their up axis (method.md §1), so once the two up vectors are aligned a
rigid motion between them has 4 degrees of freedom: a yaw about up and a translation. A pair
of matched instances then needs no descriptor at all: a coarse yaw sweep followed by a 4-DOF
ICP aligns the two instances even when they were seen from opposite sides, where FPFH
correspondences are mostly wrong. Every transform maps source points into the reference frame.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from prose.stages.registration.scoring import subsample
from prose.transforms import axis_rotation, rotation_between, rotation_error_deg


def _horizontal_basis(up: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    e1 = np.cross(up, [1.0, 0, 0] if abs(up[0]) < 0.9 else [0, 1.0, 0])
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(up, e1)  # e1 x e2 = up


def fit_yaw_translation(src: np.ndarray, dst: np.ndarray, up: np.ndarray) -> np.ndarray:
    """Least-squares (4, 4) transform, a yaw about ``up`` plus a translation, taking src (K, 3)
    onto dst (K, 3): 2-D Procrustes in the horizontal plane, mean offset along up."""
    return fit_yaw_translation_batch(src[None], dst[None], np.ones((1, len(src))), up)[0]


def fit_yaw_translation_batch(src: np.ndarray, dst: np.ndarray, weights: np.ndarray, up: np.ndarray) -> np.ndarray:
    """:func:`fit_yaw_translation` of B weighted correspondence sets at once.

    src, dst: (B, K, 3); weights: (B, K) >= 0 (0 = unused; a set with no weight gives the
    identity). Returns (B, 4, 4). Element-wise sums only (no BLAS), so thread-count independent.
    """
    e1, e2 = _horizontal_basis(up)
    total = weights.sum(axis=1)
    w = weights / np.maximum(total, 1e-300)[:, None]
    cs, cd = np.einsum("bk,bki->bi", w, src), np.einsum("bk,bki->bi", w, dst)
    ps, pd = src - cs[:, None], dst - cd[:, None]
    sx, sy, dx, dy = ps @ e1, ps @ e2, pd @ e1, pd @ e2
    theta = np.arctan2((w * (sx * dy - sy * dx)).sum(axis=1), (w * (sx * dx + sy * dy)).sum(axis=1))
    out = np.tile(np.eye(4), (len(src), 1, 1))
    for b in np.flatnonzero(total > 0):
        out[b, :3, :3] = axis_rotation(up, theta[b])
        out[b, :3, 3] = cd[b] - out[b, :3, :3] @ cs[b]
    return out


def _icp_yaw_batch(
    T: np.ndarray, src: np.ndarray, tree: cKDTree, ref: np.ndarray, up: np.ndarray, distance: float, iterations: int
) -> np.ndarray:
    """4-DOF point-to-point ICP of B starts T (B, 4, 4) at once (correspondences closer than
    ``distance``); a start left with fewer than 3 correspondences stops moving."""
    T = T.copy()
    active = np.ones(len(T), bool)
    for _ in range(iterations):
        moved = np.einsum("bij,nj->bni", T[:, :3, :3], src) + T[:, None, :3, 3]
        d, idx = tree.query(moved.reshape(-1, 3), distance_upper_bound=distance)
        ok = np.isfinite(d).reshape(len(T), len(src))
        active &= ok.sum(axis=1) >= 3
        if not active.any():
            break
        dst = ref[np.where(ok, idx.reshape(ok.shape), 0)]
        step = fit_yaw_translation_batch(moved, dst, (ok & active[:, None]).astype(np.float64), up)
        T = np.einsum("bij,bjk->bik", step, T)
    return T


def gravity_pair_hypotheses(
    ref_points: np.ndarray,
    src_points: np.ndarray,
    up_ref: np.ndarray,
    up_src: np.ndarray,
    threshold: float,
    n_yaw: int = 24,
    keep: int = 3,
    min_separation_deg: float = 30.0,
    max_points: int = 400,
) -> list[tuple[np.ndarray, float]]:
    """Align one matched instance pair under the gravity constraint.

    The source instance is tilted so its up matches the reference up, then every yaw of a
    ``n_yaw`` sweep starts a short 4-DOF ICP from centroid alignment (all starts at once). A
    symmetric object (a table, a round lamp) fits equally well at several yaws, and only the
    rest of the room can tell them apart, so the best ``keep`` fits at least
    ``min_separation_deg`` apart are refined and all returned, best first: (4, 4) source ->
    reference transform and the fraction of the source instance within ``threshold`` of the
    reference instance under it.
    """
    R0 = np.eye(4)
    R0[:3, :3] = rotation_between(up_src, up_ref)
    src = subsample(np.asarray(src_points, np.float64), max_points) @ R0[:3, :3].T
    ref = np.asarray(ref_points, np.float64)
    tree = cKDTree(ref)
    starts = np.tile(np.eye(4), (n_yaw, 1, 1))
    for k in range(n_yaw):
        starts[k, :3, :3] = axis_rotation(up_ref, 2 * np.pi * k / n_yaw)
        starts[k, :3, 3] = ref.mean(axis=0) - starts[k, :3, :3] @ src.mean(axis=0)
    # The sweep only ranks yaws, so it runs on a quarter of the points; the refinement uses all.
    sweep = subsample(src, max(max_points // 4, 50))
    starts = _icp_yaw_batch(starts, sweep, tree, ref, up_ref, 4 * threshold, 3)
    fits = _fit_fractions(starts, sweep, tree, threshold)
    chosen: list[np.ndarray] = []
    for k in sorted(range(n_yaw), key=lambda k: (-fits[k], k)):
        if all(rotation_error_deg(starts[k, :3, :3], other[:3, :3]) >= min_separation_deg for other in chosen):
            chosen.append(starts[k])
        if len(chosen) == keep:
            break
    refined = _icp_yaw_batch(np.stack(chosen), src, tree, ref, up_ref, 2 * threshold, 10)
    out = [(T @ R0, f) for T, f in zip(refined, _fit_fractions(refined, src, tree, threshold))]
    return sorted(out, key=lambda c: -c[1])


def _fit_fractions(T: np.ndarray, src: np.ndarray, tree: cKDTree, threshold: float) -> list[float]:
    """Fraction of ``src`` (N, 3) within ``threshold`` of the tree's points under each of T (B, 4, 4)."""
    if len(src) == 0:
        return [0.0] * len(T)
    moved = np.einsum("bij,nj->bni", T[:, :3, :3], src) + T[:, None, :3, 3]
    d, _ = tree.query(moved.reshape(-1, 3), distance_upper_bound=threshold)
    return [float(v) for v in np.isfinite(d).reshape(len(T), len(src)).mean(axis=1)]


class Levelling:
    """The two captures' up axes as a constraint on a whole-cloud transform (``icp_levelled``).

    Under the true transform the source's up, rotated into the reference frame, is the
    reference's up. A transform that tilts it by less than ``max_tilt_deg`` is taken to be that
    answer with a tilt error: :meth:`level` removes the tilt, and the ICP then moves only the
    yaw about up and the translation (:class:`~prose.stages.registration.icp.PointToPlaneICP`).
    A larger tilt means the up axes do not describe this transform (an up estimated wrongly, a
    frame whose up is not known); the transform is then left to the 6-DOF ICP.
    """

    def __init__(self, up_source: np.ndarray, up_reference: np.ndarray, max_tilt_deg: float):
        self.up_source = np.asarray(up_source, np.float64) / np.linalg.norm(up_source)
        self.up_reference = np.asarray(up_reference, np.float64) / np.linalg.norm(up_reference)
        self.max_tilt_deg = float(max_tilt_deg)

    def tilt_deg(self, T: np.ndarray) -> float:
        """Angle (degrees) between the source's up rotated by ``T`` and the reference's up."""
        c = float(np.clip(np.asarray(T)[:3, :3] @ self.up_source @ self.up_reference, -1.0, 1.0))
        return float(np.degrees(np.arccos(c)))

    def applies(self, T: np.ndarray) -> bool:
        return self.tilt_deg(T) < self.max_tilt_deg

    def level(self, T: np.ndarray, pivot: np.ndarray) -> np.ndarray:
        """``T`` followed by the smallest rotation that lays its rotated source up onto the
        reference up, about ``pivot`` (a reference-frame point, where the source's centre
        lands): the placement there is kept."""
        fix = np.eye(4)
        fix[:3, :3] = rotation_between(np.asarray(T)[:3, :3] @ self.up_source, self.up_reference)
        fix[:3, 3] = pivot - fix[:3, :3] @ pivot
        return fix @ np.asarray(T, np.float64)
