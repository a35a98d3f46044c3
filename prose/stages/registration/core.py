"""Stage 6, registration (method.md §6): one pose hypothesis per matched pair, voted by inlier ratio.

For every matched pair ``(A_i, A'_i)`` (reference node, source node) the two instances' fused
points get FPFH descriptors, mutual-nearest-neighbour correspondences and a RANSAC rigid fit
``T_i``. Each ``T_i`` is scored on its own by the fraction of the *whole* source cloud that lands
near the reference cloud; the highest score wins, so a minority of wrong or moved-object pairs
cannot win; equal scores go to the hypothesis that aligns more matched pairs (centroids within
``support_distance_m``). The winner is then refitted on the correspondences of the pairs it
aligns (iterated while the agreeing set changes; a refit is kept only when it does not score
lower). When no hypothesis is usable (>= 3 RANSAC inliers, proper rotation, score >=
``min_score``) the whole clouds are registered directly (FPFH at ``fallback_voxel_m`` + the same
RANSAC with a ``fallback_threshold_factor * fallback_voxel_m`` threshold), held to the same
``min_score``, and the result says why it ran. Otherwise the result is invalid (identity).

Early exit (``early_exit_score``, :func:`_make_hypotheses`): the gravity hypotheses of all
pairs come first, then the FPFH ones, and the search stops once one scores at least
``early_exit_score`` and aligns a majority of the matched pairs (and ``early_exit_support``).

Scale (Sim(3), method.md §1). When either capture is non-metric, the relative scale is
estimated *before* descriptor matching (:func:`estimate_scale`: the mode of the log-ratios of
pairwise centroid distances and OBB extents over the matched pairs; of the clouds' spreads
when there are none), the source is rescaled, the rigid search above runs on it (FPFH radii
are metric). The winner is refined by a scaled point-to-point ICP (Umeyama with scale,
correspondences both ways) on the whole clouds, always for a rough estimate (no or few pairs),
for a strong one when it fits better (:func:`_finish_similarity`). Without a strong estimate the vertical extent of the
clouds is tried as well (:func:`scale_candidates`). The result then reports ``scale`` and
``scale_estimated``; a metric pair keeps scale exactly 1.

Everything is deterministic for ``seed`` and does not depend on the thread count (no BLAS in
the fits, single-threaded nearest-neighbour queries).

Conventions: metres; ``T`` (4, 4) maps source points into the reference frame,
``X_ref = s R @ X_src + t`` (``s`` = 1 unless the scale was estimated).

Artifact: ``registration.json`` = :meth:`Registration.to_json`.
"""

from __future__ import annotations

import json
import time
from collections.abc import Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from prose.stages.registration.alignment import PointToPlaneICP, gravity_pair_hypotheses

from prose.stages.registration import descriptors
from prose.config import RegistrationConfig
from prose.io.artifacts import write_json
from prose.stages.geometry import voxel_centroids, voxel_keys
from prose.eval.metrics import rotation_error_deg
from prose.stages.scene_graph import SceneGraph

#: Residual matrix entries (hypotheses x correspondences) evaluated at once in RANSAC; bounds
#: memory (~8 bytes each, a few temporaries) and does not change the result.
RANSAC_CHUNK_ELEMENTS = 1 << 20

#: FPFH of a cloud (kept here too: part of this module's API before the descriptor back-ends).
fpfh_features = descriptors.fpfh_features

#: RANSAC evaluates its pre-drawn samples in blocks of this many and checks the adaptive
#: stopping bound after each block; fixed, so the result does not depend on memory chunking.
RANSAC_BLOCK = 500

#: Rotation part of a returned transform must be orthonormal with det +1 to this tolerance.
_ROTATION_ATOL = 1e-6

#: The stage's artifact file.
ARTIFACT = "registration.json"


@dataclass
class Hypothesis:
    """One candidate transform.

    reference_node / source_node: the matched pair that produced it (None for the full-cloud
    fallback). n_correspondences: putative point correspondences (mutual NN of FPFH);
    n_inliers: those within the RANSAC threshold under ``transform``. score: inlier ratio of the
    whole source cloud (see :func:`inlier_ratio`). n_support: matched pairs whose centroids
    ``transform`` aligns (tie-break). transform: (4, 4) float64, source -> reference.
    kind: how it was made: "fpfh" (method.md §6), "gravity" (yaw sweep + 4-DOF ICP under the
    two captures' up axes, :mod:`prose.stages.registration.alignment`) or "fallback" (full-cloud FPFH).
    score_before_icp: set when a coarse ICP from this hypothesis raised its score (``transform``
    and ``score`` are then the polished ones). scores: the inlier ratios the vote combined
    ("cloud": whole source cloud, method.md; "objects": object points), for the artifact.
    """

    reference_node: int | None
    source_node: int | None
    n_correspondences: int
    n_inliers: int
    score: float
    transform: np.ndarray
    n_support: int = 0
    kind: str = "fpfh"
    score_before_icp: float | None = None
    scores: dict = field(default_factory=dict)

    def to_json(self) -> dict:
        return {
            "kind": self.kind,
            "reference_node": None if self.reference_node is None else int(self.reference_node),
            "source_node": None if self.source_node is None else int(self.source_node),
            "n_correspondences": int(self.n_correspondences),
            "n_inliers": int(self.n_inliers),
            "score": float(self.score),
            "n_support": int(self.n_support),
            "score_before_icp": None if self.score_before_icp is None else float(self.score_before_icp),
            "scores": {k: float(v) for k, v in self.scores.items()},
            "transform": np.asarray(self.transform, float).tolist(),
        }

    @classmethod
    def from_json(cls, doc: dict) -> "Hypothesis":
        return cls(reference_node=doc["reference_node"], source_node=doc["source_node"],
                   n_correspondences=int(doc["n_correspondences"]), n_inliers=int(doc["n_inliers"]),
                   score=float(doc["score"]), transform=np.asarray(doc["transform"], float),
                   n_support=int(doc["n_support"]), kind=doc["kind"], score_before_icp=doc["score_before_icp"],
                   scores=dict(doc["scores"]))


