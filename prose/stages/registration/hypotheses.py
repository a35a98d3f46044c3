"""Pair hypotheses (method.md §6): candidate transforms made from each matched pair, and the early exit.

Each matched pair ``(A_i, A'_i)`` (reference node, source node) makes an FPFH hypothesis:
descriptors of the two instances' fused points, mutual nearest neighbours, RANSAC. With
``gravity_hypotheses`` (a project addition) it also makes gravity-constrained ones
(:mod:`prose.stages.registration.gravity`). Each hypothesis is scored by the vote as soon as it
is made, so the search can stop early (``early_exit_score``, :func:`make_hypotheses`), and a
pair that the best so far already aligns, with enough others, makes no FPFH one
(``fpfh_skip_support``, :func:`already_aligned`).

A pair that makes no hypothesis of a kind says why (:attr:`PairOutcome.skipped`); the result
lists it in ``skipped``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

import prose.stages.registration.descriptors as descriptors
from prose.config import RegistrationConfig
from prose.stages.registration.gravity import gravity_pair_hypotheses
from prose.stages.registration.phases import PhaseClock
from prose.stages.registration.ransac import mutual_nearest, ransac_rigid
from prose.stages.registration.result import Hypothesis
from prose.stages.registration.scoring import Support, VoteScorer
from prose.stages.scene_graph import SceneGraph
from prose.transforms import as_points, transform_points

#: The order in which the kinds of pair hypotheses are made: the gravity ones cost about a fifth
#: of an FPFH one, so with the early exit they come first.
SEARCH_ORDER = ("gravity", "fpfh")


@dataclass
class PairEvidence:
    """Putative correspondences of one pair, world frames: src (K, 3) source, dst (K, 3) reference."""

    src: np.ndarray
    dst: np.ndarray


@dataclass
class Candidate:
    """A hypothesis and the correspondences that made it (the winner's refinement reuses them)."""

    hypothesis: Hypothesis
    evidence: PairEvidence


@dataclass
class PairOutcome:
    """What one kind of hypothesis made of one matched pair: its candidates (scores not yet
    set), or none and why (``skipped``)."""

    candidates: list[Candidate] = field(default_factory=list)
    skipped: str | None = None


@dataclass
class HypothesisSearch:
    """Every pair's candidates, in the order of the full search (pair by pair, its FPFH
    hypothesis first, then its gravity ones), and the ``(pair, why)`` of those not made."""

    candidates: list[Candidate] = field(default_factory=list)
    skipped: list[tuple[tuple[int, int], str]] = field(default_factory=list)

    @property
    def hypotheses(self) -> list[Hypothesis]:
        return [c.hypothesis for c in self.candidates]


def fpfh_hypothesis(
    reference: SceneGraph, source: SceneGraph, pair: tuple[int, int], conf: RegistrationConfig, clock: PhaseClock
) -> PairOutcome:
    """The method.md hypothesis of one matched pair: FPFH of both instances (one shared voxel,
    :func:`~prose.stages.registration.descriptors.descriptor_voxel`), mutual nearest neighbours,
    RANSAC; or why it makes none."""
    ref_pts = as_points(reference.node_points(pair[0]), f"reference node {pair[0]} points")
    src_pts = as_points(source.node_points(pair[1]), f"source node {pair[1]} points")
    smallest = min(len(ref_pts), len(src_pts))
    if smallest < conf.min_instance_points:
        return PairOutcome(skipped=f"instance has {smallest} points (< min_instance_points {conf.min_instance_points})")
    with clock("descriptors"):
        voxel = descriptors.descriptor_voxel((ref_pts, src_pts), conf.descriptor_voxel_m, conf.descriptor_max_points)
        ref_down, ref_feat = descriptors.fpfh_features(ref_pts, voxel, conf.descriptor_max_points, conf.seed)
        src_down, src_feat = descriptors.fpfh_features(src_pts, voxel, conf.descriptor_max_points, conf.seed)
        corr = mutual_nearest(src_feat, ref_feat)
    if len(corr) < 3:
        return PairOutcome(skipped=f"{len(corr)} mutual {descriptors.DESCRIPTOR.upper()} correspondences (< 3)")
    evidence = PairEvidence(src_down[corr[:, 0]], ref_down[corr[:, 1]])
    with clock("ransac"):
        T, mask = ransac_rigid(
            evidence.src,
            evidence.dst,
            conf.ransac_iterations,
            conf.inlier_threshold_m,
            conf.seed,
            conf.ransac_confidence,
        )
    n_inliers = int(mask.sum())
    if n_inliers < 3:
        return PairOutcome(skipped=f"RANSAC found no consistent alignment ({n_inliers} inliers of {len(corr)})")
    return PairOutcome([Candidate(Hypothesis(pair[0], pair[1], len(corr), n_inliers, 0.0, T), evidence)])


def gravity_hypotheses(
    reference: SceneGraph, source: SceneGraph, pair: tuple[int, int], conf: RegistrationConfig
) -> PairOutcome:
    """Gravity-constrained hypotheses of one pair, each with its nearest-neighbour
    correspondences (which the refinement can reuse); or why it makes none."""
    ref_pts = reference.node_points(pair[0]).astype(np.float64)
    src_pts = source.node_points(pair[1]).astype(np.float64)
    smallest = min(len(ref_pts), len(src_pts))
    if smallest < conf.min_instance_points:
        return PairOutcome(
            skipped=f"gravity: instance has {smallest} points (< min_instance_points {conf.min_instance_points})"
        )
    tree = cKDTree(ref_pts)
    out = PairOutcome()
    for T, _ in gravity_pair_hypotheses(
        ref_pts, src_pts, reference.up, source.up, conf.inlier_threshold_m, keep=conf.gravity_candidates
    ):
        d, idx = tree.query(transform_points(T, src_pts), distance_upper_bound=conf.inlier_threshold_m)
        ok = np.isfinite(d)
        out.candidates.append(
            Candidate(
                Hypothesis(pair[0], pair[1], len(src_pts), int(ok.sum()), 0.0, T, kind="gravity"),
                PairEvidence(src_pts[ok], ref_pts[idx[ok]]),
            )
        )
    return out


def make_hypotheses(
    reference: SceneGraph,
    source: SceneGraph,
    pairs: list[tuple[int, int]],
    scorer: VoteScorer,
    support: Support,
    conf: RegistrationConfig,
) -> HypothesisSearch:
    """Every pair's hypotheses (FPFH, then gravity-constrained ones), scored by ``scorer``.

    Early exit (``conf.early_exit_score``): the kinds are made in :data:`SEARCH_ORDER`, pairs
    in input order; once a hypothesis scores at least ``early_exit_score`` and aligns a
    majority of the matched pairs, and at least ``early_exit_support`` of them, no further
    hypothesis is made and each one left out is listed in ``skipped`` with why. A moved or
    wrong pair aligns only itself, so it cannot stop the search, and a transform that a
    majority of the pairs agree on cannot be outvoted in support by the pairs left out. The
    returned order is that of the full search, so without an exit the result is exactly the one
    of making them all.
    """
    made = {kind: [PairOutcome() for _ in pairs] for kind in SEARCH_ORDER}
    scored: list[Hypothesis] = []
    stop: str | None = None
    for kind in SEARCH_ORDER:
        if kind == "gravity" and not conf.gravity_hypotheses:
            continue
        for i, pair in enumerate(pairs):
            if stop is not None:
                made[kind][i] = PairOutcome(skipped=f"{kind} {stop}")
                continue
            aligned = already_aligned(scored, support, pair, conf) if kind == "fpfh" else None
            if aligned is not None:
                made[kind][i] = PairOutcome(skipped=aligned)
            elif kind == "gravity":
                with scorer.clock("gravity"):
                    made[kind][i] = gravity_hypotheses(reference, source, pair, conf)
            else:
                made[kind][i] = fpfh_hypothesis(reference, source, pair, conf, scorer.clock)
            for candidate in made[kind][i].candidates:
                scorer.score(candidate.hypothesis)
                scored.append(candidate.hypothesis)
            stop = early_exit(scored, support, conf)
    search = HypothesisSearch()
    for i, pair in enumerate(pairs):
        for outcome in (made["fpfh"][i], made["gravity"][i]):
            search.candidates.extend(outcome.candidates)
            if outcome.skipped is not None:
                search.skipped.append((pair, outcome.skipped))
    return search


def already_aligned(
    hypotheses: Sequence[Hypothesis], support: Support, pair: tuple[int, int], conf: RegistrationConfig
) -> str | None:
    """Why ``pair`` needs no FPFH hypothesis (``conf.fpfh_skip_support``), or None: the best
    hypothesis so far aligns it, and at least ``fpfh_skip_support`` matched pairs with it."""
    if conf.fpfh_skip_support is None or not hypotheses:
        return None
    best = max(hypotheses, key=lambda h: h.score)
    aligned = support(best.transform)
    if pair not in aligned or len(aligned) < conf.fpfh_skip_support:
        return None
    return (
        f"fpfh hypothesis not needed: the {best.kind} hypothesis of pair ({best.reference_node}, "
        f"{best.source_node}), the best so far (score {best.score:.3f}), aligns this pair and "
        f"{len(aligned) - 1} other of the {len(support.pairs)} matched pairs"
    )


def early_exit(hypotheses: Sequence[Hypothesis], support: Support, conf: RegistrationConfig) -> str | None:
    """Why the search can stop (:func:`make_hypotheses`), or None: the best-scoring hypothesis
    so far reaches ``early_exit_score`` and aligns enough of the matched pairs."""
    if conf.early_exit_score is None or not hypotheses:
        return None
    best = max(hypotheses, key=lambda h: h.score)
    if best.score < conf.early_exit_score:
        return None
    n = len(support(best.transform))
    if n < conf.early_exit_support or 2 * n <= len(support.pairs):
        return None
    return (
        f"hypothesis not needed: early exit after the {best.kind} hypothesis of pair ({best.reference_node}, "
        f"{best.source_node}) scored {best.score:.3f} and aligned {n} of {len(support.pairs)} matched pairs"
    )
