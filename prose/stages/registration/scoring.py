"""The vote between hypotheses (method.md §6): inlier ratios, and which matched pairs a transform aligns.

A hypothesis is scored on its own by the fraction of the source's points that land near the
reference's under it (:func:`inlier_ratio`); :class:`VoteScorer` combines the ratios that
``RegistrationConfig.vote_on`` names. :class:`Support` and :func:`supporting_pairs` say which
matched pairs a transform lays onto each other (tie-break, refinement, the result's
``supporting_pairs``).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from scipy.spatial import cKDTree

from prose.config import RegistrationConfig
from prose.stages.registration.phases import PhaseClock
from prose.stages.registration.result import Hypothesis
from prose.stages.scene_graph import SceneGraph
from prose.stages.voxels import voxel_centroids
from prose.transforms import as_points, transform_points


def inlier_ratio(T: np.ndarray, source_cloud: np.ndarray, reference_tree: cKDTree, distance: float) -> float:
    """Fraction of ``source_cloud`` (N, 3) that lands within ``distance`` (inclusive) of a point
    of ``reference_tree`` after applying ``T`` (source -> reference). 0.0 when either is empty."""
    src = np.asarray(source_cloud, np.float64)
    if len(src) == 0 or reference_tree.n == 0:
        return 0.0
    dist, _ = reference_tree.query(transform_points(T, src), k=1, distance_upper_bound=np.nextafter(distance, np.inf))
    return float(np.count_nonzero(dist <= distance)) / len(src)


def subsample(points: np.ndarray, n: int) -> np.ndarray:
    """At most ``n`` of ``points`` (N, ...), evenly strided (deterministic); ``points`` itself when N <= n."""
    if len(points) <= n:
        return points
    return points[np.linspace(0, len(points) - 1, n).astype(np.int64)]


def voxel_downsample(points: np.ndarray, voxel: float) -> np.ndarray:
    """(M, 3) float64 centroids of the occupied cells of a ``voxel`` grid (numpy, deterministic)."""
    return voxel_centroids(as_points(points, "voxel_downsample points"), voxel)


def aligned_pairs(T: np.ndarray, ref_centroids: np.ndarray, src_centroids: np.ndarray, distance: float) -> np.ndarray:
    """(P,) bool: pairs whose source centroid ``T`` maps within ``distance`` of the reference one."""
    if len(src_centroids) == 0:
        return np.zeros(0, bool)
    return np.linalg.norm(transform_points(T, src_centroids) - ref_centroids, axis=1) <= distance


class CloudScorer:
    """Inlier-ratio voting: the source's points at ``score_voxel_m``, at most
    ``score_max_points`` of them (evenly strided, deterministic), against the whole reference."""

    def __init__(self, reference_cloud: np.ndarray, source_cloud: np.ndarray, conf: RegistrationConfig):
        self.tree = cKDTree(reference_cloud)
        self.source = subsample(voxel_downsample(source_cloud, conf.score_voxel_m), conf.score_max_points)
        self.distance = conf.score_distance_m

    def __call__(self, T: np.ndarray) -> float:
        return inlier_ratio(T, self.source, self.tree, self.distance)


#: Reference object points (nearest first, within the vote's distance) among which a source
#: object point looks for one of its colour (:class:`ObjectColourScorer`).
COLOUR_NEIGHBOURS = 8


class ObjectColourScorer:
    """The objects' inlier ratio with appearance: the share of the source's object points (at
    most ``score_max_points``, evenly strided) that land within ``score_distance_m`` of a
    reference object point of their colour (mean RGB within ``colour_tolerance``, 0-1 units),
    among their :data:`COLOUR_NEIGHBOURS` nearest. Not part of the vote: it settles a
    disagreement between the room's shape and its furniture
    (:func:`~prose.stages.registration.refusal.appearance_decides`)."""

    def __init__(self, reference: SceneGraph, source: SceneGraph, conf: RegistrationConfig):
        self.tree = cKDTree(as_points(reference.points, "reference node points"))
        self.reference_colours = np.asarray(reference.colors, np.float32) / 255.0
        keep = subsample(np.arange(len(source.points)), conf.score_max_points)
        self.points = as_points(source.points, "source node points")[keep]
        self.colours = np.asarray(source.colors, np.float32)[keep] / 255.0
        self.distance, self.tolerance = conf.score_distance_m, conf.colour_tolerance

    @staticmethod
    def applies(reference: SceneGraph, source: SceneGraph) -> bool:
        """Both graphs have object points, each with its colour."""
        return all(len(g.points) and len(g.colors) == len(g.points) for g in (reference, source))

    def __call__(self, T: np.ndarray) -> float:
        if len(self.points) == 0 or self.tree.n == 0:
            return 0.0
        dist, near = self.tree.query(
            transform_points(T, self.points),
            k=COLOUR_NEIGHBOURS,
            distance_upper_bound=np.nextafter(self.distance, np.inf),
        )
        found = np.isfinite(dist)
        gap = np.linalg.norm(self.reference_colours[np.where(found, near, 0)] - self.colours[:, None], axis=2)
        return float(np.count_nonzero((found & (gap <= self.tolerance)).any(axis=1))) / len(self.points)


class VoteScorer:
    """The vote (``conf.vote_on``): one inlier ratio, or the geometric mean of the object-point
    and whole-cloud ratios (a hypothesis must explain both). :meth:`components` gives each."""

    def __init__(self, scorers: dict[str, CloudScorer], clock: PhaseClock):
        self.scorers = scorers
        self.clock = clock  # voting time is reported as its own phase, "vote"

    def components(self, T: np.ndarray) -> dict[str, float]:
        with self.clock("vote"):
            return {name: s(T) for name, s in self.scorers.items()}

    @staticmethod
    def combine(parts: dict[str, float]) -> float:
        return float(np.prod(list(parts.values())) ** (1.0 / len(parts)))

    def __call__(self, T: np.ndarray) -> float:
        return self.combine(self.components(T))

    def score(self, h: Hypothesis) -> None:
        """Set ``h.score`` and ``h.scores`` from ``h.transform``."""
        h.scores = self.components(h.transform)
        h.score = self.combine(h.scores)


def voting_scorer(
    reference: SceneGraph,
    source: SceneGraph,
    ref_cloud: np.ndarray,
    src_cloud: np.ndarray,
    conf: RegistrationConfig,
    clock: PhaseClock,
) -> VoteScorer:
    """The scorer that votes between hypotheses (``conf.vote_on``).

    "cloud" is method.md's inlier ratio of the whole source cloud. It is fooled by symmetric
    structure: a box room fits itself turned by 180°, and on a partial scan such a turn can
    explain more of the cloud than the truth. "objects" scores the source's object points
    against the reference's, which the furniture layout makes unambiguous, but alone it
    credits any alignment of a single object. "objects+cloud", the default, is the geometric
    mean of the two: the winner must place the objects and the room. Graphs without object
    points fall back to "cloud".
    """
    cloud = CloudScorer(ref_cloud, src_cloud, conf)
    if conf.vote_on == "cloud" or not len(reference.points) or not len(source.points):
        return VoteScorer({"cloud": cloud}, clock)
    objects = CloudScorer(
        as_points(reference.points, "reference node points"), as_points(source.points, "source node points"), conf
    )
    return VoteScorer(
        {"objects": objects} if conf.vote_on == "objects" else {"objects": objects, "cloud": cloud}, clock
    )


class Support:
    """Which matched pairs a transform aligns: centroids within ``support_distance_m`` (the
    vote's tie-break, the early exit, the refinement). pairs: (reference node, source node)."""

    def __init__(
        self, pairs: list[tuple[int, int]], reference: SceneGraph, source: SceneGraph, conf: RegistrationConfig
    ):
        self.pairs = pairs
        self.ref = node_centroids(reference, [a for a, _ in pairs])
        self.src = node_centroids(source, [b for _, b in pairs])
        self.distance = conf.support_distance_m

    def __call__(self, T: np.ndarray) -> list[tuple[int, int]]:
        return [p for p, ok in zip(self.pairs, aligned_pairs(T, self.ref, self.src, self.distance)) if ok]


def supporting_pairs(
    T: np.ndarray,
    pairs: Sequence[tuple[int, int]],
    reference: SceneGraph,
    source: SceneGraph,
    conf: RegistrationConfig,
    min_overlap: float = 0.3,
) -> list[tuple[int, int]]:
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
        overlap = max(
            inlier_ratio(np.eye(4), moved, cKDTree(ref_pts), conf.score_distance_m),
            inlier_ratio(np.eye(4), ref_pts, cKDTree(moved), conf.score_distance_m),
        )
        if overlap >= min_overlap:
            out.append((a, b))
    return out


def node_centroids(graph: SceneGraph, ids: list[int]) -> np.ndarray:
    """(len(ids), 3) float64 centroids of the nodes ``ids`` of ``graph``, in order."""
    if not ids:
        return np.zeros((0, 3))
    return np.stack([np.asarray(graph.node(i).centroid, np.float64) for i in ids])