@dataclass
class Registration:
    """The result of :func:`register`.

    transform: (4, 4) float64 source -> reference, ``[[s R, t], [0, 1]]``; identity when
    ``valid`` is False. scale: ``s``, exactly 1.0 unless ``scale_estimated``.
    scale_estimated: True when the captures' metric flags (or ``estimate_scale``) asked for
    Sim(3); scale_info then holds the coarse estimate and how it was made.
    reason: why the result is invalid, or why the full-cloud fallback ran; None otherwise.
    method: "pairs" (a matched pair's hypothesis won), "fallback" (full-cloud FPFH) or "none".
    winner: (reference_node, source_node) of the winning pair; None for fallback / none.
    score: inlier ratio of ``transform``; when invalid, the best ratio any candidate reached.
    hypotheses: every candidate scored, pairs first in input order, then the fallback if it ran.
    supporting_pairs: matched pairs whose centroids the returned transform aligns.
    refined: True when the winner was refitted on the supporting pairs' correspondences.
    skipped: pairs that made no hypothesis, with why (too few points, correspondences...).
    timings_s: wall seconds per phase (scale, vote, descriptors, ransac, gravity, icp_coarse,
    support, fallback, refine, icp_fine), each phase's own time (nested phases not counted twice).
    """

    transform: np.ndarray
    scale: float
    valid: bool
    reason: str | None
    method: str
    winner: tuple[int, int] | None
    score: float
    hypotheses: list[Hypothesis]
    supporting_pairs: list[tuple[int, int]]
    refined: bool = False
    skipped: list[tuple[tuple[int, int], str]] = field(default_factory=list)
    icp: bool = False
    scale_estimated: bool = False
    scale_info: dict = field(default_factory=dict)
    timings_s: dict = field(default_factory=dict)

    def to_json(self) -> dict:
        return {
            "transform": np.asarray(self.transform, float).tolist(),
            "scale": float(self.scale),
            "scale_estimated": bool(self.scale_estimated),
            "scale_info": self.scale_info,
            "valid": bool(self.valid),
            "reason": self.reason,
            "method": self.method,
            "winner": None if self.winner is None else [int(v) for v in self.winner],
            "score": float(self.score),
            "refined": bool(self.refined),
            "icp": bool(self.icp),
            "hypotheses": [h.to_json() for h in self.hypotheses],
            "supporting_pairs": [[int(a), int(b)] for a, b in self.supporting_pairs],
            "skipped": [{"pair": [int(a), int(b)], "why": why} for (a, b), why in self.skipped],
            "timings_s": {k: round(float(v), 4) for k, v in self.timings_s.items()},
        }

    @classmethod
    def from_json(cls, doc: dict) -> "Registration":
        """The inverse of :meth:`to_json`."""
        return cls(
            transform=np.asarray(doc["transform"], float), scale=float(doc["scale"]), valid=bool(doc["valid"]),
            reason=doc["reason"], method=doc["method"],
            winner=None if doc["winner"] is None else (int(doc["winner"][0]), int(doc["winner"][1])),
            score=float(doc["score"]), hypotheses=[Hypothesis.from_json(h) for h in doc["hypotheses"]],
            supporting_pairs=[(int(a), int(b)) for a, b in doc["supporting_pairs"]], refined=bool(doc["refined"]),
            skipped=[((int(s["pair"][0]), int(s["pair"][1])), s["why"]) for s in doc["skipped"]],
            icp=bool(doc["icp"]), scale_estimated=bool(doc["scale_estimated"]), scale_info=doc["scale_info"],
            timings_s=dict(doc["timings_s"]))

    def save(self, directory: str | Path) -> None:
        """``registration.json`` in ``directory``."""
        write_json(Path(directory) / ARTIFACT, self.to_json())

    @classmethod
    def load(cls, directory: str | Path) -> "Registration":
        return cls.from_json(json.loads((Path(directory) / ARTIFACT).read_text()))


# --------------------------------------------------------------------------- pure helpers


def _as_points(points, name: str) -> np.ndarray:
    """(N, 3) finite float64 copy of ``points`` or ValueError naming the argument."""
    arr = np.asarray(points)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"{name}: expected an (N, 3) array of points, got shape {arr.shape}")
    if not np.issubdtype(arr.dtype, np.number):
        raise ValueError(f"{name}: expected numbers, got dtype {arr.dtype}")
    arr = arr.astype(np.float64)
    if not np.isfinite(arr).all():
        raise ValueError(f"{name}: contains NaN or infinite coordinates")
    return arr


def kabsch_batch(src: np.ndarray, dst: np.ndarray, weights: np.ndarray | None = None,
                 with_scale: bool = False) -> np.ndarray:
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
    src = _as_points(src, "kabsch src")
    dst = _as_points(dst, "kabsch dst")
    if src.shape != dst.shape:
        raise ValueError(f"kabsch: src {src.shape} and dst {dst.shape} must have the same shape")
    w = None if weights is None else np.asarray(weights, np.float64)[None]
    return kabsch_batch(src[None], dst[None], w, with_scale)[0]


def similarity_scale(T: np.ndarray) -> float:
    """The scale s of ``T = [[s R, t], [0, 1]]`` (cube root of det)."""
    return float(np.cbrt(np.linalg.det(np.asarray(T, np.float64)[:3, :3])))


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(N, 3) float64 ``R @ p + t`` for each row of ``points`` (element-wise, BLAS-free)."""
    p = np.asarray(points, np.float64)
    return np.einsum("ij,nj->ni", T[:3, :3], p) + T[:3, 3]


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


def _inlier_mask(T: np.ndarray, src: np.ndarray, dst: np.ndarray, threshold: float) -> np.ndarray:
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
    src_pts: np.ndarray, dst_pts: np.ndarray, iterations: int, threshold: float, seed: int,
    confidence: float = 1.0, info: dict | None = None,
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
    src = _as_points(src_pts, "ransac_rigid src_pts")
    dst = _as_points(dst_pts, "ransac_rigid dst_pts")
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
    mask = _inlier_mask(best, src, dst, threshold)
    for _ in range(5):  # local refit: least squares on the inliers, kept while it does not lose any
        if mask.sum() < 3:
            break
        refit = kabsch(src[mask], dst[mask])
        refit_mask = _inlier_mask(refit, src, dst, threshold)
        if refit_mask.sum() < mask.sum():
            break
        converged = np.array_equal(refit_mask, mask)
        best, mask = refit, refit_mask
        if converged:
            break
    return best, mask


def mutual_nearest(feat_a: np.ndarray, feat_b: np.ndarray) -> np.ndarray:
    """(K, 2) int64 index pairs ``(i, j)`` where ``feat_b[j]`` is the nearest neighbour of
    ``feat_a[i]`` and ``feat_a[i]`` the nearest of ``feat_b[j]`` (Euclidean, cKDTree both ways).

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
    _, a_to_b = cKDTree(b, leafsize=32).query(a, k=1)
    _, b_to_a = cKDTree(a, leafsize=32).query(b, k=1)
    idx = np.arange(len(a))
    mutual = b_to_a[a_to_b] == idx
    return np.stack([idx[mutual], a_to_b[mutual]], axis=1).astype(np.int64)


def inlier_ratio(T: np.ndarray, source_cloud: np.ndarray, reference_tree: cKDTree, distance: float) -> float:
    """Fraction of ``source_cloud`` (N, 3) that lands within ``distance`` (inclusive) of a point
    of ``reference_tree`` after applying ``T`` (source -> reference). 0.0 when either is empty."""
    src = np.asarray(source_cloud, np.float64)
    if len(src) == 0 or reference_tree.n == 0:
        return 0.0
    dist, _ = reference_tree.query(
        transform_points(T, src), k=1, distance_upper_bound=np.nextafter(distance, np.inf)
    )
    return float(np.count_nonzero(dist <= distance)) / len(src)


