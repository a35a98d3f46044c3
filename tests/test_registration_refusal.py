"""Tests of prose.stages.registration.refusal and .fallback: which hypothesis wins, when the result
is refused (ambiguous, nothing usable) or falls back to the whole clouds, and with what reason."""

from __future__ import annotations

import numpy as np
import pytest

from prose.config import RegistrationConfig
from prose.stages.registration.refusal import ambiguity, appearance_decides, colours_prefer, select_winner
from prose.stages.registration.register import register
from prose.stages.registration.result import Hypothesis
from prose.stages.scene_graph import SceneGraph
from prose.transforms import axis_rotation
from tests.registration_scenes import CONF, Pair, assert_accurate, make_graph, make_pair, run


@pytest.fixture(scope="module")
def room() -> Pair:
    return make_pair(0)


def test_select_winner_prefers_score_then_support():
    def hyp(score, support, inliers=10):
        return Hypothesis(1, 2, 20, inliers, score, np.eye(4), n_support=support)

    assert select_winner([hyp(0.5, 1), hyp(0.6, 1)], CONF) == 1
    assert select_winner([hyp(0.5, 1), hyp(0.5, 3), hyp(0.5, 3)], CONF) == 1  # tie -> support, then order
    assert select_winner([hyp(0.9, 5, inliers=2), hyp(0.05, 5)], CONF) is None  # too few inliers / too low


def test_ambiguity_refuses_a_close_rival_that_is_a_different_answer():
    def hyp(score, degrees=0.0, shift=0.0):
        T = np.eye(4)
        T[:3, :3] = axis_rotation(np.array([0.0, 0.0, 1.0]), np.radians(degrees))
        T[0, 3] = shift
        return Hypothesis(1, 2, 20, 10, score, T)

    winner, centre = hyp(0.5), np.zeros(3)
    turned = ambiguity(winner, [winner, hyp(0.48, degrees=90.0)], centre, CONF)  # 0.5 < 1.1 x 0.48
    assert turned.startswith("ambiguous: the best hypothesis (score 0.500, pair 1-2) is within 1.1x")
    assert ambiguity(winner, [winner, hyp(0.48, shift=1.5)], centre, CONF) is not None  # 1.5 m away: a rival too
    assert ambiguity(winner, [winner, hyp(0.48, degrees=5.0, shift=0.5)], centre, CONF) is None  # the same answer
    assert ambiguity(winner, [winner, hyp(0.45, degrees=90.0)], centre, CONF) is None  # beaten by 1.11x
    off = CONF.model_copy(update={"min_margin": None})
    assert ambiguity(winner, [winner, hyp(0.5, degrees=90.0)], centre, off) is None  # no margin refusal


def test_ambiguity_refuses_a_winner_the_objects_disagree_with():
    """A box room fits itself turned by 180°: a turned winner carried by the cloud ratio is refused
    when a usable different answer fits the objects better by the margin (noise-x4/1002, 30 %
    overlap/1000 of the graded suite)."""

    def hyp(score, objects, cloud, degrees=0.0, inliers=10):
        T = np.eye(4)
        T[:3, :3] = axis_rotation(np.array([0.0, 0.0, 1.0]), np.radians(degrees))
        return Hypothesis(1, 2, 20, inliers, score, T, scores={"objects": objects, "cloud": cloud})

    winner, centre = hyp(0.697, 0.568, 0.856, degrees=180.0), np.zeros(3)
    why = ambiguity(winner, [winner, hyp(0.561, 0.631, 0.499)], centre, CONF)
    assert why is not None and "fits the objects less well (objects ratio 0.568)" in why
    assert "objects ratio 0.631" in why and why.endswith("the room's shape and its furniture disagree")
    # Within the margin (0.620 < 1.1 x 0.568), the same answer, or an unusable rival: no refusal.
    assert ambiguity(winner, [winner, hyp(0.561, 0.620, 0.499)], centre, CONF) is None
    assert ambiguity(winner, [winner, hyp(0.561, 0.9, 0.3, degrees=185.0)], centre, CONF) is None
    assert ambiguity(winner, [winner, hyp(0.561, 0.9, 0.3, inliers=2)], centre, CONF) is None
    off = CONF.model_copy(update={"min_margin": None})
    assert ambiguity(winner, [winner, hyp(0.561, 0.9, 0.3)], centre, off) is None


