"""Matcher backend ``appearance`` of stage 5 (method.md §5): the CPU stand-in for the VLM matcher
(``prose.stages.correspondence.vlm_matcher``); like it, it returns
:class:`~prose.stages.correspondence.correspondences.Correspondences`.

It scores every (reference, source) node pair by colour statistics (chromaticity and brightness
histograms), OBB extents and height above the floor, assigns one-to-one with the Hungarian
algorithm, and keeps the largest subset whose pairwise centroid distances agree in both captures
(distances are invariant to the unknown rigid motion; a moved object or a swapped twin breaks
them: :func:`~prose.stages.correspondence.correspondences.consistent_subset`). Every assigned
pair is reported with its score and whether it is in that consistent set. All of them go to
registration, consistent ones first: the voting there is robust to wrong pairs, while with only
two or three pairs a wrong set can be consistent by chance and a right one can be broken by a
partial view's shifted centroid. After registration ``selected`` marks the pairs that support
the returned transform.

Scale. Extents, heights and centroid distances are lengths, so they only compare when both
captures share a unit. When either capture is non-metric (``metric`` flags), the relative scale
s (reference units per source unit) is searched first (:func:`search_scale`): on a log grid over
``conf.scale_range``, the source's lengths are multiplied by s, the pairs are assigned and
checked for consistency as above, and the s with the largest consistent set (then the highest
summed score) wins; it is refined to the median ratio of the consistent pairs' centroid
distances, and the final matching runs at it. A metric pair runs at s = 1, exactly as before.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from prose.assignment import linear_sum_assignment
from prose.config import MatcherConfig
from prose.stages.correspondence.correspondences import Correspondences, Match, consistent_subset
from prose.stages.scene_graph import SceneGraph


def match(
    conf: MatcherConfig, reference: SceneGraph, source: SceneGraph, metric: tuple[bool, bool] = (True, True)
) -> Correspondences:
    """One-to-one appearance matching followed by the pairwise-distance consistency check; with a
    non-metric capture, at the relative scale found by :func:`search_scale` (module docstring)."""
    if not reference.nodes or not source.nodes:
        return Correspondences([], "appearance", {"assigned": 0, "consistent": 0})
    color = color_similarity(reference, source)
    scale_info = None
    s = 1.0
    if not all(metric):
        s, scale_info = search_scale(conf, reference, source, color)
    score, rows, cols, consistent = _assign(conf, reference, source, color, s)
    matches = [
        Match(
            reference.nodes[i].id,
            source.nodes[j].id,
            reference.nodes[i].label,
            source.nodes[j].label,
            float(score[i, j]),
            bool(ok),
        )
        for i, j, ok in zip(rows, cols, consistent)
    ]
    matches.sort(key=lambda m: -m.score)
    info: dict[str, Any] = {"assigned": int(rows.size), "consistent": int(consistent.sum())}
    if scale_info is not None:
        info["scale"] = scale_info
    return Correspondences(matches, "appearance", info)


def _assign(conf: MatcherConfig, reference: SceneGraph, source: SceneGraph, color: np.ndarray, s: float):
    """Scores at source scale ``s``, the Hungarian assignment above ``min_score`` and its
    consistency: (score (N_ref, N_src), rows (n,), cols (n,), consistent (n,) bool)."""
    score = appearance_scores(conf, reference, source, s, color)
    rows, cols = linear_sum_assignment(-score)
    keep = score[rows, cols] >= conf.min_score
    rows, cols = rows[keep], cols[keep]
    ref_c = np.array([reference.nodes[i].centroid for i in rows]).reshape(-1, 3)
    src_c = np.array([source.nodes[j].centroid for j in cols]).reshape(-1, 3) * s
    consistent = consistent_subset(ref_c, src_c, score[rows, cols], conf.consistency_tol_m, conf.consistency_rel)
    return score, rows, cols, consistent


def search_scale(
    conf: MatcherConfig, reference: SceneGraph, source: SceneGraph, color: np.ndarray | None = None
) -> tuple[float, dict]:
    """Relative scale s (reference units per source unit) of two scene graphs, and a report.

    Every s of a log grid over ``conf.scale_range`` (steps of ``conf.scale_step`` in log s)
    is scored by the consistent set of :func:`_assign` at s: its size, then its summed score.
    The best grid value is refined, twice, to exp(median log(d_ref / d_src)) over the centroid
    distances between that set's pairs (a grid step is too coarse for the shape term and the
    consistency tolerance). Fewer than two consistent pairs keep the grid value.
    """
    if color is None:
        color = color_similarity(reference, source)
    lo, hi = np.log(conf.scale_range[0]), np.log(conf.scale_range[1])
    grid = np.exp(np.linspace(lo, hi, max(2, int(np.ceil((hi - lo) / conf.scale_step)) + 1)))
    best, best_key = float(grid[0]), (-1, -1.0)
    for s in grid:
        score, rows, cols, ok = _assign(conf, reference, source, color, float(s))
        key = (int(ok.sum()), float(score[rows[ok], cols[ok]].sum()))
        if key > best_key:
            best, best_key = float(s), key
    s, refined = best, 0
    for _ in range(2):
        _, rows, cols, ok = _assign(conf, reference, source, color, s)
        ratio = _distance_ratio(reference, source, rows[ok], cols[ok])
        if ratio is None:
            break
        s, refined = ratio, refined + 1
    _, rows, cols, ok = _assign(conf, reference, source, color, s)
    return s, {
        "estimated": True,
        "relative": s,
        "grid_best": best,
        "grid_consistent": best_key[0],
        "refined": refined,
        "consistent": int(ok.sum()),
        "range": list(conf.scale_range),
    }


def _distance_ratio(reference: SceneGraph, source: SceneGraph, rows: np.ndarray, cols: np.ndarray) -> float | None:
    """exp(median log(d_ref / d_src)) over the centroid distances between the pairs (rows[k],
    cols[k]); None with fewer than two pairs or no distance above zero."""
    if len(rows) < 2:
        return None
    ref_c = np.array([reference.nodes[i].centroid for i in rows])
    src_c = np.array([source.nodes[j].centroid for j in cols])
    iu = np.triu_indices(len(rows), 1)
    d_ref = np.linalg.norm(ref_c[:, None] - ref_c[None], axis=-1)[iu]
    d_src = np.linalg.norm(src_c[:, None] - src_c[None], axis=-1)[iu]
    ok = (d_ref > 1e-6) & (d_src > 1e-6)
    if not ok.any():
        return None
    return float(np.exp(np.median(np.log(d_ref[ok] / d_src[ok]))))


def color_similarity(reference: SceneGraph, source: SceneGraph) -> np.ndarray:
    """(N_ref, N_src) Bhattacharyya similarity in [0, 1] of the nodes' colour histograms."""
    hr, hs = color_histograms(reference), color_histograms(source)
    return np.sqrt(hr[:, None, :] * hs[None, :, :]).sum(-1) / 2.0  # two normalised histograms -> [0, 1]