def voxel_downsample(points: np.ndarray, voxel: float) -> np.ndarray:
    """(M, 3) float64 centroids of the occupied cells of a ``voxel`` grid (numpy, deterministic)."""
    return voxel_centroids(_as_points(points, "voxel_downsample points"), voxel)


def is_proper_rigid(T: np.ndarray) -> bool:
    """True for a finite (4, 4) matrix with an orthonormal det +1 rotation and last row 0 0 0 1."""
    T = np.asarray(T, np.float64)
    if T.shape != (4, 4) or not np.isfinite(T).all():
        return False
    rot = T[:3, :3]
    return bool(
        np.allclose(rot.T @ rot, np.eye(3), atol=_ROTATION_ATOL)
        and abs(np.linalg.det(rot) - 1.0) < _ROTATION_ATOL
        and np.allclose(T[3], [0, 0, 0, 1])
    )


def aligned_pairs(T: np.ndarray, ref_centroids: np.ndarray, src_centroids: np.ndarray, distance: float) -> np.ndarray:
    """(P,) bool: pairs whose source centroid ``T`` maps within ``distance`` of the reference one."""
    if len(src_centroids) == 0:
        return np.zeros(0, bool)
    return np.linalg.norm(transform_points(T, src_centroids) - ref_centroids, axis=1) <= distance


# --------------------------------------------------------------------------- the stage


@dataclass
class _PairEvidence:
    """Putative correspondences of one pair, world frames: src (K, 3) source, dst (K, 3) reference."""

    src: np.ndarray
    dst: np.ndarray


class _Scorer:
    """Inlier-ratio voting: the source's points at ``score_voxel_m``, at most
    ``score_max_points`` of them (evenly strided, deterministic), against the whole reference."""

    def __init__(self, reference_cloud: np.ndarray, source_cloud: np.ndarray, conf: RegistrationConfig):
        self.tree = cKDTree(reference_cloud)
        source = voxel_downsample(source_cloud, conf.score_voxel_m)
        if len(source) > conf.score_max_points:
            source = source[np.linspace(0, len(source) - 1, conf.score_max_points).astype(np.int64)]
        self.source = source
        self.distance = conf.score_distance_m

    def __call__(self, T: np.ndarray) -> float:
        return inlier_ratio(T, self.source, self.tree, self.distance)


class _VoteScorer:
    """The vote (``conf.vote_on``): one inlier ratio, or the geometric mean of the object-point
    and whole-cloud ratios (a hypothesis must explain both). :meth:`components` gives each."""

    def __init__(self, scorers: dict[str, _Scorer]):
        self.scorers = scorers
        # Set by the stage: the phase clock (voting time is reported apart) and the descriptor
        # back-end the full-cloud fallback uses.
        self.clock: _Clock = _Clock()
        self.descriptor: descriptors.Descriptor = descriptors.FPFH()

    def components(self, T: np.ndarray) -> dict[str, float]:
        with self.clock("vote"):
            return {name: s(T) for name, s in self.scorers.items()}

    @staticmethod
    def combine(parts: dict[str, float]) -> float:
        return float(np.prod(list(parts.values())) ** (1.0 / len(parts)))

    def __call__(self, T: np.ndarray) -> float:
        return self.combine(self.components(T))

    def score(self, h: "Hypothesis") -> None:
        """Set ``h.score`` and ``h.scores`` from ``h.transform``."""
        h.scores = self.components(h.transform)
        h.score = self.combine(h.scores)


def _voting_scorer(reference: SceneGraph, source: SceneGraph, ref_cloud: np.ndarray, src_cloud: np.ndarray,
                   conf: RegistrationConfig) -> _VoteScorer:
    """The scorer that votes between hypotheses (``conf.vote_on``).

    "cloud" is method.md's inlier ratio of the whole source cloud. It is fooled by symmetric
    structure: a box room fits itself turned by 180°, and on a partial scan such a turn can
    explain more of the cloud than the truth. "objects" scores the source's object points
    against the reference's, which the furniture layout makes unambiguous, but alone it
    credits any alignment of a single object. "objects+cloud", the default, is the geometric
    mean of the two: the winner must place the objects and the room. Graphs without object
    points fall back to "cloud".
    """
    cloud = _Scorer(ref_cloud, src_cloud, conf)
    if conf.vote_on == "cloud" or not len(reference.points) or not len(source.points):
        return _VoteScorer({"cloud": cloud})
    objects = _Scorer(_as_points(reference.points, "reference node points"), _as_points(source.points, "source node points"), conf)
    return _VoteScorer({"objects": objects} if conf.vote_on == "objects" else {"objects": objects, "cloud": cloud})


def _check_pairs(pairs, reference: SceneGraph, source: SceneGraph) -> list[tuple[int, int]]:
    """Pairs as int tuples, exact duplicates dropped; ValueError for ids absent from the graphs."""
    ref_ids = {n.id for n in reference.nodes}
    src_ids = {n.id for n in source.nodes}
    out: list[tuple[int, int]] = []
    for pair in pairs:
        if len(pair) != 2:
            raise ValueError(f"pairs: each pair must be (reference_node, source_node), got {pair!r}")
        a, b = int(pair[0]), int(pair[1])
        if a not in ref_ids or b not in src_ids:
            raise ValueError(
                f"pair ({a}, {b}): node {a if a not in ref_ids else b} is not in the "
                f"{'reference' if a not in ref_ids else 'source'} scene graph; pairs must use fused node ids"
            )
        if (a, b) not in out:
            out.append((a, b))
    return out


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


def _pair_hypothesis(
    reference: SceneGraph, source: SceneGraph, pair: tuple[int, int], conf: RegistrationConfig,
    descriptor: descriptors.Descriptor, clock: "_Clock",
) -> tuple[Hypothesis, _PairEvidence] | str:
    """RANSAC hypothesis of one matched pair (score left at 0), or why it makes none."""
    ref_pts = _as_points(reference.node_points(pair[0]), f"reference node {pair[0]} points")
    src_pts = _as_points(source.node_points(pair[1]), f"source node {pair[1]} points")
    smallest = min(len(ref_pts), len(src_pts))
    if smallest < conf.min_instance_points:
        return f"instance has {smallest} points (< min_instance_points {conf.min_instance_points})"
    with clock("descriptors"):
        voxel = descriptor_voxel((ref_pts, src_pts), conf.descriptor_voxel_m, conf.descriptor_max_points)
        ref_down, ref_feat = descriptor.describe(ref_pts, voxel, conf.descriptor_max_points, conf.seed)
        src_down, src_feat = descriptor.describe(src_pts, voxel, conf.descriptor_max_points, conf.seed)
        corr = mutual_nearest(src_feat, ref_feat)
    if len(corr) < 3:
        return f"{len(corr)} mutual {descriptor.name.upper()} correspondences (< 3)"
    evidence = _PairEvidence(src_down[corr[:, 0]], ref_down[corr[:, 1]])
    with clock("ransac"):
        T, mask = ransac_rigid(evidence.src, evidence.dst, conf.ransac_iterations, conf.inlier_threshold_m, conf.seed,
                               conf.ransac_confidence)
    n_inliers = int(mask.sum())
    if n_inliers < 3:
        return f"RANSAC found no consistent alignment ({n_inliers} inliers of {len(corr)})"
    return Hypothesis(pair[0], pair[1], len(corr), n_inliers, 0.0, T), evidence


