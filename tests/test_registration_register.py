"""Tests of prose.stages.registration.register: synthetic round trips (kornia style) through the
whole stage, and the result's artifact."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial import cKDTree

from prose.config import RegistrationConfig
from prose.stages.registration.register import register
from prose.stages.registration.result import ARTIFACT, Registration
from prose.stages.registration.scoring import inlier_ratio, voxel_downsample
from tests.registration_scenes import (
    CLOUD_VOXEL,
    CONF,
    Pair,
    Placed,
    assert_accurate,
    correct_pairs,
    make_pair,
    round_table,
    run,
    sample_box,
    with_extra_pair,
)


@pytest.fixture(scope="module")
def room() -> Pair:
    return make_pair(0)


def test_correct_pairs_register_accurately_icp_or_refit(room):
    result = run(room, correct_pairs(range(1, 7)))
    assert result.valid and result.method == "pairs" and result.reason is None
    assert result.scale == 1.0 and result.winner in correct_pairs(range(1, 7))
    assert_accurate(result.transform, room.T_gt, rre_deg=0.5, rte_m=0.02)
    assert len(result.supporting_pairs) >= 5
    assert result.icp and not result.refined  # ICP supersedes the correspondence refit
    # Without ICP the refit runs, and never lowers the score.
    no_icp = RegistrationConfig(icp=False)
    refined = run(room, correct_pairs(range(1, 7)), no_icp)
    unrefined = run(room, correct_pairs(range(1, 7)), no_icp.model_copy(update={"refine": False}))
    assert refined.refined and not unrefined.refined
    assert refined.score >= unrefined.score
    assert_accurate(refined.transform, room.T_gt, rre_deg=0.5, rte_m=0.02)


@pytest.mark.parametrize("seed", [0, 1])
def test_one_correct_pair_is_valid_and_accurate(seed):
    pair = make_pair(seed)
    result = run(pair, [(6, 106)])  # the chair: asymmetric, so one instance fixes the pose
    assert result.valid and result.method == "pairs" and result.winner == (6, 106)
    assert_accurate(result.transform, pair.T_gt)


def test_wrong_pair_loses_to_correct_pairs(room):
    wrong = (2, 104)  # the table matched to the L-shaped unit
    result = run(room, [wrong, (3, 103), (6, 106)])
    assert result.valid and result.winner in [(3, 103), (6, 106)]
    scores: dict = {}
    for h in result.hypotheses:  # a pair may make several hypotheses (FPFH, gravity): its best counts
        key = (h.reference_node, h.source_node)
        scores[key] = max(scores.get(key, 0.0), h.score)
    assert scores[wrong] < CONF.min_score < scores[result.winner]
    assert wrong not in result.supporting_pairs
    assert_accurate(result.transform, room.T_gt)


def test_moved_object_pair_does_not_win_against_static_structure():
    moved_to = Placed("l_shape", 2.0, 3.8, 2.6)  # index 3 = node 4: moved and turned
    pair = make_pair(0, moved={3: moved_to})
    result = run(pair, [(4, 104), (3, 103)])
    moved = next(h for h in result.hypotheses if h.reference_node == 4)
    # The moved pair's own alignment is good locally (it overlays the two instances) ...
    local = inlier_ratio(moved.transform, pair.source.node_points(104), cKDTree(pair.reference.node_points(4)), 0.05)
    assert local > 0.5
    # ... but it explains little of the room, so the static chair wins.
    assert result.winner == (3, 103) and moved.score < result.score
    assert (4, 104) not in result.supporting_pairs
    assert_accurate(result.transform, pair.T_gt)


def test_register_is_deterministic(room):
    first = run(room, [(3, 103), (6, 106)])
    second = run(room, [(3, 103), (6, 106)])
    assert first.transform.tobytes() == second.transform.tobytes()
    assert [h.score for h in first.hypotheses] == [h.score for h in second.hypotheses]


def test_to_json_is_json_safe_and_reports_hypothesis_scores(room):
    result = run(room, [(2, 104), (3, 103), (6, 106)])
    doc = json.loads(json.dumps(result.to_json(), allow_nan=False))
    assert doc["method"] == "pairs" and doc["valid"] is True and doc["winner"] == list(result.winner)
    np.testing.assert_allclose(doc["transform"], result.transform)
    assert [h["score"] for h in doc["hypotheses"]] == [h.score for h in result.hypotheses]
    assert {(h["reference_node"], h["source_node"]) for h in doc["hypotheses"]} == {(2, 104), (3, 103), (6, 106)}
    assert doc["supporting_pairs"] == [list(p) for p in result.supporting_pairs]


def test_registration_saves_and_loads_itself(room, tmp_path):
    result = run(room, [(2, 104), (3, 103), (6, 106)])
    result.save(tmp_path)
    assert (tmp_path / ARTIFACT).is_file() and ARTIFACT == "registration.json"
    loaded = Registration.load(tmp_path)
    assert loaded.to_json() == json.loads(json.dumps(result.to_json()))
    assert loaded.transform.dtype == np.float64 and np.array_equal(loaded.transform, result.transform)
    assert loaded.winner == result.winner and loaded.supporting_pairs == result.supporting_pairs
    assert [h.kind for h in loaded.hypotheses] == [h.kind for h in result.hypotheses]
    assert all(np.array_equal(a.transform, b.transform) for a, b in zip(loaded.hypotheses, result.hypotheses))
    assert Registration.from_json(loaded.to_json()).to_json() == loaded.to_json()


def test_method_exact_configuration_round_trip(room):
    """method.md §6 as published: FPFH hypotheses only, whole-cloud vote, no ICP."""
    method = RegistrationConfig(gravity_hypotheses=False, icp=False, vote_on="cloud", min_score=0.08)
    result = register(
        room.reference, room.source, room.reference_cloud, room.source_cloud, [(3, 103), (6, 106)], method
    )
    assert result.valid and result.method == "pairs" and not result.icp
    assert {h.kind for h in result.hypotheses} == {"fpfh"}
    assert_accurate(result.transform, room.T_gt)


def test_symmetric_round_table_never_gives_a_wrong_valid_answer(room):
    rng = np.random.default_rng(11)
    centre = np.array([1.5, 3.6, 0.0])
    pair = with_extra_pair(room, round_table(rng, centre), round_table(rng, centre))
    alone = run(pair, [(70, 170)])
    # The table fits at every yaw; only the room can fix it. Valid means right.
    if alone.valid:
        assert_accurate(alone.transform, pair.T_gt)
    else:
        assert alone.reason
    with_chair = run(pair, [(70, 170), (6, 106)])
    assert with_chair.valid
    assert_accurate(with_chair.transform, pair.T_gt)


def test_planar_instance_pairs_do_not_mislead(room):
    rng = np.random.default_rng(12)

    def panel():  # a flat 1.2 x 0.8 m board leaning in front of the wall x = 0: planar only
        u, v = rng.uniform(0, 1.2, 4000), rng.uniform(0.2, 1.0, 4000)
        return voxel_downsample(np.c_[np.full(4000, 0.08), u + 1.0, v] + rng.normal(0, 0.002, (4000, 3)), CLOUD_VOXEL)

    pair = with_extra_pair(room, panel(), panel())
    result = run(pair, [(70, 170), (3, 103)])
    assert result.valid
    assert_accurate(result.transform, pair.T_gt)
    alone = run(pair, [(70, 170)])  # a plane leaves 3 of 6 DOF free: right or refused, never wrong
    if alone.valid:
        assert_accurate(alone.transform, pair.T_gt)


def test_small_instances_under_50_points_do_not_break_registration(room):
    rng = np.random.default_rng(13)
    lamp = voxel_downsample(sample_box(rng, (2.4, 0.6, 0.0), (2.52, 0.72, 0.3), 250), CLOUD_VOXEL)
    assert CONF.min_instance_points <= len(lamp) < 50
    pair = with_extra_pair(
        room, lamp, voxel_downsample(sample_box(rng, (2.4, 0.6, 0.0), (2.52, 0.72, 0.3), 250), CLOUD_VOXEL)
    )
    result = run(pair, [(70, 170), (6, 106)])
    assert result.valid and result.winner == (6, 106)
    assert_accurate(result.transform, pair.T_gt)