def appearance_scores(
    conf: MatcherConfig,
    reference: SceneGraph,
    source: SceneGraph,
    source_scale: float = 1.0,
    color: np.ndarray | None = None,
) -> np.ndarray:
    """(N_ref, N_src) similarity in [0, 1]: weighted colour, shape and height similarities, the
    source's lengths (OBB extents, heights) multiplied by ``source_scale`` first. ``color``: the
    :func:`color_similarity` of the two graphs, when already computed (it does not depend on scale)."""
    if color is None:
        color = color_similarity(reference, source)
    er = np.array([np.sort(n.obb.extent) for n in reference.nodes]) + 0.02
    es = np.array([np.sort(n.obb.extent) for n in source.nodes]) * source_scale + 0.02
    shape = np.exp(-np.abs(np.log(er[:, None, :] / es[None, :, :])).mean(-1) / 0.35)
    dh = np.abs(
        np.array([n.height for n in reference.nodes])[:, None]
        - np.array([n.height for n in source.nodes])[None, :] * source_scale
    )
    height = np.exp(-dh / conf.height_scale_m)
    total = conf.w_color + conf.w_shape + conf.w_height
    return (conf.w_color * color + conf.w_shape * shape + conf.w_height * height) / max(total, 1e-9)


def color_histograms(graph: SceneGraph, chroma_bins: int = 6, bright_bins: int = 4) -> np.ndarray:
    """(N, chroma_bins² + bright_bins) per node: a normalised chromaticity histogram followed by a
    normalised brightness histogram (chromaticity is mostly invariant to shading, which differs
    between two walks through the room)."""
    n = len(graph.nodes)
    rgb = graph.colors.astype(np.float64) + 1.0
    s = rgb.sum(axis=1)
    r, g = rgb[:, 0] / s, rgb[:, 1] / s
    ci = np.minimum((r * chroma_bins).astype(int), chroma_bins - 1) * chroma_bins + np.minimum(
        (g * chroma_bins).astype(int), chroma_bins - 1
    )
    bi = np.minimum((s / (3 * 256.0) * bright_bins).astype(int), bright_bins - 1)
    node = np.searchsorted([nd.id for nd in graph.nodes], graph.point_node)
    chroma = np.bincount(node * chroma_bins**2 + ci, minlength=n * chroma_bins**2).reshape(n, -1).astype(float)
    bright = np.bincount(node * bright_bins + bi, minlength=n * bright_bins).reshape(n, -1).astype(float)
    chroma /= np.maximum(chroma.sum(1, keepdims=True), 1)
    bright /= np.maximum(bright.sum(1, keepdims=True), 1)
    return np.concatenate([chroma, bright], axis=1)