def _refine(
    winner: Hypothesis, evidence: list[_PairEvidence], scorer: _VoteScorer, conf: RegistrationConfig
) -> tuple[np.ndarray, float, bool]:
    """Refit the winner on the supporting pairs' correspondences that agree with it (within the
    RANSAC threshold under the winner's T); keep the refit only when it does not score lower."""
    src = np.concatenate([e.src for e in evidence]) if evidence else np.zeros((0, 3))
    dst = np.concatenate([e.dst for e in evidence]) if evidence else np.zeros((0, 3))
    best_T, best_score, refined = winner.transform, winner.score, False
    T = winner.transform
    agree = _inlier_mask(T, src, dst, conf.inlier_threshold_m)
    # Iterated: a refit over several instances spread through the room sharpens the rotation,
    # which brings more of the far instances' correspondences under the threshold.
    for _ in range(10):
        if agree.sum() < 3:
            break
        T = kabsch(src[agree], dst[agree])
        score = scorer(T)
        if is_proper_rigid(T) and score >= best_score:
            best_T, best_score, refined = T, score, True
        new_agree = _inlier_mask(T, src, dst, conf.inlier_threshold_m)
        if np.array_equal(new_agree, agree):
            break
        agree = new_agree
    return best_T, best_score, refined


def _fallback(reference_cloud: np.ndarray, source_cloud: np.ndarray, scorer: _VoteScorer, conf: RegistrationConfig) -> Hypothesis | None:
    """Full-cloud descriptors + mutual NN + RANSAC (threshold scaled to the voxel); None when it
    finds fewer than 3 correspondences or inliers."""
    voxel = conf.fallback_voxel_m
    descriptor = scorer.descriptor
    ref_down, ref_feat = descriptor.describe(reference_cloud, voxel, conf.fallback_max_points, conf.seed)
    src_down, src_feat = descriptor.describe(source_cloud, voxel, conf.fallback_max_points, conf.seed)
    corr = mutual_nearest(src_feat, ref_feat)
    if len(corr) < 3:
        return None
    T, mask = ransac_rigid(
        src_down[corr[:, 0]], ref_down[corr[:, 1]], conf.ransac_iterations, conf.fallback_threshold_factor * voxel, conf.seed,
        conf.ransac_confidence,
    )
    if mask.sum() < 3:
        return None
    h = Hypothesis(None, None, len(corr), int(mask.sum()), 0.0, T, kind="fallback")
    scorer.score(h)
    return h


def _usable(h: Hypothesis, conf: RegistrationConfig) -> bool:
    return h.n_inliers >= 3 and h.score >= conf.min_score and is_proper_rigid(h.transform)


def select_winner(hypotheses: Sequence[Hypothesis], conf: RegistrationConfig) -> int | None:
    """Index of the winning hypothesis, None when none is usable (>= 3 inliers, score >=
    ``conf.min_score``, proper rigid transform). Highest inlier ratio wins; equal ratios (equal
    inlier counts) go to the one that aligns more matched pairs, then to the earlier one."""
    usable = [i for i, h in enumerate(hypotheses) if _usable(h, conf)]
    if not usable:
        return None
    return max(usable, key=lambda i: (hypotheses[i].score, hypotheses[i].n_support))


def _centroids(graph: SceneGraph, ids: list[int]) -> np.ndarray:
    if not ids:
        return np.zeros((0, 3))
    return np.stack([np.asarray(graph.node(i).centroid, np.float64) for i in ids])


class _Clock:
    """Exclusive wall time per named phase (a nested phase's time is not counted twice)."""

    def __init__(self) -> None:
        self.t: dict[str, float] = {}
        self._nested: list[float] = []

    @contextmanager
    def __call__(self, name: str):
        start = time.perf_counter()
        self._nested.append(0.0)
        try:
            yield
        finally:
            elapsed = time.perf_counter() - start
            self.t[name] = self.t.get(name, 0.0) + elapsed - self._nested.pop()
            if self._nested:
                self._nested[-1] += elapsed


def register(
    reference: SceneGraph,
    source: SceneGraph,
    reference_cloud: np.ndarray,
    source_cloud: np.ndarray,
    pairs: Sequence[tuple[int, int]],
    conf: RegistrationConfig,
    metric: tuple[bool, bool] = (True, True),
) -> Registration:
    """Register ``source`` onto ``reference`` from matched node pairs (method.md §6).

    reference / source: the two scene graphs (node ids are fused ids; node points world frame).
    reference_cloud / source_cloud: (Q, 3) whole downsampled clouds, each in its capture's world
    frame, used for voting and for the fallback. pairs: one-to-one (reference_node, source_node).
    metric: whether each capture (reference, source) is in metres (``Geometry.metric``); when
    either is not and ``conf.estimate_scale`` is "auto", the result is a similarity (module
    docstring). Degenerate input (no pairs, empty clouds, too few correspondences) gives an
    invalid or fallback result, never an exception; malformed arrays and unknown node ids raise
    ValueError; an unavailable descriptor back-end raises DescriptorUnavailable before any work.
    """
    clock = _Clock()
    ref_cloud = _as_points(reference_cloud, "reference_cloud")
    src_cloud = _as_points(source_cloud, "source_cloud")
    pairs = _check_pairs(pairs, reference, source)
    descriptor = descriptors.build(conf)
    if len(ref_cloud) == 0 or len(src_cloud) == 0:
        which = "reference_cloud" if len(ref_cloud) == 0 else "source_cloud"
        return _invalid(f"{which} is empty: nothing to register", 0.0, [], [])
    estimate = conf.estimate_scale == "always" or (conf.estimate_scale == "auto" and not all(metric))
    if not estimate:
        result = _register_rigid(reference, source, ref_cloud, src_cloud, pairs, conf, descriptor, clock)[0]
    else:
        result = _register_similarity(reference, source, ref_cloud, src_cloud, pairs, conf, descriptor, clock)
    result.timings_s = dict(clock.t)
    return result


