"""Tests of prose.stages.registration.scoring: inlier ratios, the vote, supporting pairs."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from prose.config import RegistrationConfig
from prose.stages.registration.phases import PhaseClock
from prose.stages.registration.scoring import (
    CloudScorer,
    ObjectColourScorer,
    inlier_ratio,
    supporting_pairs,
    voting_scorer,
    voxel_downsample,
)
from prose.transforms import transform_points
from tests.helpers import box_surface
from tests.registration_scenes import CONF, Pair, add_node, make_graph, make_pair


@pytest.fixture(scope="module")
def room() -> Pair:
    return make_pair(0)


def test_inlier_ratio_on_hand_computed_case():
    tree = cKDTree(np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]]))
    source = np.array([[0.0, 0.0, 0.25], [1.0, 0.0, 0.75], [5.0, 5.0, 5.0], [0.5, 0.0, 0.0]])
    # distances to the reference: 0.25, 0.75, far, 0.5 (boundary, inclusive)
    assert inlier_ratio(np.eye(4), source, tree, 0.5) == 0.5
    shift = np.eye(4)
    shift[:3, 3] = [0.0, 0.0, -0.75]  # now 0.5, 0, far, 0.9014
    assert inlier_ratio(shift, source, tree, 0.5) == 0.5
    assert inlier_ratio(shift, source, tree, 0.4) == 0.25
    assert inlier_ratio(np.eye(4), np.zeros((0, 3)), tree, 0.5) == 0.0


def test_voxel_downsample_averages_each_cell():
    pts = np.array([[0.01, 0.01, 0.01], [0.03, 0.03, 0.03], [0.5, 0.5, 0.5]])
    out = voxel_downsample(pts, 0.1)
    np.testing.assert_allclose(sorted(out.tolist()), [[0.02, 0.02, 0.02], [0.5, 0.5, 0.5]])


def test_supporting_pairs_by_overlap_either_way(room):
    # Cut the reference instance to a corner: its centroid moves, but it still lies on the source one.
    pts = room.reference.node_points(3)
    corner = pts[np.linalg.norm(pts - pts.min(axis=0), axis=1) < 0.35]
    reference = add_node(room.reference, 60, corner)
    src_centre = transform_points(room.T_gt, room.source.node_points(103).astype(np.float64)).mean(axis=0)
    assert np.linalg.norm(corner.mean(axis=0) - src_centre) > CONF.support_distance_m  # overlap decides
    pairs = [(3, 103), (60, 103), (2, 104)]
    assert supporting_pairs(room.T_gt, pairs, reference, room.source, CONF) == [(3, 103), (60, 103)]
    assert supporting_pairs(np.eye(4), pairs, reference, room.source, CONF) == []


def test_vote_is_the_geometric_mean_of_the_ratios_it_names(room):
    clock = PhaseClock()
    both = voting_scorer(room.reference, room.source, room.reference_cloud, room.source_cloud, CONF, clock)
    cloud = voting_scorer(
        room.reference, room.source, room.reference_cloud, room.source_cloud, RegistrationConfig(vote_on="cloud"), clock
    )
    objects = voting_scorer(
        room.reference,
        room.source,
        room.reference_cloud,
        room.source_cloud,
        RegistrationConfig(vote_on="objects"),
        clock,
    )
    parts = both.components(room.T_gt)
    assert set(parts) == {"objects", "cloud"} and set(cloud.components(room.T_gt)) == {"cloud"}
    assert parts["cloud"] == cloud(room.T_gt) and parts["objects"] == objects(room.T_gt)
    assert both(room.T_gt) == pytest.approx(np.sqrt(parts["objects"] * parts["cloud"]), rel=1e-12)
    assert 0.9 < both(room.T_gt) and both(np.eye(4)) < 0.2  # the truth explains the room, identity does not
    assert clock.t["vote"] > 0  # voting time is its own phase


def test_object_colour_ratio_counts_only_inliers_of_their_colour():
    """Two boxes of one shape and different colours: swapping them keeps every object point
    an inlier of the geometric objects ratio, and none of the colour-consistent one."""
    red, blue = box_surface((0.0, 0.0, 0.4), (0.6, 0.6, 0.8)), box_surface((2.0, 0.0, 0.4), (0.6, 0.6, 0.8))
    reference, _ = make_graph({1: red, 2: blue}, np.zeros((0, 3)))
    source, _ = make_graph({101: red, 102: blue}, np.zeros((0, 3)))
    for graph in (reference, source):
        graph.colors = np.where((graph.point_node % 100 == 1)[:, None], [200, 30, 30], [30, 30, 200]).astype(np.uint8)
    swap = np.eye(4)  # a half turn about the vertical axis through (1, 0): red onto blue and back
    swap[:3, :3] = np.diag([-1.0, -1.0, 1.0])
    swap[0, 3] = 2.0
    objects = CloudScorer(reference.points, source.points, CONF)
    colour = ObjectColourScorer(reference, source, CONF)
    assert objects(np.eye(4)) == pytest.approx(1.0) and objects(swap) == pytest.approx(1.0)
    assert colour(np.eye(4)) == pytest.approx(1.0)
    assert colour(swap) == 0.0
    grey = CONF.model_copy(update={"colour_tolerance": 1.8})  # every colour matches: the geometric ratio
    assert ObjectColourScorer(reference, source, grey)(swap) == pytest.approx(1.0)
