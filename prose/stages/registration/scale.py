"""Sim(3) registration (method.md §1): the relative scale of a non-metric pair, and the scaled finish.

When either capture is non-metric, the relative scale is estimated *before* descriptor
matching (:func:`estimate_scale`: the mode of the log-ratios of pairwise centroid distances and
OBB extents over the matched pairs; of the clouds' spreads when there are none), the source is
rescaled (:func:`scale_graph`) and the rigid search runs on it (FPFH radii are metric). The
winner is refined by a scaled point-to-point ICP (:func:`scaled_icp`, Umeyama with scale,
correspondences both ways) on the whole clouds: always for a rough estimate, for a strong one
only when it fits better (:func:`finish_similarity`). Without a strong estimate the vertical
extent of the clouds is tried as well (:func:`scale_candidates`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace

import numpy as np
from scipy.spatial import cKDTree

from prose.config import RegistrationConfig
from prose.stages.registration.ransac import kabsch
from prose.stages.registration.result import Registration
from prose.stages.registration.scoring import VoteScorer, inlier_ratio, node_centroids, subsample
from prose.stages.scene_graph import SceneGraph
from prose.stages.voxels import voxel_centroids
from prose.transforms import similarity_scale, transform_points

#: Half-width, in log scale, of the window whose most populated position is the scale estimate
#: (ratios within about ±5 % of each other agree).
SCALE_LOG_WINDOW = float(np.log(1.05))


def robust_log_mode(values: np.ndarray, window: float) -> tuple[float, int]:
    """Median of the most populated ``2 * window``-wide interval of ``values`` (1-D, sorted or
    not), and how many values it holds; the first such interval on ties."""
    v = np.sort(values)
    counts = np.searchsorted(v, v + 2.0 * window, side="right") - np.arange(len(v))
    i = int(np.argmax(counts))
    return float(np.median(v[i : i + counts[i]])), int(counts[i])


def estimate_scale(
    reference: SceneGraph,
    source: SceneGraph,
    pairs: Sequence[tuple[int, int]],
    reference_cloud: np.ndarray,
    source_cloud: np.ndarray,
) -> tuple[float, dict]:
    """Coarse relative scale s (reference units per source unit), before any descriptor.

    Pools the log-ratios reference / source of (a) the centroid distance of every two matched
    pairs (longer than 5 % of the longest, where centroid noise matters less) and (b) each
    pair's OBB extents, sorted (an extent under 5 % of the instance's largest is dropped: a flat
    object's thickness is noise). Correct pairs agree on one ratio while a wrong or moved pair
    scatters its ratios, so the estimate is the median of the most populated ±5 % window of
    the pool (:func:`robust_log_mode`), not the plain median. With fewer than 3 ratios (no or
    one pair) it falls back to the ratio of the clouds' RMS radii, which a partial view biases:
    the final scaled ICP has to correct it. Returns ``(s, info)``; info says which was used.
    """
    logs: list[np.ndarray] = []
    ref_c = node_centroids(reference, [a for a, _ in pairs])
    src_c = node_centroids(source, [b for _, b in pairs])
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
        log_s, agree = robust_log_mode(pool, SCALE_LOG_WINDOW)
        return float(np.exp(log_s)), {
            "initial": float(np.exp(log_s)),
            "from": "pairs",
            "n_ratios": int(len(pool)),
            "n_agreeing": agree,
            "strong": bool(len(pairs) >= 3 and agree >= 3),
        }
    rms = [np.sqrt(((c - c.mean(axis=0)) ** 2).sum(axis=1).mean()) for c in (reference_cloud, source_cloud)]
    s = float(rms[0] / rms[1]) if rms[1] > 0 else 1.0
    return s, {"initial": s, "from": "clouds", "n_ratios": int(len(pool)), "n_agreeing": 0, "strong": False}


def vertical_extent(cloud: np.ndarray, up: np.ndarray) -> float:
    """Floor-to-top extent of a cloud along ``up`` (2nd to 98th percentile): a partial view in
    the horizontal plane still spans the room's height."""
    h = np.asarray(cloud, np.float64) @ (np.asarray(up, np.float64) / np.linalg.norm(up))
    return float(np.percentile(h, 98) - np.percentile(h, 2)) if len(h) else 0.0


def scale_candidates(
    reference: SceneGraph,
    source: SceneGraph,
    pairs: Sequence[tuple[int, int]],
    reference_cloud: np.ndarray,
    source_cloud: np.ndarray,
) -> list[tuple[float, dict]]:
    """Distinct coarse scales to try, best first: :func:`estimate_scale` (the matched pairs, or
    the clouds' spreads without them), then the ratio of the clouds' vertical extents along
    each capture's up (independent of the pairs, which may all be wrong). A candidate within
    ±10 % of an earlier one is dropped: the scaled ICP closes such a gap."""
    out = [estimate_scale(reference, source, pairs, reference_cloud, source_cloud)]
    v_ref, v_src = vertical_extent(reference_cloud, reference.up), vertical_extent(source_cloud, source.up)
    if v_ref > 0 and v_src > 0:
        s = v_ref / v_src
        if all(abs(np.log(s / c[0])) > np.log(1.1) for c in out):
            out.append((s, {"initial": s, "from": "vertical extent", "n_ratios": 0, "n_agreeing": 0, "strong": False}))
    return out


def scale_graph(graph: SceneGraph, s: float) -> SceneGraph:
    """A copy of ``graph`` with every length multiplied by ``s`` (points, centroids, boxes,
    heights, edge distances); ids, labels and colours unchanged."""
    nodes = [
        replace(
            n,
            centroid=np.asarray(n.centroid, np.float64) * s,
            height=n.height * s,
            obb=type(n.obb)(np.asarray(n.obb.center) * s, n.obb.rotation, np.asarray(n.obb.extent) * s),
        )
        for n in graph.nodes
    ]
    edges = [replace(e, distance=e.distance * s) for e in graph.edges]
    return replace(
        graph,
        nodes=nodes,
        edges=edges,
        floor_height=graph.floor_height * s,
        points=(np.asarray(graph.points, np.float64) * s).astype(np.float32),
    )


def scaled_icp(
    T: np.ndarray, source: np.ndarray, reference: np.ndarray, tree: cKDTree, distances: Sequence[float], iterations: int
) -> np.ndarray:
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


def symmetric_inlier_ratio(
    T: np.ndarray, source: np.ndarray, reference: np.ndarray, reference_tree: cKDTree, distance: float
) -> float:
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


def finish_similarity(
    result: Registration,
    s0: float,
    info: dict,
    scorer: VoteScorer,
    ref_cloud: np.ndarray,
    scaled_src_cloud: np.ndarray,
    conf: RegistrationConfig,
) -> None:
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
    ref = subsample(voxel_centroids(ref_cloud, conf.icp_voxel_m), conf.icp_max_points)
    src = subsample(voxel_centroids(scaled_src_cloud, conf.icp_voxel_m), conf.icp_max_points)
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
