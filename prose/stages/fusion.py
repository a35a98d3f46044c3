"""Stage 4, per-instance fusion and the scene graph (method.md §4), vectorised.

Inputs: the capture's :class:`~prose.stages.geometry.Geometry` (2D-3D index, downsampled cloud) and a
:class:`~prose.stages.segmentation.Segmentation` (raw per-frame label maps, any backend). Steps:

1. lift every masked pixel to its downsampled 3D point and pool all frames; a point seen with
   one raw label in several frames is one *observation* weighted by its pixel count;
2. majority vote per ``vote_voxel_m`` voxel (stitches per-frame identity switches);
3. absorption: an instance with ≥ ``absorb_ratio`` of its weight relabelled to one other
   instance is merged into it;
4. near-duplicate merge: voxel containment ≥ ``containment`` and Chamfer ≤ ``chamfer_m``,
   transitive (union-find); the vote is then repeated on the merged labels;
5. nodes (PCA OBB, frames, best frame) with canonical ids 0..N-1 by decreasing size;
6. edges: k nearest neighbours within ``edge_radius_m`` with a relation along gravity.

Containment is measured on each instance's *raw* observations: after the vote every voxel
carries one label, so voted instances never share a voxel.

Every pass over the label maps runs a window of frames at a time (:data:`WINDOW_FRAMES`), so
the stage's temporaries do not grow with the capture's length.

Artifact: ``fusion.npz`` (``label_maps`` (F, Hg, Wg) int16 (int32 from 32 767 nodes) fused node
ids on the geometry's pixel grid, -1 none),
``fusion.json`` (counts per step, node provenance), plus the scene graph (``prose.stages.scene_graph``).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy import sparse
from scipy.spatial import cKDTree

from prose.config import FusionConfig
from prose.io.artifacts import read_npz, write_json, write_npz
from prose.stages.geometry import Geometry
from prose.stages.scene_graph import OBB, Edge, Node, SceneGraph
from prose.stages.segmentation import Segmentation, label_dtype
from prose.stages.voxels import voxel_keys

SCHEMA_VERSION = 1


@dataclass
class Fusion:
    """graph: the scene graph; label_maps: (F, Hg, Wg) int16 (int32 from 32 767 nodes) fused node
    id per grid pixel (-1 none);
    provenance: node id -> raw instance ids fused into it; stats: counts after each step."""

    graph: SceneGraph
    label_maps: np.ndarray
    provenance: dict[int, list[int]]
    stats: dict

    def save(self, directory: str | Path) -> None:
        directory = Path(directory)
        self.graph.save(directory)
        write_npz(directory / "fusion.npz", compress=True, label_maps=self.label_maps)
        write_json(
            directory / "fusion.json",
            {
                "schema_version": SCHEMA_VERSION,
                "stats": self.stats,
                "provenance": {str(k): v for k, v in self.provenance.items()},
            },
        )

    @classmethod
    def load(cls, directory: str | Path) -> Fusion:
        directory = Path(directory)
        doc = json.loads((directory / "fusion.json").read_text())
        return cls(
            SceneGraph.load(directory),
            read_npz(directory / "fusion.npz")["label_maps"],
            {int(k): v for k, v in doc["provenance"].items()},
            doc["stats"],
        )


class UnionFind:
    """Disjoint sets over 0..n-1 (loops over instances, never over points)."""

    def __init__(self, n: int):
        self.parent = np.arange(n)

    def find(self, a: int) -> int:
        root = a
        while self.parent[root] != root:
            root = self.parent[root]
        while self.parent[a] != root:
            self.parent[a], a = root, self.parent[a]
        return int(root)

    def union(self, a: int, b: int) -> None:
        ra, rb = self.find(a), self.find(b)
        if ra != rb:
            self.parent[ra] = rb  # b's group absorbs a's

    def roots(self) -> np.ndarray:
        return np.array([self.find(i) for i in range(len(self.parent))], dtype=np.int64)


def run(conf: FusionConfig, geometry: Geometry, segmentation: Segmentation) -> Fusion:
    """Fuse one capture's raw instances into a scene graph."""
    maps = on_grid(segmentation.label_maps, geometry)
    pix = geometry.pixel_down
    # Segmenter ids can be anything (ADT's are 64-bit); work on dense ids 0..n_raw-1.
    raw_ids = distinct_ids(maps)
    n_raw = len(raw_ids)
    point, label, weight = pooled_observations(pix, maps, raw_ids)
    vox = np.unique(voxel_keys(geometry.down_points[point], conf.vote_voxel_m), return_inverse=True)[1]
    voted = voxel_majority(vox, label, weight)[vox]
    uf = UnionFind(n_raw)
    n_absorbed = absorb(uf, label, voted, weight, n_raw, conf.absorb_ratio)
    root = uf.roots()
    n_merged = 0
    for a, b in near_duplicates(vox, root[label], point, geometry.down_points, conf):
        if uf.find(a) != uf.find(b):
            uf.union(a, b)
            n_merged += 1
    root = uf.roots()
    final = voxel_majority(vox, root[label], weight)[vox]
    upt, first = np.unique(point, return_index=True)  # all observations of a point share its voxel
    node_of_label, lookup = assign_nodes(upt, final[first], n_raw, len(geometry.down_points), conf.min_node_points)
    n_nodes = int(node_of_label.max()) + 1 if node_of_label.size else 0
    label_maps = node_maps(pix, maps, lookup, label_dtype(n_nodes))
    obs_node = lookup[point]
    graph = build_graph(
        conf,
        geometry,
        upt,
        lookup[upt],
        frame_areas(label_maps, n_nodes),
        _node_names(obs_node, label, weight, segmentation, n_nodes, raw_ids),
    )
    provenance = {n.id: [int(raw_ids[r]) for r in np.flatnonzero(node_of_label[root] == n.id)] for n in graph.nodes}
    stats = {
        "raw_instances": int(np.unique(label).size),
        "absorbed": n_absorbed,
        "merged": n_merged,
        "nodes": len(graph.nodes),
        "edges": len(graph.edges),
        "observations": int(point.size),
    }
    return Fusion(graph, label_maps, provenance, stats)


