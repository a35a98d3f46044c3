"""Whole-cloud point-to-plane ICP for registration, and how the stage uses it.

:class:`PointToPlaneICP` refines a transform on the two whole clouds; :func:`polish` runs a
coarse pass from the best hypotheses before the vote, :func:`final_icp` a fine pass on the
winner; each keeps its result only when the vote's score does not drop (a project choice
beyond method.md §6: ``RegistrationConfig.icp``). Every transform maps source points into the
reference frame.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from prose.config import RegistrationConfig
from prose.normals import hybrid_neighbours, neighbourhood_normals
from prose.stages.registration.result import Hypothesis
from prose.stages.registration.scoring import VoteScorer, subsample
from prose.stages.voxels import voxel_centroids
from prose.transforms import axis_rotation, is_proper_rigid, transform_points

#: Neighbours of a reference point whose covariance gives its normal (Open3D's usual 30).
NORMAL_NEIGHBOURS = 30


class PointToPlaneICP:
    """Point-to-plane ICP of a source cloud onto a reference cloud, in numpy (bit-reproducible:
    no multi-threaded reductions, unlike Open3D's ICP).

    Both clouds are voxel-downsampled to ``voxel`` once and the source is capped at
    ``max_points`` (evenly strided), so many starting transforms can be refined cheaply. A
    reference normal (PCA of its at most 30 neighbours within 3 * voxel) is estimated the first
    time a correspondence uses it and kept: the ICP passes touch a small part of a large room.
    """

    def __init__(self, reference_cloud: np.ndarray, source_cloud: np.ndarray, voxel: float, max_points: int = 8000):
        self.reference = voxel_centroids(reference_cloud, voxel)
        self.normals = np.full_like(self.reference, np.nan)
        self.radius = 3.0 * voxel
        self.tree = cKDTree(self.reference)
        self.source = subsample(voxel_centroids(source_cloud, voxel), max_points)

    def _normals_at(self, idx: np.ndarray) -> np.ndarray:
        """(K, 3) unit normals of reference points ``idx`` (K,), estimated where not yet known:
        the eigenvector of the smallest eigenvalue of the neighbours' covariance ((0, 0, 1)
        with fewer than 3 neighbours). Sign arbitrary: the point-to-plane step does not see it."""
        need = np.unique(idx[np.isnan(self.normals[idx, 0])])
        if len(need):
            nb, _, ok = hybrid_neighbours(self.tree, self.reference[need], self.radius, NORMAL_NEIGHBOURS)
            self.normals[need] = neighbourhood_normals(self.reference, nb, ok)
        return self.normals[idx]

    def __call__(
        self, T: np.ndarray, distances: tuple[float, ...], iterations: int, max_points: int | None = None
    ) -> np.ndarray:
        """Refine ``T`` (4, 4) coarse to fine over the correspondence ``distances``, on at most
        ``max_points`` of the source points (evenly strided; None: all kept at construction)."""
        T = np.asarray(T, np.float64).copy()
        source = self.source if max_points is None else subsample(self.source, max_points)
        for distance in distances:
            for _ in range(iterations):
                step = self._step(T, distance, source)
                if step is None:
                    break
                T = step @ T
                if np.abs(step - np.eye(4)).max() < 1e-7:
                    break
        return T

    def _step(self, T: np.ndarray, distance: float, source: np.ndarray) -> np.ndarray | None:
        """One Gauss-Newton step of the linearised point-to-plane error, or None (too few pairs)."""
        p = transform_points(T, source)
        d, idx = self.tree.query(p, distance_upper_bound=distance)
        ok = np.isfinite(d)
        if ok.sum() < 6:
            return None
        p, q, n = p[ok], self.reference[idx[ok]], self._normals_at(idx[ok])
        J = np.concatenate([np.cross(p, n), n], axis=1)  # d(residual)/d(rotation vector, translation)
        r = np.einsum("ij,ij->i", p - q, n)
        x = np.linalg.lstsq(J.T @ J, -J.T @ r, rcond=None)[0]
        step = np.eye(4)
        angle = float(np.linalg.norm(x[:3]))
        step[:3, :3] = axis_rotation(x[:3] / angle, angle) if angle > 1e-12 else np.eye(3)
        step[:3, 3] = x[3:]
        return step


def polish(hypotheses: list[Hypothesis], icp: PointToPlaneICP, scorer: VoteScorer, conf: RegistrationConfig) -> None:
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


def final_icp(
    T: np.ndarray, score: float, icp: PointToPlaneICP | None, scorer: VoteScorer, conf: RegistrationConfig
) -> tuple[np.ndarray, float, bool]:
    """Fine point-to-plane ICP on the whole clouds; kept only when the score does not drop."""
    if icp is None:
        return T, score, False
    refined = icp(T, conf.icp_distances_m, conf.icp_iterations)
    new = scorer(refined)
    if is_proper_rigid(refined) and new >= score:
        return refined, new, True
    return T, score, False