def _register_similarity(reference: SceneGraph, source: SceneGraph, ref_cloud: np.ndarray, src_cloud: np.ndarray,
                         pairs: list[tuple[int, int]], conf: RegistrationConfig, descriptor: descriptors.Descriptor,
                         clock: _Clock) -> Registration:
    """Sim(3): the rigid search on the source rescaled by a coarse scale, the winner refined with
    scale. Candidates (:func:`scale_candidates`) are tried in order until a strong one (at
    least 3 pairs, 3 agreeing ratios) registers validly; otherwise the valid result with the
    highest :func:`symmetric_inlier_ratio` wins (the first candidate when none is valid)."""
    with clock("scale"):
        candidates = scale_candidates(reference, source, pairs, ref_cloud, src_cloud)
    best: Registration | None = None
    tried = []
    for s0, info in candidates:
        result, scorer = _register_rigid(reference, scale_graph(source, s0), ref_cloud, src_cloud * s0, pairs, conf,
                                         descriptor, clock)
        with clock("scale"):
            _finish_similarity(result, s0, info, scorer, ref_cloud, src_cloud * s0, conf)
        sym = result.scale_info["symmetric_score"]
        tried.append({"from": info["from"], "initial": s0, "valid": result.valid, "score": float(result.score),
                      "symmetric_score": sym, "scale": float(result.scale)})
        if best is None or (result.valid and (not best.valid or sym > best.scale_info["symmetric_score"])):
            best = result
        if result.valid and info["strong"]:
            break  # the matched pairs agree on a scale and it registered: the clouds' cues are rougher
    best.scale_info["candidates"] = tried
    return best


def _register_rigid(reference: SceneGraph, source: SceneGraph, ref_cloud: np.ndarray, src_cloud: np.ndarray,
                    pairs: list[tuple[int, int]], conf: RegistrationConfig, descriptor: descriptors.Descriptor,
                    clock: _Clock) -> tuple[Registration, _VoteScorer]:
    """The rigid search (hypotheses, vote, fallback, refinement) on clouds of one scale, and its
    scorer."""
    with clock("vote"):
        scorer = _voting_scorer(reference, source, ref_cloud, src_cloud, conf)
    scorer.clock, scorer.descriptor = clock, descriptor
    support = _Support(pairs, _centroids(reference, [a for a, _ in pairs]), _centroids(source, [b for _, b in pairs]), conf)
    hypotheses, evidence, skipped = _make_hypotheses(reference, source, pairs, scorer, support, conf)
    icp = None
    if conf.icp:
        with clock("icp_coarse"):
            icp = PointToPlaneICP(ref_cloud, src_cloud, conf.icp_voxel_m, conf.icp_max_points)
            _polish(hypotheses, icp, scorer, conf)
    with clock("support"):
        for h in hypotheses:
            h.n_support = len(support(h.transform))
    best = select_winner(hypotheses, conf)
    if best is None or hypotheses[best].score < conf.fallback_below_score:
        # No pair, or only weak ones: the full-cloud fallback competes (all pairs may be wrong).
        with clock("fallback"):
            fallback = _register_fallback(reference, source, ref_cloud, src_cloud, scorer, support, hypotheses, skipped, icp, conf)
        if best is None or (fallback.valid and fallback.score > hypotheses[best].score):
            return fallback, scorer
    winner = hypotheses[best]
    ambiguous = _ambiguity(winner, hypotheses, src_cloud.mean(axis=0), conf)
    if ambiguous:
        return _invalid(ambiguous, winner.score, hypotheses, skipped), scorer
    T, score, refined = winner.transform, winner.score, False
    # ICP on the whole clouds supersedes the refit on pair correspondences, which (scored by a
    # 5 cm inlier ratio) can trade a centimetre-accurate winner for a slightly worse fit.
    if conf.refine and icp is None:
        # The winner's own correspondences always take part (a partial view can move its
        # centroid past the support distance), then those of every pair it aligns.
        with clock("refine"):
            supporting = support(winner.transform)
            used = [e for i, (h, e) in enumerate(zip(hypotheses, evidence))
                    if i == best or (h.reference_node, h.source_node) in supporting]
            T, score, refined = _refine(winner, used, scorer, conf)
    with clock("icp_fine"):
        T, score, polished = _final_icp(T, score, icp, scorer, conf)
    with clock("support"):
        supporting_final = supporting_pairs(T, pairs, reference, source, conf)
    return Registration(
        transform=T, scale=1.0, valid=True, reason=None, method="pairs",
        winner=(winner.reference_node, winner.source_node), score=score, hypotheses=hypotheses,
        supporting_pairs=supporting_final, refined=refined, skipped=skipped, icp=polished,
    ), scorer


def _make_hypotheses(reference: SceneGraph, source: SceneGraph, pairs: list[tuple[int, int]], scorer,
                     support: "_Support", conf: RegistrationConfig):
    """Every pair's hypotheses (FPFH, then gravity-constrained ones), scored; with their
    correspondences and the (pair, why) of those that could not be made.

    Early exit (``conf.early_exit_score``): the gravity hypotheses of all pairs are made first
    (they cost about a fifth of an FPFH one), then the FPFH ones, pairs in input order; once
    a hypothesis scores at least ``early_exit_score`` and aligns a majority of the matched
    pairs, and at least ``early_exit_support`` of them, no further hypothesis is made and each
    one left out is listed in ``skipped`` with why. A moved or wrong pair aligns only itself,
    so it cannot stop the search, and a transform that a majority of the pairs agree on
    cannot be outvoted in support by the pairs left out. The returned order is that of the
    full search (pair by pair, its FPFH hypothesis first), so without an exit the result is
    exactly the one of making them all.
    """
    made: dict[str, list] = {"fpfh": [[] for _ in pairs], "gravity": [[] for _ in pairs]}
    scored: list[Hypothesis] = []
    stop: str | None = None
    for kind in ("gravity", "fpfh"):
        if kind == "gravity" and not conf.gravity_hypotheses:
            continue
        for i, pair in enumerate(pairs):
            if stop is not None:
                made[kind][i] = [f"{kind} {stop}"]
                continue
            if kind == "gravity":
                with scorer.clock("gravity"):
                    out = _gravity_hypotheses(reference, source, pair, conf)
            else:
                out = _pair_hypothesis(reference, source, pair, conf, scorer.descriptor, scorer.clock)
            made[kind][i] = [out] if isinstance(out, (str, tuple)) else out
            for m in made[kind][i]:
                if not isinstance(m, str):
                    scorer.score(m[0])
                    scored.append(m[0])
            stop = _early_exit(scored, support, conf)
    hypotheses: list[Hypothesis] = []
    evidence: list[_PairEvidence] = []
    skipped: list[tuple[tuple[int, int], str]] = []
    for i, pair in enumerate(pairs):
        for m in made["fpfh"][i] + made["gravity"][i]:
            if isinstance(m, str):
                skipped.append((pair, m))
            else:
                hypotheses.append(m[0])
                evidence.append(m[1])
    return hypotheses, evidence, skipped