def on_grid(label_maps: np.ndarray, geometry: Geometry) -> np.ndarray:
    """Segmentation label maps on the geometry's pixel grid: image-size maps (2D backends) are
    sampled there, grid maps (``geometric``) pass; any other shape is refused."""
    full = (geometry.n_frames, *geometry.image_size)
    grid = (geometry.n_frames, *geometry.grid_size)
    if label_maps.shape == grid:
        return label_maps
    if label_maps.shape == full:
        return geometry.to_grid(label_maps)
    raise ValueError(f"label maps {label_maps.shape} match neither the frames {full} nor the geometry's grid {grid}")


#: Frames of label maps per window: every pass over the maps (ids, observations, node maps,
#: areas) works a window at a time, so its temporaries do not grow with the capture's length.
WINDOW_FRAMES = 32


def _windows(n_frames: int) -> range:
    return range(0, n_frames, WINDOW_FRAMES)


def _small_ids(flat: np.ndarray) -> bool:
    """Ids a table can renumber: all in -1 .. 2^24 (every CPU backend's; ADT's 64-bit ids are not)."""
    return not flat.size or (-1 <= int(flat.min()) and int(flat.max()) < 1 << 24)


def distinct_ids(maps: np.ndarray) -> np.ndarray:
    """The distinct ids >= 0 of the label maps (F, ...), sorted, a window of frames at a time."""
    found = np.zeros(0, maps.dtype)
    for start in _windows(len(maps)):
        flat = np.asarray(maps[start : start + WINDOW_FRAMES]).reshape(-1)
        if _small_ids(flat):
            ids = np.flatnonzero(np.bincount(flat + 1)[1:] > 0).astype(maps.dtype)
        else:
            ids = np.unique(flat[flat >= 0])
        found = np.union1d(found, ids)
    return found.astype(maps.dtype, copy=False)


def renumber(flat: np.ndarray, raw_ids: np.ndarray) -> np.ndarray:
    """``flat`` with each id of ``raw_ids`` (sorted) replaced by its index 0..n-1 (int64; -1 stays).

    Small ids by a table, others (ADT's 64-bit ids) by a binary search, with the same result."""
    if _small_ids(flat) and _small_ids(raw_ids):
        table = np.full((int(raw_ids[-1]) + 2) if raw_ids.size else 1, -1, np.int64)
        table[raw_ids.astype(np.int64) + 1] = np.arange(raw_ids.size)
        return table[flat.astype(np.int64) + 1]
    return np.where(flat >= 0, np.searchsorted(raw_ids, flat), -1)


