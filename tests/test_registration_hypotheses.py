"""Tests of prose.stages.registration.hypotheses: typed pair outcomes, FPFH and gravity hypotheses,
pairs that make none and say why."""

from __future__ import annotations

import numpy as np
import pytest

import prose.stages.registration.descriptors as descriptors
from prose.stages.registration.hypotheses import PairOutcome, fpfh_hypothesis, gravity_hypotheses, make_hypotheses
from prose.stages.registration.phases import PhaseClock
from prose.stages.registration.register import register
from prose.stages.registration.scoring import Support, voting_scorer
from prose.transforms import transform_points
from tests.registration_scenes import CONF, Pair, add_node, assert_accurate, make_pair, run


@pytest.fixture(scope="module")
def room() -> Pair:
    return make_pair(0)


def test_a_pair_makes_one_fpfh_candidate_with_its_correspondences(room):
    clock = PhaseClock()
    outcome = fpfh_hypothesis(room.reference, room.source, (6, 106), CONF, clock)
    assert outcome.skipped is None and len(outcome.candidates) == 1
    [candidate] = outcome.candidates
    h, e = candidate.hypothesis, candidate.evidence
    assert (h.reference_node, h.source_node, h.kind, h.score) == (6, 106, "fpfh", 0.0)  # the vote scores it later
    assert e.src.shape == e.dst.shape == (h.n_correspondences, 3) and 3 <= h.n_inliers <= h.n_correspondences
    assert_accurate(h.transform, room.T_gt)
    assert set(clock.t) == {"descriptors", "ransac"}


def test_gravity_candidates_of_a_pair_are_typed_and_keep_their_correspondences(room):
    outcome = gravity_hypotheses(room.reference, room.source, (6, 106), CONF)
    assert outcome.skipped is None and 1 <= len(outcome.candidates) <= CONF.gravity_candidates
    for c in outcome.candidates:
        assert c.hypothesis.kind == "gravity" and c.hypothesis.n_inliers == len(c.evidence.src) == len(c.evidence.dst)
        d = np.linalg.norm(transform_points(c.hypothesis.transform, c.evidence.src) - c.evidence.dst, axis=1)
        assert (d <= CONF.inlier_threshold_m).all()


def test_a_tiny_instance_is_a_skipped_outcome_not_a_candidate(room):
    tiny = np.random.default_rng(0).uniform(0, 0.05, (12, 3)) + [3.0, 2.5, 1.0]
    reference = add_node(room.reference, 50, tiny)
    source = add_node(room.source, 150, transform_points(np.linalg.inv(room.T_gt), tiny))
    why = "instance has 12 points (< min_instance_points 30)"
    assert fpfh_hypothesis(reference, source, (50, 150), CONF, PhaseClock()) == PairOutcome([], why)
    assert gravity_hypotheses(reference, source, (50, 150), CONF) == PairOutcome([], f"gravity: {why}")


def test_search_order_is_pair_by_pair_fpfh_first_and_every_hypothesis_is_scored(room):
    pairs = [(3, 103), (6, 106)]
    clock = PhaseClock()
    conf = CONF.model_copy(update={"early_exit_score": None})
    scorer = voting_scorer(room.reference, room.source, room.reference_cloud, room.source_cloud, conf, clock)
    search = make_hypotheses(
        room.reference, room.source, pairs, scorer, Support(pairs, room.reference, room.source, conf), conf
    )
    made = [(h.reference_node, h.kind) for h in search.hypotheses]
    assert made[0] == (3, "fpfh") and made.index((6, "fpfh")) > made.index((3, "gravity"))
    assert [p for p, _ in made] == sorted(p for p, _ in made) and not search.skipped
    assert all(h.score > 0 and set(h.scores) == {"objects", "cloud"} for h in search.hypotheses)
    assert {"gravity", "descriptors", "ransac", "vote"} <= set(clock.t)


def test_tiny_instance_is_skipped_gracefully(room):
    tiny = np.random.default_rng(0).uniform(0, 0.05, (12, 3)) + [3.0, 2.5, 1.0]
    reference = add_node(room.reference, 50, tiny)
    source = add_node(room.source, 150, transform_points(np.linalg.inv(room.T_gt), tiny))
    result = register(reference, source, room.reference_cloud, room.source_cloud, [(50, 150), (6, 106)], CONF)
    assert result.valid and result.winner == (6, 106)
    assert {p for p, _ in result.skipped} == {(50, 150)} and all("12 points" in why for _, why in result.skipped)
    assert all(h.reference_node != 50 for h in result.hypotheses)
    only_tiny = register(reference, source, room.reference_cloud, room.source_cloud, [(50, 150)], CONF)
    assert only_tiny.method == "fallback" and "made a hypothesis" in only_tiny.reason


def test_default_adds_gravity_hypotheses_and_icp(room):
    result = run(room, [(3, 103), (6, 106)])
    kinds = [h.kind for h in result.hypotheses]
    assert kinds.count("fpfh") == 2 and 2 <= kinds.count("gravity") <= 2 * CONF.gravity_candidates
    assert result.valid and result.icp
    assert_accurate(result.transform, room.T_gt, rre_deg=1.0, rte_m=0.03)


@pytest.mark.parametrize("n", [0, 1])
def test_no_or_one_correspondence_skips_the_pair_and_fails_with_a_reason(monkeypatch, room, n):
    def first_points(points, voxel, max_points=None, seed=0):  # a descriptor double: the first n points
        pts = np.asarray(points, np.float64)[:n]
        return pts, np.arange(len(pts), dtype=np.float64)[:, None]

    monkeypatch.setattr(descriptors, "fpfh_features", first_points)
    conf = CONF.model_copy(update={"gravity_hypotheses": False})
    result = run(room, [(6, 106)], conf)
    assert result.skipped == [((6, 106), f"{n} mutual FPFH correspondences (< 3)")]
    assert not result.valid and result.method == "none" and np.array_equal(result.transform, np.eye(4))
    assert result.reason == (
        "none of the 1 matched pairs made a hypothesis (" + result.skipped[0][1] + "); "
        "full-cloud fallback found no consistent alignment (fewer than 3 consistent correspondences)"
    )