def _early_exit(hypotheses: Sequence[Hypothesis], support: "_Support", conf: RegistrationConfig) -> str | None:
    """Why the search can stop (:func:`_make_hypotheses`), or None: the best-scoring hypothesis
    so far reaches ``early_exit_score`` and aligns enough of the matched pairs."""
    if conf.early_exit_score is None or not hypotheses:
        return None
    best = max(hypotheses, key=lambda h: h.score)
    if best.score < conf.early_exit_score:
        return None
    n = len(support(best.transform))
    if n < conf.early_exit_support or 2 * n <= len(support.pairs):
        return None
    return (f"hypothesis not needed: early exit after the {best.kind} hypothesis of pair ({best.reference_node}, "
            f"{best.source_node}) scored {best.score:.3f} and aligned {n} of {len(support.pairs)} matched pairs")


def supporting_pairs(T: np.ndarray, pairs: Sequence[tuple[int, int]], reference: SceneGraph, source: SceneGraph,
                     conf: RegistrationConfig, min_overlap: float = 0.3) -> list[tuple[int, int]]:
    """The matched pairs that ``T`` lays onto each other: centroids within
    ``support_distance_m``, or at least ``min_overlap`` of either instance's points within
    ``score_distance_m`` of the other (each capture may have seen only part of the object,
    which shifts centroids)."""
    out = []
    for a, b in pairs:
        ref_pts, src_pts = reference.node_points(a).astype(np.float64), source.node_points(b).astype(np.float64)
        if len(ref_pts) == 0 or len(src_pts) == 0:
            continue
        moved = transform_points(T, src_pts)
        if np.linalg.norm(moved.mean(axis=0) - ref_pts.mean(axis=0)) <= conf.support_distance_m:
            out.append((a, b))  # close centroids: the overlap (two KD-trees) need not be measured
            continue
        overlap = max(inlier_ratio(np.eye(4), moved, cKDTree(ref_pts), conf.score_distance_m),
                      inlier_ratio(np.eye(4), ref_pts, cKDTree(moved), conf.score_distance_m))
        if overlap >= min_overlap:
            out.append((a, b))
    return out


def _gravity_hypotheses(reference: SceneGraph, source: SceneGraph, pair: tuple[int, int],
                        conf: RegistrationConfig) -> list[tuple[Hypothesis, _PairEvidence]] | str:
    """Gravity-constrained hypotheses of one pair (scores left at 0), each with its
    nearest-neighbour correspondences, which the refinement can reuse; or why it makes none."""
    ref_pts = reference.node_points(pair[0]).astype(np.float64)
    src_pts = source.node_points(pair[1]).astype(np.float64)
    smallest = min(len(ref_pts), len(src_pts))
    if smallest < conf.min_instance_points:
        return f"gravity: instance has {smallest} points (< min_instance_points {conf.min_instance_points})"
    tree = cKDTree(ref_pts)
    out = []
    for T, _ in gravity_pair_hypotheses(ref_pts, src_pts, reference.up, source.up, conf.inlier_threshold_m,
                                        keep=conf.gravity_candidates):
        d, idx = tree.query(transform_points(T, src_pts), distance_upper_bound=conf.inlier_threshold_m)
        ok = np.isfinite(d)
        out.append((Hypothesis(pair[0], pair[1], len(src_pts), int(ok.sum()), 0.0, T, kind="gravity"),
                    _PairEvidence(src_pts[ok], ref_pts[idx[ok]])))
    return out


def _ambiguity(winner: Hypothesis, hypotheses: Sequence[Hypothesis], centre: np.ndarray,
               conf: RegistrationConfig) -> str | None:
    """Why the winner cannot be trusted, or None.

    A shapeless or symmetric scene lets several different transforms score about the same; the
    top score alone would then pick one at random. The winner must beat every hypothesis that
    is a different answer (rotations 10° or more apart, or the source centre placed 1 m or more
    apart) by the factor ``min_margin``. Smaller offsets are the same answer seen through a
    partial view (an instance slid along itself), not a rival.
    """
    rival = None
    for h in hypotheses:
        if h is winner:
            continue
        angle = rotation_error_deg(h.transform[:3, :3], winner.transform[:3, :3])
        moved = np.linalg.norm(transform_points(h.transform, centre[None]) - transform_points(winner.transform, centre[None]))
        if (angle >= 10.0 or moved >= 1.0) and (rival is None or h.score > rival.score):
            rival = h
    if rival is None or winner.score >= conf.min_margin * rival.score:
        return None
    return (f"ambiguous: the best hypothesis (score {winner.score:.3f}, pair {winner.reference_node}-{winner.source_node}) "
            f"is within {conf.min_margin:g}x of a disagreeing one (score {rival.score:.3f}, pair "
            f"{rival.reference_node}-{rival.source_node}); the scene does not tell them apart")


def _polish(hypotheses: list[Hypothesis], icp: PointToPlaneICP, scorer: _VoteScorer, conf: RegistrationConfig) -> None:
    """Coarse whole-cloud ICP from the ``icp_candidates`` best hypotheses, in place.

    A pair's own alignment can be off by a partial view's slide or a symmetric object's wrong
    yaw; started from it, ICP on the whole room either closes in on the truth or does not, and
    the inlier ratio then says which. Kept only where the score rises.
    """
    order = sorted(range(len(hypotheses)), key=lambda i: (-hypotheses[i].score, i))[: conf.icp_candidates]
    for i in order:
        h = hypotheses[i]
        T = icp(h.transform, conf.icp_coarse_distances_m, conf.icp_iterations, conf.icp_coarse_max_points)
        score = scorer(T)
        if is_proper_rigid(T) and score > h.score:
            h.score_before_icp, h.transform = h.score, T
            scorer.score(h)


def _final_icp(T: np.ndarray, score: float, icp: PointToPlaneICP | None, scorer: _VoteScorer,
               conf: RegistrationConfig) -> tuple[np.ndarray, float, bool]:
    """Fine point-to-plane ICP on the whole clouds; kept only when the score does not drop."""
    if icp is None:
        return T, score, False
    refined = icp(T, conf.icp_distances_m, conf.icp_iterations)
    new = scorer(refined)
    if is_proper_rigid(refined) and new >= score:
        return refined, new, True
    return T, score, False


class _Support:
    """Which matched pairs a transform aligns (centroids within ``support_distance_m``)."""

    def __init__(self, pairs: list[tuple[int, int]], ref_centroids: np.ndarray, src_centroids: np.ndarray, conf: RegistrationConfig):
        self.pairs, self.ref, self.src, self.distance = pairs, ref_centroids, src_centroids, conf.support_distance_m

    def __call__(self, T: np.ndarray) -> list[tuple[int, int]]:
        return [p for p, ok in zip(self.pairs, aligned_pairs(T, self.ref, self.src, self.distance)) if ok]