def test_wrong_pairs_and_featureless_clouds_are_invalid_with_a_reason():
    rng = np.random.default_rng(7)

    def blobs(offset):  # shapeless random blobs in sparse random clutter
        return {offset + i: rng.uniform(-0.15, 0.15, (300, 3)) + rng.uniform(0, 5, 3) for i in range(1, 4)}

    reference, reference_cloud = make_graph(blobs(0), rng.uniform(0, 5, (3000, 3)))
    source, source_cloud = make_graph(blobs(100), rng.uniform(0, 5, (3000, 3)))
    pairs = [(1, 102), (2, 103), (3, 101)]
    # Default: blobs align with blobs at many poses, all scoring alike -> refused as ambiguous.
    result = register(reference, source, reference_cloud, source_cloud, pairs, CONF)
    assert not result.valid and result.method == "none" and result.winner is None
    np.testing.assert_array_equal(result.transform, np.eye(4))
    assert result.reason.startswith("ambiguous: the best hypothesis") and "does not tell them apart" in result.reason
    assert result.supporting_pairs == []
    # method.md setting: FPFH finds nothing usable, and neither does the full-cloud fallback.
    method = RegistrationConfig(gravity_hypotheses=False, icp=False, vote_on="cloud", min_score=0.08)
    result = register(reference, source, reference_cloud, source_cloud, pairs, method)
    assert not result.valid and result.method == "none"
    assert "full-cloud fallback found no consistent alignment" in result.reason
    assert "best score" in result.reason and result.score < method.min_score


def test_no_pairs_runs_the_full_cloud_fallback(room):
    result = run(room, [])
    assert result.method == "fallback" and result.valid
    assert "no matched pairs" in result.reason and "fallback" in result.reason
    assert result.winner is None and result.hypotheses[-1].reference_node is None
    assert_accurate(result.transform, room.T_gt)


def test_all_pairs_wrong_the_fallback_competes_and_wins(room):
    result = run(room, [(2, 104), (4, 102)])  # every matched pair is wrong
    assert result.valid and result.method == "fallback"
    assert "used the full-cloud fallback" in result.reason
    assert_accurate(result.transform, room.T_gt)


def test_degenerate_input_never_raises(room):
    empty = run(
        Pair(room.reference, room.source, room.reference_cloud, np.zeros((0, 3), np.float32), room.T_gt), [(6, 106)]
    )
    assert not empty.valid and "source_cloud is empty" in empty.reason
    no_points = SceneGraph(room.source.nodes, [], room.source.up, 0.0)  # nodes listed, no fused points
    result = register(room.reference, no_points, room.reference_cloud, room.source_cloud, [(6, 106)], CONF)
    assert result.method in ("fallback", "none") and "0 points" in result.skipped[0][1]


def test_malformed_input_raises_value_error(room):
    bad = room.source_cloud.copy()
    bad[3, 1] = np.nan
    with pytest.raises(ValueError, match="source_cloud: contains NaN"):
        run(Pair(room.reference, room.source, room.reference_cloud, bad, room.T_gt), [])
    with pytest.raises(ValueError, match=r"reference_cloud: expected an \(N, 3\)"):
        run(Pair(room.reference, room.source, room.reference_cloud[:, :2], room.source_cloud, room.T_gt), [])
    with pytest.raises(ValueError, match="not in the source scene graph"):
        run(room, [(6, 6)])


@pytest.mark.slow
def test_the_fallback_alone_registers_a_rendered_room_with_more_points_than_its_cap(tmp_path):
    """The default suite's seed 1007 (3 s of rendering): at 5 cm its clouds have 46 000 and 37 000
    points, over ``fallback_max_points`` (20 000). The fallback grows its voxel until both fit and
    describes every point; a random subset of 20 000 keypoints (the former rule) kept each
    point's counterpart in the other cloud half the time, and the whole-cloud answer was 26° off."""
    from prose.config import PipelineConfig
    from prose.eval.synth import SynthConfig, render_pair
    from prose.io.capture import load_capture
    from prose.runner import parse_capture
    from prose.stages.registration.descriptors import descriptor_voxel

    gt = render_pair(tmp_path, 1007, SynthConfig())
    conf = PipelineConfig()
    parsed = [parse_capture(conf, load_capture(tmp_path / r), r) for r in ("reference", "source")]
    clouds = [p.geometry.down_points for p in parsed]
    assert descriptor_voxel(clouds, CONF.fallback_voxel_m, CONF.fallback_max_points) > CONF.fallback_voxel_m
    result = register(parsed[0].graph, parsed[1].graph, *clouds, [], conf.registration)
    assert result.method == "fallback" and result.valid, result.reason
    assert_accurate(result.transform, np.asarray(gt["T_ref_src"]))


