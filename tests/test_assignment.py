"""prose.assignment.linear_sum_assignment against scipy.optimize.linear_sum_assignment: the same
pairs where the optimum is unique (random real costs), the same least total cost where it is not
(integer costs with ties), rectangular both ways, maximize, forbidden (infinite) entries, errors."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import linear_sum_assignment as scipy_lsa

from prose.assignment import linear_sum_assignment


@pytest.mark.parametrize("shape", [(1, 1), (5, 5), (17, 16), (16, 17), (3, 30), (40, 7), (60, 60)])
@pytest.mark.parametrize("maximize", [False, True])
def test_the_same_pairs_as_scipy_on_random_costs(shape, maximize):
    rng = np.random.default_rng(sum(shape) + maximize)
    for _ in range(5):
        cost = rng.normal(size=shape)
        rows, cols = linear_sum_assignment(cost, maximize=maximize)
        want_rows, want_cols = scipy_lsa(cost, maximize=maximize)
        assert rows.tolist() == want_rows.tolist() and cols.tolist() == want_cols.tolist()


def test_the_least_total_cost_where_costs_tie():
    rng = np.random.default_rng(3)
    for shape in [(6, 6), (8, 5), (5, 8), (12, 12)]:
        for _ in range(20):
            cost = rng.integers(0, 3, size=shape).astype(float)
            rows, cols = linear_sum_assignment(cost)
            want = scipy_lsa(cost)
            assert len(rows) == min(shape) and len(set(cols.tolist())) == len(cols)
            assert cost[rows, cols].sum() == cost[want].sum()


def test_forbidden_entries_are_avoided_and_an_impossible_problem_is_refused():
    cost = np.array([[1.0, np.inf, 3.0], [np.inf, 2.0, np.inf], [4.0, np.inf, np.inf]])
    rows, cols = linear_sum_assignment(cost)
    assert list(zip(rows.tolist(), cols.tolist())) == [(0, 2), (1, 1), (2, 0)]
    scores = np.array([[0.9, -np.inf], [-np.inf, 0.8]])
    assert linear_sum_assignment(scores, maximize=True)[1].tolist() == [0, 1]
    with pytest.raises(ValueError, match="infeasible"):
        linear_sum_assignment(np.array([[1.0, np.inf], [2.0, np.inf], [np.inf, np.inf]]).T)
    with pytest.raises(ValueError, match="infeasible"):  # each row has an entry, but the same column
        linear_sum_assignment(np.array([[1.0, np.inf], [2.0, np.inf]]))
    with pytest.raises(ValueError, match="invalid numeric entries"):
        linear_sum_assignment(np.array([[np.nan, 1.0]]))
    with pytest.raises(ValueError, match="2-d"):
        linear_sum_assignment(np.zeros(3))
    assert [a.tolist() for a in linear_sum_assignment(np.zeros((0, 4)))] == [[], []]
