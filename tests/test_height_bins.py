"""Height bins (method.md §5): quantile edges, expansion by the smaller adjacent width, clipping,
membership, ties, tiny graphs and bins that hold one capture only."""

import numpy as np
import pytest

from prose.stages.correspondence.height_bins import bin_edges, height_bins, single_bin


def members(b):
    return b.reference.tolist(), b.source.tolist()


def test_edges_use_the_smaller_adjacent_width_and_clip():
    # Six pooled heights: (n-1)·k/K = k, so the quantiles are the heights themselves.
    heights = np.array([0.0, 0.1, 0.5, 1.5, 1.6, 2.0])
    q, lo, hi = bin_edges(heights, 5, 0.2)
    np.testing.assert_allclose(q, heights)
    # widths 0.1, 0.4, 1.0, 0.1, 0.4; growth per edge: 0.2·(0.1, min(.1,.4), min(.4,1), min(1,.1), min(.1,.4), 0.4)
    np.testing.assert_allclose(lo, [0.0, 0.08, 0.42, 1.48, 1.58])  # first one clipped from -0.02
    np.testing.assert_allclose(hi, [0.12, 0.58, 1.52, 1.62, 2.0])  # last one clipped from 2.08


def test_membership_is_every_expanded_bin_and_one_sided_bins_are_not_queried():
    ref = np.array([0.0, 0.1, 0.5])
    src = np.array([1.5, 1.6, 2.0, 0.55])
    bins = height_bins(ref, src, 5, 0.2)
    # pooled sorted 0, .1, .5, .55, 1.5, 1.6, 2.0 (n = 7): q_k at positions 6k/5 = 0, 1.2, 2.4, 3.6, 4.8, 6
    np.testing.assert_allclose([b.core[1] for b in bins], [0.18, 0.52, 1.12, 1.58, 2.0])
    # widths .18 .34 .60 .46 .42 -> growth .036 .036 .068 .092 .084 .084
    np.testing.assert_allclose([b.lo for b in bins], [0.0, 0.144, 0.452, 1.028, 1.496])
    np.testing.assert_allclose([b.hi for b in bins], [0.216, 0.588, 1.212, 1.664, 2.0])
    assert [members(b) for b in bins] == [([0, 1], []), ([2], [3]), ([2], [3]), ([], [0, 1]), ([], [0, 1, 2])]
    # bin 0 and bins 3-4 hold one capture only; bin 2 repeats bin 1 (ref 0.5 and src 0.55 are in both)
    assert [b.queried for b in bins] == [False, True, False, False, False]
    assert bins[2].duplicate_of == 1


def test_tied_heights_make_duplicate_bins_queried_once():
    bins = height_bins([1.0, 1.0], [1.0], 5, 0.2)
    assert [(b.lo, b.hi) for b in bins] == [(1.0, 1.0)] * 5
    assert [b.queried for b in bins] == [True, False, False, False, False]
    assert [b.duplicate_of for b in bins] == [None, 0, 0, 0, 0]
    assert all(members(b) == ([0, 1], [0]) for b in bins)


def test_fewer_nodes_than_bins():
    bins = height_bins([0.0], [1.0], 5, 0.2)
    np.testing.assert_allclose([b.core[1] for b in bins], [0.2, 0.4, 0.6, 0.8, 1.0])
    assert members(bins[0]) == ([0], []) and members(bins[4]) == ([], [0])
    assert all(members(b) == ([], []) for b in bins[1:4])
    assert not any(b.queried for b in bins)  # one node per side, 1 m apart: nothing to ask
    # Three nodes within 2 cm: q = 0.5, 0.504, ..., 0.52, growth 0.0008 per edge, so each node
    # still lands in its own bins (the cross-bin pass is what asks about them).
    close = height_bins([0.5, 0.52], [0.51], 5, 0.2)
    assert [members(b) for b in close] == [([0], []), ([], []), ([], [0]), ([], []), ([1], [])]


def test_alpha_zero_keeps_core_intervals_and_empty_input():
    bins = height_bins([0.0, 1.0, 2.0], [3.0, 4.0, 5.0], 5, 0.0)
    assert all(b.lo == b.core[0] and b.hi == b.core[1] for b in bins)
    assert height_bins([], [], 5, 0.2) == []
    with pytest.raises(ValueError, match="at least 1"):
        bin_edges(np.array([1.0]), 0, 0.2)


def test_single_bin_holds_everything():
    (b,) = single_bin([0.3, 2.0], [1.0])
    assert members(b) == ([0, 1], [0]) and (b.lo, b.hi) == (0.3, 2.0) and b.queried
    assert b.to_json([7, 9], [4])["reference"] == [7, 9]
