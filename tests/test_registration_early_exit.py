"""Registration's early exit (RegistrationConfig.early_exit_score / early_exit_support).

Cases from ``prose.eval.bench_registration.build_case`` at a small size: a furnished room, the source
a cropped partial view in its own frame, some pairs wrong (a cyclic swap of the first ones, so
they come first) and some objects moved.
"""

from __future__ import annotations

import numpy as np
import pytest

from prose.config import RegistrationConfig
from prose.eval.bench_registration import build_case
from prose.eval.metrics import pair_error
from prose.stages.registration.register import register

FULL = RegistrationConfig(early_exit_score=None, fpfh_skip_support=None)
#: The early exit alone (no FPFH hypothesis skipped for a pair already aligned).
EXIT_ONLY = RegistrationConfig(fpfh_skip_support=None)


def _run(case, conf: RegistrationConfig):
    return register(case.reference, case.source, case.reference_cloud, case.source_cloud, case.pairs, conf)


def _accurate(result, case) -> None:
    err = pair_error(result.transform, case.T_gt, result.valid, result.scale)
    assert err.valid and err.rre_deg < 0.5 and err.rte_m < 0.02, err


@pytest.fixture(scope="module")
def mostly_right():
    """14 objects, 11 pairs: 2 wrong (first), 1 moved."""
    return build_case(3, n_objects=14, n_points=60_000, n_moved=1, n_wrong=2)


def test_early_exit_skips_the_remaining_pairs_and_keeps_the_answer(mostly_right):
    case = mostly_right
    early, full = _run(case, EXIT_ONLY), _run(case, FULL)
    _accurate(early, case)
    _accurate(full, case)
    assert early.winner == full.winner
    np.testing.assert_allclose(early.transform, full.transform, atol=1e-6)
    assert len(early.hypotheses) < len(full.hypotheses) == 4 * len(case.pairs)  # 1 FPFH + 3 gravity each
    not_needed = [why for _, why in early.skipped if "not needed: early exit" in why]
    assert not_needed and len(not_needed) == len(early.skipped)
    # The wrong pairs come first: they made their hypotheses and did not stop the search.
    wrong = case.pairs[:2]
    assert all(p[0] != p[1] for p in wrong)
    made = {(h.reference_node, h.source_node) for h in early.hypotheses}
    assert set(wrong) <= made
    assert not full.skipped


def test_no_early_exit_without_a_majority_of_aligned_pairs():
    # 11 pairs, 4 wrong and 2 moved: the true pose scores above the bar but aligns only 5 pairs
    # (the partial view shifts some centroids past support_distance_m), not a majority.
    case = build_case(3, n_objects=14, n_points=60_000)
    early, full = _run(case, EXIT_ONLY), _run(case, FULL)
    best = max(full.hypotheses, key=lambda h: h.score)
    assert best.score >= RegistrationConfig().early_exit_score
    assert RegistrationConfig().early_exit_support <= best.n_support <= len(case.pairs) // 2
    assert len(early.hypotheses) == len(full.hypotheses) and not early.skipped
    np.testing.assert_array_equal(early.transform, full.transform)
    _accurate(early, case)


def test_a_pair_the_best_so_far_aligns_with_enough_others_makes_no_fpfh_hypothesis():
    # The case without an early exit: the true pose aligns 5 pairs, as many as fpfh_skip_support.
    case = build_case(3, n_objects=14, n_points=60_000)
    conf = RegistrationConfig()
    skip, full = _run(case, conf), _run(case, EXIT_ONLY)
    _accurate(skip, case)
    assert skip.winner == full.winner
    np.testing.assert_allclose(skip.transform, full.transform, atol=1e-6)
    reasons = [(pair, why) for pair, why in skip.skipped if why.startswith("fpfh hypothesis not needed: the ")]
    assert reasons and len(reasons) == len(skip.skipped)
    assert len(skip.hypotheses) == len(full.hypotheses) - len(reasons)
    # every skipped pair is aligned by the winner, and the reason counts the pairs aligned with it
    aligned = {tuple(p) for p in skip.supporting_pairs}
    assert {tuple(pair) for pair, _ in reasons} <= aligned
    assert all(f"of the {len(case.pairs)} matched pairs" in why for _, why in reasons)
    made_fpfh = {(h.reference_node, h.source_node) for h in skip.hypotheses if h.kind == "fpfh"}
    assert not made_fpfh & {tuple(pair) for pair, _ in reasons}


def test_fewer_aligned_pairs_than_the_bar_make_every_fpfh_hypothesis():
    case = build_case(3, n_objects=14, n_points=60_000)
    high = RegistrationConfig(fpfh_skip_support=len(case.pairs) + 1)
    result = _run(case, high)
    assert not result.skipped and len(result.hypotheses) == 4 * len(case.pairs)