def pooled_observations(pix: np.ndarray, maps: np.ndarray, raw_ids: np.ndarray):
    """:func:`lift_observations` of all frames, pooled a window at a time: pix (F, Hg, Wg)
    downsampled point per grid pixel, maps (F, Hg, Wg) raw ids; the same arrays as one call on
    every frame, with temporaries of one window."""
    n_raw = max(len(raw_ids), 1)
    keys, weights = [], []
    for start in _windows(len(pix)):
        stop = start + WINDOW_FRAMES
        raw = renumber(np.asarray(maps[start:stop]).reshape(-1), raw_ids)
        point, label, weight = lift_observations(pix[start:stop].reshape(-1), raw, n_raw)
        keys.append(point * n_raw + label)
        weights.append(weight)
    if not keys:
        empty = np.zeros(0, np.int64)
        return empty, empty, empty
    key, inv = np.unique(np.concatenate(keys), return_inverse=True)
    weight = np.bincount(inv.reshape(-1), weights=np.concatenate(weights)).astype(np.int64)
    return key // n_raw, key % n_raw, weight


def node_maps(pix: np.ndarray, maps: np.ndarray, lookup: np.ndarray, dtype: np.dtype) -> np.ndarray:
    """(F, Hg, Wg) fused node id per grid pixel (-1 none) of type ``dtype``: the node of the
    pixel's point where the segmenter labelled the pixel, a window of frames at a time."""
    out = np.empty(pix.shape, dtype)
    table = lookup.astype(dtype)
    for start in _windows(len(pix)):
        stop = start + WINDOW_FRAMES
        p = pix[start:stop]
        out[start:stop] = np.where((np.asarray(maps[start:stop]) >= 0) & (p >= 0), table[np.maximum(p, 0)], -1)
    return out


def lift_observations(pixel_point: np.ndarray, pixel_label: np.ndarray, n_raw: int):
    """Pool masked pixels of all frames into weighted (point, raw label) observations.

    Returns point (M,) int64, label (M,) int64, weight (M,) int64 (pixels behind each).
    """
    sel = (pixel_label >= 0) & (pixel_point >= 0)
    key = pixel_point[sel].astype(np.int64) * max(n_raw, 1) + pixel_label[sel]
    ukey, weight = np.unique(key, return_counts=True)
    return ukey // max(n_raw, 1), ukey % max(n_raw, 1), weight.astype(np.int64)


def voxel_majority(vox: np.ndarray, label: np.ndarray, weight: np.ndarray) -> np.ndarray:
    """Majority label of every voxel 0..V-1 (weighted; ties go to the smaller label id)."""
    if vox.size == 0:
        return np.zeros(0, np.int64)
    n_lab = int(label.max()) + 1
    key = vox.astype(np.int64) * n_lab + label
    ukey, inv = np.unique(key, return_inverse=True)
    total = np.bincount(inv, weights=weight)
    uvox, ulab = ukey // n_lab, ukey % n_lab
    order = np.lexsort((ulab, -total, uvox))  # per voxel: heaviest first, then smallest id
    first = np.ones(order.size, bool)
    first[1:] = uvox[order][1:] != uvox[order][:-1]
    out = np.empty(int(vox.max()) + 1, np.int64)
    out[uvox[order][first]] = ulab[order][first]
    return out


def absorb(uf: UnionFind, label: np.ndarray, voted: np.ndarray, weight: np.ndarray, n_raw: int, ratio: float) -> int:
    """Merge every instance with ≥ ``ratio`` of its weight relabelled to one other instance."""
    total = np.bincount(label, weights=weight, minlength=n_raw)
    moved = voted != label
    if not moved.any():
        return 0
    key = label[moved] * n_raw + voted[moved]
    ukey, inv = np.unique(key, return_inverse=True)
    w = np.bincount(inv, weights=weight[moved])
    src, dst = ukey // n_raw, ukey % n_raw
    order = np.lexsort((dst, -w, src))
    first = np.ones(order.size, bool)
    first[1:] = src[order][1:] != src[order][:-1]
    best = order[first]
    hits = best[w[best] >= ratio * total[src[best]]]
    for s, d in zip(src[hits], dst[hits]):
        uf.union(int(s), int(d))
    return int(hits.size)


