"""Stage 6, registration (method.md §6): one pose hypothesis per matched pair, voted by inlier ratio.

For every matched pair ``(A_i, A'_i)`` (reference node, source node) the two instances' fused
points get FPFH descriptors, mutual-nearest-neighbour correspondences and a RANSAC rigid fit
``T_i`` (:mod:`~prose.stages.registration.hypotheses`). Each ``T_i`` is scored on its own by
the fraction of the source cloud that lands near the reference cloud
(:mod:`~prose.stages.registration.scoring`); the highest score wins, so a minority of wrong or
moved-object pairs cannot win; equal scores go to the hypothesis that aligns more matched pairs
(centroids within ``support_distance_m``). When no hypothesis is usable (>= 3 RANSAC inliers,
proper rotation, score >= ``min_score``) the whole clouds are registered directly
(:mod:`~prose.stages.registration.fallback`) and the result says why it ran; otherwise the
result is invalid (identity, :mod:`~prose.stages.registration.refusal`).

What the defaults add to method.md §6 (each a ``RegistrationConfig`` field; the
``method-registration`` preset turns them all off): gravity-constrained pair hypotheses
(:mod:`~prose.stages.registration.gravity`), the objects+cloud vote, whole-cloud point-to-plane
ICP (:mod:`~prose.stages.registration.icp`), the refit of the winner on the correspondences of
the pairs it aligns (when ICP is off), the ambiguity refusal and the objects' colours settling
a disagreement of the room's shape and its furniture (``appearance_decides``), the fallback
competing with weak pairs, the early exit and adaptive RANSAC stopping. When either capture is non-metric the result
is a similarity (:mod:`~prose.stages.registration.scale`).

Everything is deterministic for ``seed`` and does not depend on the thread count (no BLAS in
the fits, single-threaded nearest-neighbour queries).

Conventions: metres; ``T`` (4, 4) maps source points into the reference frame,
``X_ref = s R @ X_src + t`` (``s`` = 1 unless the scale was estimated). The result is a
:class:`~prose.stages.registration.result.Registration` (artifact ``registration.json``).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from prose.config import RegistrationConfig
from prose.stages.registration.fallback import register_fallback
from prose.stages.registration.hypotheses import HypothesisSearch, make_hypotheses
from prose.stages.registration.icp import PointToPlaneICP, final_icp, levelling, polish
from prose.stages.registration.phases import PhaseClock
from prose.stages.registration.ransac import inlier_mask, kabsch
from prose.stages.registration.refusal import ambiguity, appearance_decides, colours_prefer, invalid, select_winner
from prose.stages.registration.result import Hypothesis, Registration
from prose.stages.registration.scale import finish_similarity, scale_candidates, scale_graph
from prose.stages.registration.scoring import (
    ObjectColourScorer,
    Support,
    VoteScorer,
    supporting_pairs,
    voting_scorer,
)
from prose.stages.scene_graph import SceneGraph
from prose.transforms import as_points, is_proper_rigid

#: The metre thresholds that the captures' depth noise scales (prose.stages.depth_noise): inlier
#: distances of RANSAC, of the vote and of ICP. Voxels, caps and the support distance stay.
NOISE_SCALED = ("inlier_threshold_m", "score_distance_m", "icp_coarse_distances_m", "icp_distances_m")


def noise_scaled(conf: RegistrationConfig, scale: float) -> RegistrationConfig:
    """``conf`` with the :data:`NOISE_SCALED` distances multiplied by ``scale`` (``conf`` itself at
    1), and above 1 the levelled fine ICP's robust kernel ``noisy_icp_kernel_m`` times ``scale``."""
    if scale == 1.0:
        return conf
    update: dict = {}
    for name in NOISE_SCALED:
        value = getattr(conf, name)
        update[name] = tuple(v * scale for v in value) if isinstance(value, tuple) else value * scale
    if scale > 1.0 and conf.noisy_icp_kernel_m is not None:
        update["icp_kernel_m"] = conf.noisy_icp_kernel_m * scale
    return conf.model_copy(update=update)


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
    ValueError.
    """
    clock = PhaseClock()
    ref_cloud = as_points(reference_cloud, "reference_cloud")
    src_cloud = as_points(source_cloud, "source_cloud")
    pairs = _check_pairs(pairs, reference, source)
    if len(ref_cloud) == 0 or len(src_cloud) == 0:
        which = "reference_cloud" if len(ref_cloud) == 0 else "source_cloud"
        return invalid(f"{which} is empty: nothing to register", 0.0, [], [])
    estimate = conf.estimate_scale == "always" or (conf.estimate_scale == "auto" and not all(metric))
    if not estimate:
        result = _register_rigid(reference, source, ref_cloud, src_cloud, pairs, conf, clock)[0]
    else:
        result = _register_similarity(reference, source, ref_cloud, src_cloud, pairs, conf, clock)
    result.timings_s = dict(clock.t)
    return result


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


def _register_similarity(
    reference: SceneGraph,
    source: SceneGraph,
    ref_cloud: np.ndarray,
    src_cloud: np.ndarray,
    pairs: list[tuple[int, int]],
    conf: RegistrationConfig,
    clock: PhaseClock,
) -> Registration:
    """Sim(3): the rigid search on the source rescaled by a coarse scale, the winner refined with
    scale. Candidates (:func:`scale_candidates`) are tried in order until a strong one (at
    least 3 pairs, 3 agreeing ratios) registers validly; otherwise the valid result with the
    highest symmetric inlier ratio wins (the first candidate when none is valid)."""
    with clock("scale"):
        candidates = scale_candidates(reference, source, pairs, ref_cloud, src_cloud)
    best: Registration | None = None
    tried = []
    for s0, info in candidates:
        result, scorer = _register_rigid(
            reference, scale_graph(source, s0), ref_cloud, src_cloud * s0, pairs, conf, clock
        )
        with clock("scale"):
            finish_similarity(result, s0, info, scorer, ref_cloud, src_cloud * s0, conf)
        sym = result.scale_info["symmetric_score"]
        tried.append(
            {
                "from": info["from"],
                "initial": s0,
                "valid": result.valid,
                "score": float(result.score),
                "symmetric_score": sym,
                "scale": float(result.scale),
            }
        )
        if best is None or (result.valid and (not best.valid or sym > best.scale_info["symmetric_score"])):
            best = result
        if result.valid and info["strong"]:
            break  # the matched pairs agree on a scale and it registered: the clouds' cues are rougher
    if best is None:
        raise ValueError("scale_candidates returned no scale to register at")
    best.scale_info["candidates"] = tried
    return best


def _register_rigid(
    reference: SceneGraph,
    source: SceneGraph,
    ref_cloud: np.ndarray,
    src_cloud: np.ndarray,
    pairs: list[tuple[int, int]],
    conf: RegistrationConfig,
    clock: PhaseClock,
) -> tuple[Registration, VoteScorer]:
    """The rigid search (hypotheses, vote, fallback, refinement) on clouds of one scale, and its
    scorer."""
    with clock("vote"):
        scorer = voting_scorer(reference, source, ref_cloud, src_cloud, conf, clock)
    support = Support(pairs, reference, source, conf)
    search = make_hypotheses(reference, source, pairs, scorer, support, conf)
    hypotheses, skipped = search.hypotheses, search.skipped
    icp = None
    if conf.icp:
        with clock("icp_coarse"):
            icp = PointToPlaneICP(ref_cloud, src_cloud, conf.icp_voxel_m, conf.icp_max_points)
            polish(hypotheses, icp, scorer, conf)
    with clock("support"):
        for h in hypotheses:
            h.n_support = len(support(h.transform))
    best = select_winner(hypotheses, conf)
    fallback = None
    if best is None or hypotheses[best].score < conf.fallback_below_score:
        # No pair, or only weak ones: the full-cloud fallback competes (all pairs may be wrong).
        with clock("fallback"):
            fallback = register_fallback(
                reference, source, ref_cloud, src_cloud, scorer, support, hypotheses, skipped, icp, conf
            )
    centre = src_cloud.mean(axis=0)
    colours = (
        ObjectColourScorer(reference, source, conf)
        if (conf.colour_check or conf.appearance_decides) and ObjectColourScorer.applies(reference, source)
        else None
    )
    checks = _Checks(hypotheses, skipped, centre, colours, conf)
    with clock("vote"):
        if fallback is not None and (best is None or (fallback.valid and fallback.score > hypotheses[best].score)):
            decided = checks.fallback(fallback)
        else:
            assert best is not None
            decided = checks.winner(best)
    if isinstance(decided, Registration):
        return decided, scorer
    best = decided
    return _winner_result(search, best, pairs, reference, source, support, scorer, icp, conf, clock), scorer


@dataclass
class _Checks:
    """What decides between the vote's winner and the other answers: the hypotheses (and the
    pairs that made none), the source cloud's centre, the furniture's colours (None: off)."""

    hypotheses: list[Hypothesis]
    skipped: list
    centre: np.ndarray
    colours: ObjectColourScorer | None
    conf: RegistrationConfig

    def _index(self, hypothesis: Hypothesis) -> int:
        return next(i for i, h in enumerate(self.hypotheses) if h is hypothesis)

    def fallback(self, fallback: Registration) -> Registration | int:
        """The full-cloud fallback won: it, or refused, or (the colours preferring one of the
        pairs' hypotheses) the index of that hypothesis."""
        if not fallback.valid or self.colours is None:
            return fallback
        # The fallback's winner is the last of its hypotheses (register_fallback).
        winner, rivals = fallback.hypotheses[-1], fallback.hypotheses
        preferred, refused = colours_prefer(winner, rivals, self.centre, self.colours, self.conf)
        if refused is not None:
            return invalid(f"{fallback.reason}; {refused}", fallback.score, fallback.hypotheses, self.skipped)
        return fallback if preferred is None else self._index(preferred)

    def winner(self, best: int) -> Registration | int:
        """A pair hypothesis won: the index of the one to return (it, or the one the colours
        decide for), or refused (ambiguous, or the colours against it)."""
        winner, conf = self.hypotheses[best], self.conf
        ambiguous = ambiguity(winner, self.hypotheses, self.centre, conf)
        if ambiguous:
            decided = (
                appearance_decides(winner, self.hypotheses, self.centre, self.colours, conf)
                if conf.appearance_decides and self.colours is not None
                else None
            )
            if decided is None:
                return invalid(ambiguous, winner.score, self.hypotheses, self.skipped)
            return self._index(decided)
        if self.colours is not None:
            preferred, refused = colours_prefer(winner, self.hypotheses, self.centre, self.colours, conf)
            if refused is not None:
                return invalid(refused, winner.score, self.hypotheses, self.skipped)
            if preferred is not None:
                return self._index(preferred)
        return best


def _winner_result(
    search: HypothesisSearch,
    best: int,
    pairs: list[tuple[int, int]],
    reference: SceneGraph,
    source: SceneGraph,
    support: Support,
    scorer: VoteScorer,
    icp: PointToPlaneICP | None,
    conf: RegistrationConfig,
    clock: PhaseClock,
) -> Registration:
    """The registration of the winning pair hypothesis: refined (refit or whole-cloud ICP) and
    with the pairs that support the final transform."""
    hypotheses, winner = search.hypotheses, search.hypotheses[best]
    if winner.reference_node is None or winner.source_node is None:
        raise ValueError(f"hypothesis {best} ({winner.kind}) was made from no matched pair; it cannot win as one")
    T, score, refined = winner.transform, winner.score, False
    # ICP on the whole clouds supersedes the refit on pair correspondences, which (scored by a
    # 5 cm inlier ratio) can trade a centimetre-accurate winner for a slightly worse fit.
    if conf.refine and icp is None:
        with clock("refine"):
            T, score, refined = _refine(search, best, support, scorer, conf)
    with clock("icp_fine"):
        T, score, polished = final_icp(T, score, icp, scorer, conf, levelling(reference, source, conf))
    with clock("support"):
        supporting_final = supporting_pairs(T, pairs, reference, source, conf)
    return Registration(
        transform=T,
        scale=1.0,
        valid=True,
        reason=None,
        method="pairs",
        winner=(winner.reference_node, winner.source_node),
        score=score,
        hypotheses=hypotheses,
        supporting_pairs=supporting_final,
        refined=refined,
        skipped=search.skipped,
        icp=polished,
    )


def _refine(
    search: HypothesisSearch, best: int, support: Support, scorer: VoteScorer, conf: RegistrationConfig
) -> tuple[np.ndarray, float, bool]:
    """Refit the winner ``search.candidates[best]`` on the correspondences of the pairs it aligns
    that agree with it (within the RANSAC threshold under the winner's T); keep the refit only
    when it does not score lower. Returns ``(T, score, refined)``."""
    winner = search.candidates[best].hypothesis
    # The winner's own correspondences always take part (a partial view can move its centroid
    # past the support distance), then those of every pair it aligns.
    supporting = support(winner.transform)
    evidence = [
        c.evidence
        for i, c in enumerate(search.candidates)
        if i == best or (c.hypothesis.reference_node, c.hypothesis.source_node) in supporting
    ]
    src = np.concatenate([e.src for e in evidence]) if evidence else np.zeros((0, 3))
    dst = np.concatenate([e.dst for e in evidence]) if evidence else np.zeros((0, 3))
    best_T, best_score, refined = winner.transform, winner.score, False
    T = winner.transform
    agree = inlier_mask(T, src, dst, conf.inlier_threshold_m)
    # Iterated: a refit over several instances spread through the room sharpens the rotation,
    # which brings more of the far instances' correspondences under the threshold.
    for _ in range(10):
        if agree.sum() < 3:
            break
        T = kabsch(src[agree], dst[agree])
        score = scorer(T)
        if is_proper_rigid(T) and score >= best_score:
            best_T, best_score, refined = T, score, True
        new_agree = inlier_mask(T, src, dst, conf.inlier_threshold_m)
        if np.array_equal(new_agree, agree):
            break
        agree = new_agree
    return best_T, best_score, refined