def _why_fallback(pairs: list, hypotheses: list[Hypothesis], skipped: list, conf: RegistrationConfig) -> str:
    if not pairs:
        return "no matched pairs"
    if not hypotheses:
        more = ", ..." if len(skipped) > 1 else ""
        return f"none of the {len(pairs)} matched pairs made a hypothesis ({skipped[0][1]}{more})"
    best = max(hypotheses, key=lambda h: h.score)
    floor = f"min_score {conf.min_score:g}" if best.score < conf.min_score else f"fallback_below_score {conf.fallback_below_score:g}"
    return (
        f"no pair hypothesis reached {floor} (best {best.score:.3f} from pair "
        f"({best.reference_node}, {best.source_node}) of {len(hypotheses)} hypotheses)"
    )


def _register_fallback(
    reference: SceneGraph, source: SceneGraph, ref_cloud: np.ndarray, src_cloud: np.ndarray, scorer: _VoteScorer, support: _Support,
    hypotheses: list[Hypothesis], skipped: list, icp: PointToPlaneICP | None, conf: RegistrationConfig,
) -> Registration:
    why = _why_fallback(support.pairs, hypotheses, skipped, conf)
    fallback = _fallback(ref_cloud, src_cloud, scorer, conf)
    if fallback is not None:
        if icp is not None:
            _polish([fallback], icp, scorer, conf)
        fallback.n_support = len(support(fallback.transform))
        hypotheses = hypotheses + [fallback]
    best_score = max((h.score for h in hypotheses), default=0.0)
    if fallback is None or not _usable(fallback, conf):
        detail = "fewer than 3 consistent correspondences" if fallback is None else (
            f"best score {best_score:.3f} < min_score {conf.min_score:g}")
        return _invalid(f"{why}; full-cloud fallback found no consistent alignment ({detail})", best_score, hypotheses, skipped)
    ambiguous = _ambiguity(fallback, hypotheses, src_cloud.mean(axis=0), conf)
    if ambiguous:
        return _invalid(f"{why}; full-cloud fallback {ambiguous}", fallback.score, hypotheses, skipped)
    T, score, polished = _final_icp(fallback.transform, fallback.score, icp, scorer, conf)
    return Registration(
        transform=T, scale=1.0, valid=True, reason=f"{why}; used the full-cloud fallback",
        method="fallback", winner=None, score=score, hypotheses=hypotheses,
        supporting_pairs=supporting_pairs(T, support.pairs, reference, source, conf), skipped=skipped, icp=polished,
    )


def _invalid(reason: str, score: float, hypotheses: list[Hypothesis], skipped: list) -> Registration:
    return Registration(
        transform=np.eye(4), scale=1.0, valid=False, reason=reason, method="none", winner=None,
        score=score, hypotheses=hypotheses, supporting_pairs=[], skipped=skipped,
    )


# --------------------------------------------------------------------------- scale (Sim(3))

#: Half-width, in log scale, of the window whose most populated position is the scale estimate
#: (ratios within about ±5 % of each other agree).
SCALE_LOG_WINDOW = float(np.log(1.05))


def _robust_log_mode(values: np.ndarray, window: float) -> tuple[float, int]:
    """Median of the most populated ``2 * window``-wide interval of ``values`` (1-D, sorted or
    not), and how many values it holds; the first such interval on ties."""
    v = np.sort(values)
    counts = np.searchsorted(v, v + 2.0 * window, side="right") - np.arange(len(v))
    i = int(np.argmax(counts))
    return float(np.median(v[i : i + counts[i]])), int(counts[i])


def estimate_scale(reference: SceneGraph, source: SceneGraph, pairs: Sequence[tuple[int, int]],
                   reference_cloud: np.ndarray, source_cloud: np.ndarray) -> tuple[float, dict]:
    """Coarse relative scale s (reference units per source unit), before any descriptor.

    Pools the log-ratios reference / source of (a) the centroid distance of every two matched
    pairs (longer than 5 % of the longest, where centroid noise matters less) and (b) each
    pair's OBB extents, sorted (an extent under 5 % of the instance's largest is dropped: a flat
    object's thickness is noise). Correct pairs agree on one ratio while a wrong or moved pair
    scatters its ratios, so the estimate is the median of the most populated ±5 % window of
    the pool (:func:`_robust_log_mode`), not the plain median. With fewer than 3 ratios (no or
    one pair) it falls back to the ratio of the clouds' RMS radii, which a partial view biases:
    the final scaled ICP has to correct it. Returns ``(s, info)``; info says which was used.
    """
    logs: list[np.ndarray] = []
    ref_c = _centroids(reference, [a for a, _ in pairs])
    src_c = _centroids(source, [b for _, b in pairs])
    if len(pairs) >= 2:
        iu = np.triu_indices(len(pairs), 1)
        d_ref = np.linalg.norm(ref_c[:, None] - ref_c[None], axis=-1)[iu]
        d_src = np.linalg.norm(src_c[:, None] - src_c[None], axis=-1)[iu]
        ok = (d_ref > 0.05 * d_ref.max()) & (d_src > 0.05 * d_src.max())
        logs.append(np.log(d_ref[ok] / d_src[ok]))
    for a, b in pairs:
        e_ref = np.sort(np.asarray(reference.node(a).obb.extent, np.float64))[::-1]
        e_src = np.sort(np.asarray(source.node(b).obb.extent, np.float64))[::-1]
        ok = (e_ref > 0.05 * e_ref[0]) & (e_src > 0.05 * e_src[0])
        logs.append(np.log(e_ref[ok] / e_src[ok]))
    pool = np.concatenate(logs) if logs else np.zeros(0)
    pool = pool[np.isfinite(pool)]
    if len(pool) >= 3:
        log_s, agree = _robust_log_mode(pool, SCALE_LOG_WINDOW)
        return float(np.exp(log_s)), {"initial": float(np.exp(log_s)), "from": "pairs", "n_ratios": int(len(pool)),
                                      "n_agreeing": agree, "strong": bool(len(pairs) >= 3 and agree >= 3)}
    rms = [np.sqrt(((c - c.mean(axis=0)) ** 2).sum(axis=1).mean()) for c in (reference_cloud, source_cloud)]
    s = float(rms[0] / rms[1]) if rms[1] > 0 else 1.0
    return s, {"initial": s, "from": "clouds", "n_ratios": int(len(pool)), "n_agreeing": 0, "strong": False}


def _vertical_extent(cloud: np.ndarray, up: np.ndarray) -> float:
    """Floor-to-top extent of a cloud along ``up`` (2nd to 98th percentile): a partial view in
    the horizontal plane still spans the room's height."""
    h = np.asarray(cloud, np.float64) @ (np.asarray(up, np.float64) / np.linalg.norm(up))
    return float(np.percentile(h, 98) - np.percentile(h, 2)) if len(h) else 0.0


