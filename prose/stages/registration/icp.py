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
from prose.stages.registration.gravity import Levelling
from prose.stages.registration.result import Hypothesis
from prose.stages.registration.scoring import VoteScorer, subsample
from prose.stages.scene_graph import SceneGraph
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
        self,
        T: np.ndarray,
        distances: tuple[float, ...],
        iterations: int,
        max_points: int | None = None,
        up: np.ndarray | None = None,
        kernel: float | None = None,
    ) -> np.ndarray:
        """Refine ``T`` (4, 4) coarse to fine over the correspondence ``distances``, on at most
        ``max_points`` of the source points (evenly strided; None: all kept at construction).
        With ``up`` (unit (3,), reference frame) each step turns only about ``up`` (a yaw) and
        translates: 4 degrees of freedom, the tilt of ``T`` kept. With ``kernel`` (metres) each
        correspondence is weighted by the Geman-McClure weight of its point-to-plane residual r,
        ``1 / (1 + (r / kernel)^2)^2``, so the thick tails of noisy depth do not pull the fit."""
        T = np.asarray(T, np.float64).copy()
        source = self.source if max_points is None else subsample(self.source, max_points)
        for distance in distances:
            for _ in range(iterations):
                step = self._step(T, distance, source, up, kernel)
                if step is None:
                    break
                T = step @ T
                if np.abs(step - np.eye(4)).max() < 1e-7:
                    break
        return T

    def _step(
        self,
        T: np.ndarray,
        distance: float,
        source: np.ndarray,
        up: np.ndarray | None = None,
        kernel: float | None = None,
    ) -> np.ndarray | None:
        """One Gauss-Newton step of the linearised point-to-plane error, or None (too few pairs);
        with ``up``, the rotation is restricted to one about ``up``; with ``kernel``, iteratively
        reweighted (Geman-McClure, :meth:`__call__`)."""
        p = transform_points(T, source)
        d, idx = self.tree.query(p, distance_upper_bound=distance)
        ok = np.isfinite(d)
        if ok.sum() < 6:
            return None
        p, q, n = p[ok], self.reference[idx[ok]], self._normals_at(idx[ok])
        J = np.concatenate([np.cross(p, n), n], axis=1)  # d(residual)/d(rotation vector, translation)
        r = np.einsum("ij,ij->i", p - q, n)
        if up is not None:
            # A rotation vector theta * up: d(residual)/d(theta) = (p x n) . up.
            J = np.concatenate([(J[:, :3] @ up)[:, None], n], axis=1)
        Jw = J if kernel is None else J / ((1.0 + (r / kernel) ** 2) ** 2)[:, None]
        x = np.linalg.lstsq(Jw.T @ J, -Jw.T @ r, rcond=None)[0]
        if up is not None:
            x = np.concatenate([x[0] * up, x[1:]])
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


def levelling(reference: SceneGraph, source: SceneGraph, conf: RegistrationConfig) -> Levelling | None:
    """The up axes as a constraint on the fine ICP (``conf.icp_levelled``), or None: off, or an
    up that is only the camera's guess."""
    if not conf.icp_levelled or "camera" in (reference.up_source, source.up_source):
        return None
    return Levelling(source.up, reference.up, conf.level_max_tilt_deg)


def final_icp(
    T: np.ndarray,
    score: float,
    icp: PointToPlaneICP | None,
    scorer: VoteScorer,
    conf: RegistrationConfig,
    levelling: Levelling | None = None,
) -> tuple[np.ndarray, float, bool]:
    """Fine point-to-plane ICP on the whole clouds; kept only when the score does not drop.

    With ``levelling`` that applies to ``T`` (the two up axes agree under it to within its
    tilt bound), ``T`` is levelled first and the ICP moves only yaw and translation, with the
    robust kernel ``icp_kernel_m`` and ``icp_fine_iterations``. Noisy depth makes the vote's
    inlier ratio favour a tilted fit of the noise by a few per cent, so the levelled result is
    kept unless its score drops below the input's over ``min_margin`` (then it is not the same
    answer, and the 6-DOF pass runs as without levelling)."""
    if icp is None:
        return T, score, False
    if levelling is not None and levelling.applies(T):
        start = levelling.level(T, transform_points(T, icp.source.mean(axis=0)[None])[0])
        refined = icp(
            start, conf.icp_distances_m, conf.icp_fine_iterations, up=levelling.up_reference, kernel=conf.icp_kernel_m
        )
        new = scorer(refined)
        if is_proper_rigid(refined) and new * (conf.min_margin or 1.0) >= score:
            return refined, new, True
    refined = icp(T, conf.icp_distances_m, conf.icp_iterations)
    new = scorer(refined)
    if is_proper_rigid(refined) and new >= score:
        return refined, new, True
    return T, score, False