def near_duplicates(
    vox: np.ndarray, label: np.ndarray, point: np.ndarray, down_points: np.ndarray, conf: FusionConfig
) -> list[tuple[int, int]]:
    """Pairs (a, b) of instances with voxel containment ≥ conf.containment and Chamfer ≤ conf.chamfer_m."""
    if label.size == 0:
        return []
    n_lab = int(label.max()) + 1
    occ = np.unique(vox.astype(np.int64) * n_lab + label)
    inc = sparse.csr_matrix(
        (np.ones(occ.size, np.float32), (occ // n_lab, occ % n_lab)), shape=(int(vox.max()) + 1, n_lab)
    )
    size = np.asarray(inc.sum(axis=0)).ravel()
    inter = sparse.triu(inc.T @ inc, k=1).tocoo()
    contain = inter.data / np.maximum(np.minimum(size[inter.row], size[inter.col]), 1)
    cand = np.flatnonzero(contain >= conf.containment)
    pairs = []
    trees: dict[int, tuple[cKDTree, np.ndarray]] = {}
    for a, b in zip(inter.row[cand], inter.col[cand]):
        ta, pa = _instance_tree(trees, int(a), label, point, down_points)
        tb, pb = _instance_tree(trees, int(b), label, point, down_points)
        if _chamfer_within(ta, pa, tb, pb, conf.chamfer_m):
            pairs.append((int(a), int(b)))
    return pairs


def _chamfer_within(ta: cKDTree, pa: np.ndarray, tb: cKDTree, pb: np.ndarray, limit: float) -> bool:
    """min(mean NN distance a->b, b->a) <= limit. The direction with fewer query points goes
    first, and the other is computed only when the first is above the limit: the answer of
    computing both, at a fraction of the queries when instances are near-duplicates."""
    first, second = ((tb, pa), (ta, pb)) if len(pa) <= len(pb) else ((ta, pb), (tb, pa))
    return bool(first[0].query(first[1])[0].mean() <= limit or second[0].query(second[1])[0].mean() <= limit)


def _instance_tree(cache: dict, lab: int, label: np.ndarray, point: np.ndarray, down_points: np.ndarray):
    if lab not in cache:
        pts = down_points[np.unique(point[label == lab])]
        cache[lab] = (cKDTree(pts), pts)
    return cache[lab]


def assign_nodes(points: np.ndarray, labels: np.ndarray, n_labels: int, n_down: int, min_points: int):
    """Canonical node ids 0..N-1 by decreasing size for labels with ≥ ``min_points`` points.

    Returns node_of_label (n_labels,) int64 (-1 dropped) and lookup (n_down,) int64: node id
    of every downsampled point (-1 none).
    """
    counts = np.bincount(labels, minlength=n_labels)
    order = np.argsort(-counts, kind="stable")
    order = order[counts[order] >= min_points]
    node_of_label = np.full(n_labels, -1, np.int64)
    node_of_label[order] = np.arange(order.size)
    lookup = np.full(n_down, -1, np.int64)
    lookup[points] = node_of_label[labels]
    return node_of_label, lookup


def frame_areas(label_maps: np.ndarray, n_nodes: int) -> np.ndarray:
    """(F, N) int64 mask area in pixels of every node in every frame (a window of frames at a time)."""
    n_frames = label_maps.shape[0]
    out = np.zeros((n_frames, n_nodes), np.int64)
    for start in _windows(n_frames):
        window = label_maps[start : start + WINDOW_FRAMES]
        flat = window.reshape(len(window), -1)
        frame = np.broadcast_to(np.arange(len(flat))[:, None], flat.shape)
        sel = flat >= 0
        out[start : start + len(flat)] = np.bincount(
            frame[sel] * n_nodes + flat[sel].astype(np.int64), minlength=len(flat) * n_nodes
        ).reshape(len(flat), n_nodes)
    return out


def _node_names(obs_node, label, weight, segmentation: Segmentation, n_nodes: int, raw_ids: np.ndarray):
    """Per node: (name of the raw instance with most pixels in it, pixel-weighted mean score).
    ``label`` holds dense ids; ``raw_ids`` maps them back to the segmenter's."""
    n_raw = len(raw_ids)
    sel = obs_node >= 0
    key = obs_node[sel] * n_raw + label[sel]
    ukey, inv = np.unique(key, return_inverse=True)
    w = np.bincount(inv, weights=weight[sel])
    node, raw = ukey // n_raw, ukey % n_raw
    scores = np.array([segmentation.scores.get(int(r), 1.0) for r in raw_ids])
    out = []
    for i in range(n_nodes):
        mine = node == i
        best = raw[mine][np.argmax(w[mine])]
        out.append(
            (
                segmentation.names.get(int(raw_ids[best]), "object"),
                float(np.average(scores[raw[mine]], weights=w[mine])),
            )
        )
    return out


def build_graph(
    conf: FusionConfig,
    geometry: Geometry,
    points: np.ndarray,
    node: np.ndarray,
    areas: np.ndarray,
    names: list[tuple[str, float]],
) -> SceneGraph:
    """Nodes and edges from the downsampled points ``points`` (indices) labelled ``node``."""
    keep = node >= 0
    points, node = points[keep], node[keep]
    order = np.argsort(node, kind="stable")
    points, node = points[order], node[order]
    xyz = geometry.down_points[points]
    rgb = geometry.down_colors[points]
    bounds = np.searchsorted(node, np.arange(len(names) + 1))
    nodes = []
    for i, (name, score) in enumerate(names):
        p = xyz[bounds[i] : bounds[i + 1]].astype(np.float64)
        centroid = p.mean(axis=0)
        nodes.append(
            Node(
                id=i,
                label=name,
                centroid=centroid,
                obb=pca_obb(p),
                n_points=len(p),
                frames=[int(f) for f in np.flatnonzero(areas[:, i])],
                best_frame=int(np.argmax(areas[:, i])),
                height=float(centroid @ geometry.up - geometry.floor_height),
                color=rgb[bounds[i] : bounds[i + 1]].mean(axis=0) / 255.0,
                score=score,
            )
        )
    edges = knn_edges(np.array([n.centroid for n in nodes]).reshape(-1, 3), geometry.up, conf.knn, conf.edge_radius_m)
    return SceneGraph(
        nodes,
        edges,
        np.asarray(geometry.up, float),
        geometry.floor_height,
        points=xyz,
        colors=rgb,
        point_node=node.astype(np.int32),
        up_source=geometry.up_source,
    )


def pca_obb(points: np.ndarray) -> OBB:
    """Oriented box from the principal axes of ``points`` (n, 3); right-handed axes, largest first."""
    mean = points.mean(axis=0)
    if len(points) < 3:
        return OBB(mean, np.eye(3), np.zeros(3))
    _, vecs = np.linalg.eigh(np.cov((points - mean).T))
    rot = vecs[:, ::-1].copy()
    if np.linalg.det(rot) < 0:
        rot[:, 2] *= -1
    local = (points - mean) @ rot
    lo, hi = local.min(axis=0), local.max(axis=0)
    return OBB(mean + rot @ ((lo + hi) / 2), rot, hi - lo)


def knn_edges(centroids: np.ndarray, up: np.ndarray, k: int, radius: float) -> list[Edge]:
    """Each node to its ``k`` nearest neighbours within ``radius``; undirected, stored once with
    source < target. Relation of source w.r.t. target: 'above'/'below' when the offset along
    ``up`` exceeds the horizontal offset, else 'near'."""
    n = len(centroids)
    if n < 2:
        return []
    dist, idx = cKDTree(centroids).query(centroids, k=min(k + 1, n), distance_upper_bound=radius)
    rows = np.repeat(np.arange(n), dist.shape[1])
    cols, dist = idx.ravel(), dist.ravel()
    ok = np.isfinite(dist) & (cols != rows)
    pairs = np.unique(np.sort(np.stack([rows[ok], cols[ok]], axis=1), axis=1), axis=0)
    edges = []
    for a, b in pairs:
        offset = centroids[a] - centroids[b]
        vertical = float(offset @ up)
        horizontal = float(np.linalg.norm(offset - vertical * up))
        relation = "near" if abs(vertical) <= horizontal else ("above" if vertical > 0 else "below")
        edges.append(Edge(int(a), int(b), float(np.linalg.norm(offset)), relation))
    return edges
