"""The full-cloud fallback of registration (method.md §6): when no pair hypothesis is usable,
register the two whole clouds directly and report it.

FPFH of both clouds at ``fallback_voxel_m``, enlarged by steps of 1.25x until each cloud has at
most ``fallback_max_points`` points (the pairs' rule, :func:`descriptors.descriptor_voxel`), mutual
nearest neighbours, the same RANSAC with a ``fallback_threshold_factor`` x voxel threshold; the
result is held to the same ``min_score`` as the pairs.

Why the voxel and not a random subset of keypoints: a subset keeps each point's counterpart in
the other cloud with the subset's probability only, so mutual matching mostly pairs points that
are not counterparts. Measured on the default suite's seeds 1000, 1003, 1006 and 1007: 20 000
random keypoints of the 5 cm clouds (14 000 to 46 000 points) gave 3 RANSAC inliers on 1007
(a wrong transform), the enlarged voxel (6 to 10 cm) 72 to 122 inliers and transforms within
1° and 9 cm of the truth before ICP, at half the FPFH time (every point of a subset's
neighbourhoods needed its histogram anyway).
"""

from __future__ import annotations

import numpy as np

import prose.stages.registration.descriptors as descriptors
from prose.config import RegistrationConfig
from prose.stages.registration.icp import PointToPlaneICP, final_icp, levelling, polish
from prose.stages.registration.ransac import mutual_nearest, ransac_rigid
from prose.stages.registration.refusal import ambiguity, invalid, usable, why_fallback
from prose.stages.registration.result import Hypothesis, Registration
from prose.stages.registration.scoring import Support, VoteScorer, supporting_pairs
from prose.stages.scene_graph import SceneGraph


def full_cloud_hypothesis(
    reference_cloud: np.ndarray, source_cloud: np.ndarray, scorer: VoteScorer, conf: RegistrationConfig
) -> Hypothesis | None:
    """The fallback's hypothesis, scored: FPFH of the whole clouds (Q, 3) + mutual NN + RANSAC
    (threshold scaled to the voxel); None when it finds fewer than 3 correspondences or inliers."""
    voxel = descriptors.descriptor_voxel(
        (reference_cloud, source_cloud), conf.fallback_voxel_m, conf.fallback_max_points
    )
    ref_down, ref_feat = descriptors.fpfh_features(reference_cloud, voxel)
    src_down, src_feat = descriptors.fpfh_features(source_cloud, voxel)
    corr = mutual_nearest(src_feat, ref_feat)
    if len(corr) < 3:
        return None
    T, mask = ransac_rigid(
        src_down[corr[:, 0]],
        ref_down[corr[:, 1]],
        conf.ransac_iterations,
        conf.fallback_threshold_factor * voxel,
        conf.seed,
        conf.ransac_confidence,
    )
    if mask.sum() < 3:
        return None
    h = Hypothesis(None, None, len(corr), int(mask.sum()), 0.0, T, kind="fallback")
    scorer.score(h)
    return h


def register_fallback(
    reference: SceneGraph,
    source: SceneGraph,
    ref_cloud: np.ndarray,
    src_cloud: np.ndarray,
    scorer: VoteScorer,
    support: Support,
    hypotheses: list[Hypothesis],
    skipped: list,
    icp: PointToPlaneICP | None,
    conf: RegistrationConfig,
) -> Registration:
    """The result of the full-cloud fallback, competing after the pair ``hypotheses``: valid
    (method "fallback") when its hypothesis is usable and not ambiguous, else invalid; the
    reason says why the fallback ran. With ``icp`` the hypothesis gets the coarse and the fine
    pass like the pairs' ones."""
    why = why_fallback(support.pairs, hypotheses, skipped, conf)
    fallback = full_cloud_hypothesis(ref_cloud, src_cloud, scorer, conf)
    if fallback is not None:
        if icp is not None:
            polish([fallback], icp, scorer, conf)
        fallback.n_support = len(support(fallback.transform))
        hypotheses = hypotheses + [fallback]
    best_score = max((h.score for h in hypotheses), default=0.0)
    if fallback is None or not usable(fallback, conf):
        detail = (
            "fewer than 3 consistent correspondences"
            if fallback is None
            else (f"best score {best_score:.3f} < min_score {conf.min_score:g}")
        )
        return invalid(
            f"{why}; full-cloud fallback found no consistent alignment ({detail})", best_score, hypotheses, skipped
        )
    ambiguous = ambiguity(fallback, hypotheses, src_cloud.mean(axis=0), conf)
    if ambiguous:
        return invalid(f"{why}; full-cloud fallback {ambiguous}", fallback.score, hypotheses, skipped)
    T, score, polished = final_icp(
        fallback.transform, fallback.score, icp, scorer, conf, levelling(reference, source, conf)
    )
    return Registration(
        transform=T,
        scale=1.0,
        valid=True,
        reason=f"{why}; used the full-cloud fallback",
        method="fallback",
        winner=None,
        score=score,
        hypotheses=hypotheses,
        supporting_pairs=supporting_pairs(T, support.pairs, reference, source, conf),
        skipped=skipped,
        icp=polished,
    )