def scale_candidates(reference: SceneGraph, source: SceneGraph, pairs: Sequence[tuple[int, int]],
                     reference_cloud: np.ndarray, source_cloud: np.ndarray) -> list[tuple[float, dict]]:
    """Distinct coarse scales to try, best first: :func:`estimate_scale` (the matched pairs, or
    the clouds' spreads without them), then the ratio of the clouds' vertical extents along
    each capture's up (independent of the pairs, which may all be wrong). A candidate within
    ±10 % of an earlier one is dropped: the scaled ICP closes such a gap."""
    out = [estimate_scale(reference, source, pairs, reference_cloud, source_cloud)]
    v_ref, v_src = _vertical_extent(reference_cloud, reference.up), _vertical_extent(source_cloud, source.up)
    if v_ref > 0 and v_src > 0:
        s = v_ref / v_src
        if all(abs(np.log(s / c[0])) > np.log(1.1) for c in out):
            out.append((s, {"initial": s, "from": "vertical extent", "n_ratios": 0, "n_agreeing": 0, "strong": False}))
    return out


def scale_graph(graph: SceneGraph, s: float) -> SceneGraph:
    """A copy of ``graph`` with every length multiplied by ``s`` (points, centroids, boxes,
    heights, edge distances); ids, labels and colours unchanged."""
    from dataclasses import replace

    nodes = [replace(n, centroid=np.asarray(n.centroid, np.float64) * s, height=n.height * s,
                     obb=type(n.obb)(np.asarray(n.obb.center) * s, n.obb.rotation, np.asarray(n.obb.extent) * s))
             for n in graph.nodes]
    edges = [replace(e, distance=e.distance * s) for e in graph.edges]
    return replace(graph, nodes=nodes, edges=edges, floor_height=graph.floor_height * s,
                   points=(np.asarray(graph.points, np.float64) * s).astype(np.float32))


def scaled_icp(T: np.ndarray, source: np.ndarray, reference: np.ndarray, tree: cKDTree,
               distances: Sequence[float], iterations: int) -> np.ndarray:
    """Point-to-point ICP that also fits scale: Umeyama on the nearest-neighbour pairs closer
    than each of ``distances`` (coarse to fine), taken both ways (each source point to the
    reference and each reference point to the moved source). One-way pairs would let the scale
    shrink: a smaller source always finds more close reference points, never fewer.
    T: (4, 4) start, source -> reference; source (N, 3), reference (M, 3) with ``tree`` over it.
    Returns ``[[s R, t], [0, 1]]``."""
    T = np.asarray(T, np.float64).copy()
    for distance in distances:
        for _ in range(iterations):
            moved = transform_points(T, source)
            d, idx = tree.query(moved, distance_upper_bound=distance)
            back_d, back_idx = cKDTree(moved).query(reference, distance_upper_bound=distance)
            ok, back = np.isfinite(d), np.isfinite(back_d)
            if ok.sum() < 6 or back.sum() < 6:
                break
            src = np.concatenate([source[ok], source[back_idx[back]]])
            dst = np.concatenate([reference[idx[ok]], reference[back]])
            new = kabsch(src, dst, with_scale=True)
            step, T = new @ np.linalg.inv(T), new
            if np.abs(step - np.eye(4)).max() < 1e-7:
                break
    return T


def symmetric_inlier_ratio(T: np.ndarray, source: np.ndarray, reference: np.ndarray, reference_tree: cKDTree,
                           distance: float) -> float:
    """Geometric mean of the two inlier ratios of a similarity ``T``: source points near the
    reference and reference points near the moved source. Unlike the one-way ratio it does not
    reward a shrunken source, so it can compare results at different scales.
    source (N, 3), reference (M, 3) voting points; reference_tree over the whole reference."""
    moved = transform_points(T, source)
    if len(moved) == 0 or len(reference) == 0:
        return 0.0
    forward = inlier_ratio(np.eye(4), moved, reference_tree, distance)
    backward = inlier_ratio(np.eye(4), reference, cKDTree(moved), distance)
    return float(np.sqrt(forward * backward))


def _finish_similarity(result: Registration, s0: float, info: dict, scorer: _VoteScorer,
                       ref_cloud: np.ndarray, scaled_src_cloud: np.ndarray, conf: RegistrationConfig) -> None:
    """Turn the rigid result on the source rescaled by ``s0`` into a similarity, in place.

    The result is refined by :func:`scaled_icp` on the whole clouds (``icp_voxel_m``), which
    takes a 10 % error to under 0.5 %. A rough estimate (the clouds, the vertical extent, one
    or two pairs) always takes the refinement, with an extra coarse distance; a strong pair
    estimate (``scale_info["strong"]``, 0.05-3 % off on rendered pairs) only when the
    :func:`symmetric_inlier_ratio` does not drop. (Before non-metric RGB-D captures were
    brought near metres by geometry's camera-height prior, the ICP distances meant different
    lengths in the two captures and the refinement moved strong estimates off.) Every transform
    is then expressed for the original source (``T @ diag(s0, s0, s0, 1)``), ``scale``
    reports s0 times the refinement's scale and ``scale_info["symmetric_score"]`` the
    :func:`symmetric_inlier_ratio` that compares scale candidates.
    """
    S0 = np.diag([s0, s0, s0, 1.0])
    result.scale_estimated = True
    result.scale_info = dict(info, refined=None, symmetric_score=0.0)
    for h in result.hypotheses:
        h.transform = h.transform @ S0
    if not result.valid:
        return
    ref = voxel_centroids(ref_cloud, conf.icp_voxel_m)
    src = voxel_centroids(scaled_src_cloud, conf.icp_voxel_m)
    if len(src) > conf.icp_max_points:
        src = src[np.linspace(0, len(src) - 1, conf.icp_max_points).astype(np.int64)]
    if len(ref) > conf.icp_max_points:
        ref = ref[np.linspace(0, len(ref) - 1, conf.icp_max_points).astype(np.int64)]
    ref_tree = cKDTree(ref_cloud)
    sym = symmetric_inlier_ratio(result.transform, src, ref, ref_tree, conf.score_distance_m)
    distances = tuple(conf.icp_coarse_distances_m) + tuple(conf.icp_distances_m)
    if not info["strong"]:
        distances = (4 * conf.icp_coarse_distances_m[0],) + distances
    M = scaled_icp(result.transform, src, ref, cKDTree(ref), distances, conf.icp_iterations)
    if np.isfinite(M).all() and similarity_scale(M) > 0:
        sym_icp = symmetric_inlier_ratio(M, src, ref, ref_tree, conf.score_distance_m)
        if not info["strong"] or sym_icp >= sym:  # a strong estimate only yields to a better fit
            result.transform, result.score, sym = M, scorer(M), sym_icp
            result.scale_info["refined"] = "scaled ICP"
    result.scale_info["symmetric_score"] = sym
    result.scale = s0 * similarity_scale(result.transform)
    result.transform = result.transform @ S0