def test_appearance_decides_the_disagreement_of_the_room_and_its_furniture():
    """noise-x4/1002 and overlap-30/1000 of the graded suite: the 180°-turned winner is carried by
    the room's shape, a different answer fits the objects better, and the objects' colours tell
    which: the turned answer's object inliers are accidental (other furniture, walls), so its
    colour-consistent ratio is far lower. The objects' favourite is returned instead of refusing
    only when its colour ratio beats every different answer's by the margin."""

    def hyp(score, objects, cloud, degrees=0.0, shift=0.0):
        T = np.eye(4)
        T[:3, :3] = axis_rotation(np.array([0.0, 0.0, 1.0]), np.radians(degrees))
        T[0, 3] = shift
        return Hypothesis(1, 2, 20, 10, score, T, scores={"objects": objects, "cloud": cloud})

    def colours(table):  # colour ratio by the hypothesis' turn (degrees)
        def ratio(T):
            return table[round(float(np.degrees(np.arctan2(T[1, 0], T[0, 0])))) % 360]

        return ratio

    centre = np.zeros(3)
    turned, favourite = hyp(0.697, 0.568, 0.856, degrees=180.0), hyp(0.561, 0.631, 0.499)
    hypotheses = [turned, favourite, hyp(0.508, 0.485, 0.532, degrees=179.0)]
    assert ambiguity(turned, hypotheses, centre, CONF) is not None  # refused without the appearance
    decided = appearance_decides(turned, hypotheses, centre, colours({0: 0.646, 180: 0.282, 179: 0.503}), CONF)
    assert decided is favourite and decided.scores["objects_colour"] == 0.646
    # The colours do not tell (0.646 < 1.1 x 0.6): refused.
    assert appearance_decides(turned, hypotheses, centre, colours({0: 0.646, 180: 0.282, 179: 0.6}), CONF) is None
    # No colour-consistent inlier at all: nothing to decide on.
    assert appearance_decides(turned, hypotheses, centre, colours({0: 0.0, 180: 0.0, 179: 0.0}), CONF) is None
    # A winner within the score margin of a rival stays refused, whatever the colours.
    close = [turned, favourite, hyp(0.66, 0.3, 0.9, degrees=90.0)]
    assert appearance_decides(turned, close, centre, colours({0: 0.9, 180: 0.1, 90: 0.1}), CONF) is None
    # No disagreement to settle (the favourite's objects ratio within the margin), or the rule off.
    agree = [turned, hyp(0.561, 0.6, 0.499)]
    assert appearance_decides(turned, agree, centre, colours({0: 0.9, 180: 0.1}), CONF) is None
    off = CONF.model_copy(update={"appearance_decides": False})
    assert appearance_decides(turned, hypotheses, centre, colours({0: 0.646, 180: 0.282, 179: 0.503}), off) is None


def test_the_colours_overrule_a_winner_that_lays_the_furniture_onto_other_colours():
    """overlap-30/1008 of the graded suite: a wrong pair slides the partial source 2.3 m along
    the room and out-votes the truth (0.356 against 0.316), while the truth lays half again as
    many source object points onto reference points of their colour (0.380 against 0.237). The
    colours' favourite is returned when it beats every other different answer by the margin,
    else the result is refused; a winner the colours do not beat by the margin stays."""

    def hyp(score, shift=0.0, degrees=0.0, inliers=10, pair=(1, 2)):
        T = np.eye(4)
        T[:3, :3] = axis_rotation(np.array([0.0, 0.0, 1.0]), np.radians(degrees))
        T[0, 3] = shift
        return Hypothesis(*pair, 20, inliers, score, T)

    def colours(table):  # colour ratio by the hypothesis' shift (metres)
        return lambda T: table[round(float(T[0, 3]), 1)]

    centre = np.zeros(3)
    slid, truth = hyp(0.356, shift=2.3), hyp(0.316, pair=(3, 1))
    hypotheses = [slid, truth, hyp(0.2, shift=-3.0)]
    preferred, refused = colours_prefer(slid, hypotheses, centre, colours({2.3: 0.237, 0.0: 0.380, -3.0: 0.1}), CONF)
    assert preferred is truth and refused is None and truth.scores["objects_colour"] == 0.380
    # Another different answer nearly as colourful (0.380 < 1.1 x 0.36): refused, with why.
    preferred, refused = colours_prefer(slid, hypotheses, centre, colours({2.3: 0.237, 0.0: 0.380, -3.0: 0.36}), CONF)
    assert preferred is None and refused is not None and "the furniture's colours disagree with the vote" in refused
    # The colours agree with the winner, or beat it by less than the margin: it stays.
    assert colours_prefer(slid, hypotheses, centre, colours({2.3: 0.4, 0.0: 0.38, -3.0: 0.1}), CONF) == (None, None)
    assert colours_prefer(slid, hypotheses, centre, colours({2.3: 0.36, 0.0: 0.38, -3.0: 0.1}), CONF) == (None, None)
    # The same answer (0.5 m away), an unusable rival, or the rule off: no say either.
    near = [slid, hyp(0.3, shift=2.8), hyp(0.3, inliers=2)]
    assert colours_prefer(slid, near, centre, colours({2.3: 0.1, 2.8: 0.9, 0.0: 0.9}), CONF) == (None, None)
    off = CONF.model_copy(update={"colour_check": False})
    table = colours({2.3: 0.237, 0.0: 0.380, -3.0: 0.1})
    assert colours_prefer(slid, hypotheses, centre, table, off) == (None, None)
    # A full-cloud fallback (no pair) is never returned by the colours, only refused.
    fallback = Hypothesis(None, None, 20, 10, 0.4, np.eye(4))
    preferred, refused = colours_prefer(slid, [slid, fallback], centre, colours({2.3: 0.1, 0.0: 0.5}), CONF)
    assert preferred is None and refused is not None
