"""Tests of prose.stages.registration.ransac: Kabsch / Umeyama, seeded RANSAC, mutual nearest
neighbours; and that registration is bit-identical for any thread count."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest

import prose.stages.registration.ransac as ransac
from prose.stages.registration.ransac import (
    kabsch,
    kabsch_batch,
    mutual_nearest,
    ransac_iterations_needed,
    ransac_rigid,
)
from prose.transforms import similarity_scale, transform_points
from tests.registration_scenes import assert_accurate, random_rigid, ransac_problem

# --------------------------------------------------------------------------- kabsch


def test_kabsch_recovers_exact_transform():
    rng = np.random.default_rng(1)
    T = random_rigid(rng)
    src = rng.normal(size=(50, 3))
    est = kabsch(src, transform_points(T, src))
    np.testing.assert_allclose(est, T, atol=1e-10)


def test_kabsch_planar_points_give_the_rotation_not_its_reflection():
    # Coplanar points fit a rotation and its mirror through the plane equally well; only the
    # det(+1) correction makes the answer the rotation.
    rng = np.random.default_rng(2)
    T = random_rigid(rng)
    src = np.c_[rng.uniform(-1, 1, (30, 2)), np.zeros(30)]
    est = kabsch(src, transform_points(T, src))
    assert np.linalg.det(est[:3, :3]) == pytest.approx(1.0)
    np.testing.assert_allclose(est, T, atol=1e-9)


def test_kabsch_never_returns_a_reflection():
    rng = np.random.default_rng(3)
    src = rng.normal(size=(40, 3))
    mirrored = src * [1.0, 1.0, -1.0]  # the best orthogonal fit is a reflection
    u, _, vt = np.linalg.svd((src - src.mean(0)).T @ (mirrored - mirrored.mean(0)))
    assert np.linalg.det(vt.T @ u.T) < 0  # the unconstrained SVD answer is improper here
    R = kabsch(src, mirrored)[:3, :3]
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)


def test_kabsch_weights_ignore_zero_weight_points():
    rng = np.random.default_rng(4)
    T = random_rigid(rng)
    src = rng.normal(size=(20, 3))
    dst = transform_points(T, src)
    dst[:5] += rng.normal(0, 1.0, (5, 3))  # corrupted, weight 0
    weights = np.r_[np.zeros(5), np.ones(15)]
    np.testing.assert_allclose(kabsch(src, dst, weights), T, atol=1e-10)
    assert not np.allclose(kabsch(src, dst), T, atol=1e-3)


def test_kabsch_batch_matches_single_fits():
    rng = np.random.default_rng(5)
    src = rng.normal(size=(7, 3, 3))
    dst = rng.normal(size=(7, 3, 3))
    batch = kabsch_batch(src, dst)
    assert batch.shape == (7, 4, 4)
    for n in range(7):
        np.testing.assert_allclose(batch[n], kabsch(src[n], dst[n]), atol=1e-12)


def test_kabsch_rejects_malformed_input():
    with pytest.raises(ValueError, match="same shape"):
        kabsch(np.zeros((4, 3)), np.zeros((5, 3)))
    with pytest.raises(ValueError, match="NaN"):
        kabsch(np.full((4, 3), np.nan), np.zeros((4, 3)))


def test_umeyama_recovers_a_similarity_and_respects_weights():
    rng = np.random.default_rng(8)
    T = random_rigid(rng)
    S = T.copy()
    S[:3, :3] *= 2.5
    src = rng.normal(size=(40, 3))
    dst = transform_points(S, src)
    np.testing.assert_allclose(kabsch(src, dst, with_scale=True), S, atol=1e-10)
    assert similarity_scale(kabsch(src, dst, with_scale=True)) == pytest.approx(2.5, abs=1e-12)
    assert similarity_scale(kabsch(src, dst)) == pytest.approx(1.0, abs=1e-12)  # rigid unless asked
    dst[:6] += rng.normal(0, 1.0, (6, 3))  # corrupted, weight 0
    weights = np.r_[np.zeros(6), np.full(34, 0.7)]
    np.testing.assert_allclose(kabsch(src, dst, weights, with_scale=True), S, atol=1e-10)


# --------------------------------------------------------------------------- ransac


def test_ransac_recovers_transform_with_60_percent_outliers():
    src, dst, T, truth = ransac_problem()
    est, mask = ransac_rigid(src, dst, iterations=2000, threshold=0.03, seed=42)
    assert_accurate(est, T, rre_deg=0.15, rte_m=0.004)  # needs the least-squares refit on the inliers
    assert mask[truth].mean() > 0.95  # the true inliers are found ...
    assert mask[~truth].sum() <= 2  # ... and (almost) nothing else


def test_ransac_is_deterministic_and_independent_of_chunking(monkeypatch):
    # Pure outliers and few iterations: the answer is whatever the samples make of noise, so it
    # changes with the samples drawn -- and must not change for a fixed seed.
    src, dst, _, _ = ransac_problem(seed=1, n_inliers=0, n_outliers=300)
    first = ransac_rigid(src, dst, 200, 0.2, seed=42)
    second = ransac_rigid(src, dst, 200, 0.2, seed=42)
    assert first[0].tobytes() == second[0].tobytes()
    np.testing.assert_array_equal(first[1], second[1])
    assert ransac_rigid(src, dst, 200, 0.2, seed=43)[0].tobytes() != first[0].tobytes()
    monkeypatch.setattr(ransac, "RANSAC_CHUNK_ELEMENTS", 1000)  # tiny chunks, same answer
    assert ransac_rigid(src, dst, 200, 0.2, seed=42)[0].tobytes() == first[0].tobytes()


#: Run in a subprocess (argv[1]: the repository root): a RANSAC fit, a scaled Umeyama fit and a
#: whole registration, as hex.
_THREADS_SCRIPT = """
import sys
sys.path.insert(0, sys.argv[1])
import numpy as np
from tests.registration_scenes import ransac_problem, make_pair, correct_pairs, CONF
from prose.stages.registration.ransac import ransac_rigid, kabsch
from prose.stages.registration.register import register
s, d, _, _ = ransac_problem(seed=2)
w = np.random.default_rng(0).uniform(0.5, 2.0, len(s))
pair = make_pair(0)
reg = register(pair.reference, pair.source, pair.reference_cloud, pair.source_cloud, correct_pairs([3, 6]), CONF)
print(ransac_rigid(s, d, 3000, 0.03, seed=42, confidence=0.999)[0].tobytes().hex())
print(kabsch(s, 1.7 * d, w, with_scale=True).tobytes().hex())
print(reg.transform.tobytes().hex(), repr([h.score for h in reg.hypotheses]))
"""


def test_registration_is_bit_identical_for_1_and_2_threads():
    tests_dir = os.path.dirname(os.path.abspath(__file__))
    outputs = []
    for threads in ("1", "2"):
        env = dict(os.environ, OMP_NUM_THREADS=threads, OPENBLAS_NUM_THREADS=threads, MKL_NUM_THREADS=threads)
        env["PYTHONPATH"] = os.pathsep.join([os.path.dirname(tests_dir), env.get("PYTHONPATH", "")])
        out = subprocess.run(
            [sys.executable, "-c", _THREADS_SCRIPT, os.path.dirname(tests_dir)],
            env=env,
            capture_output=True,
            text=True,
            timeout=300,
        )
        assert out.returncode == 0, out.stderr
        outputs.append(out.stdout.splitlines())
    assert len(outputs[0]) == 3 and outputs[0] == outputs[1]


def test_ransac_early_exit_keeps_the_answer_and_saves_iterations():
    # 40 % inliers: the adaptive bound at 99.9 % is ~105 samples; the cap is 10 000.
    for seed in range(4):
        src, dst, T, truth = ransac_problem(seed=seed)
        full_info, early_info = {}, {}
        T_full, m_full = ransac_rigid(src, dst, 10_000, 0.03, seed=42, confidence=1.0, info=full_info)
        T_early, m_early = ransac_rigid(src, dst, 10_000, 0.03, seed=42, confidence=0.999, info=early_info)
        assert full_info["iterations"] == 10_000
        assert early_info["iterations"] <= 1000  # stopped after the first blocks
        assert_accurate(T_early, T, rre_deg=0.15, rte_m=0.004)
        assert m_early.sum() >= m_full.sum() - 1  # the refit on the inliers lands on the same consensus
        assert mask_agreement(m_early, truth) > 0.95


def mask_agreement(mask: np.ndarray, truth: np.ndarray) -> float:
    return float((mask == truth).mean())


def test_ransac_iterations_needed_matches_the_formula():
    # log(1 - 0.99) / log(1 - 0.5^3) = -4.60517 / -0.133531 = 34.4875
    assert ransac_iterations_needed(0.5, 0.99) == pytest.approx(34.4875, abs=1e-3)
    assert ransac_iterations_needed(0.1, 0.999) == pytest.approx(np.log(0.001) / np.log(1 - 0.001))
    assert ransac_iterations_needed(0.3, 1.0) == float("inf")
    assert ransac_iterations_needed(0.0, 0.99) == float("inf")
    assert ransac_iterations_needed(1.0, 0.99) == 1.0


def test_ransac_low_inlier_ratio_runs_to_the_cap():
    # 3 % inliers: the bound (~2.6e5 samples at 99.9 %) exceeds the cap, so all 10 000 run.
    src, dst, _, _ = ransac_problem(seed=5, n_inliers=6, n_outliers=194)
    info = {}
    ransac_rigid(src, dst, 10_000, 0.03, seed=42, confidence=0.999, info=info)
    assert info["iterations"] == 10_000


def test_one_and_no_correspondences_give_identity():
    T, mask = ransac_rigid(np.zeros((1, 3)), np.ones((1, 3)), 100, 0.03, seed=0)
    np.testing.assert_array_equal(T, np.eye(4))
    assert mask.shape == (1,) and not mask.any()
    T, mask = ransac_rigid(np.zeros((0, 3)), np.zeros((0, 3)), 100, 0.03, seed=0)
    np.testing.assert_array_equal(T, np.eye(4))
    assert mask.shape == (0,)


def test_ransac_degenerate_input_gives_identity_without_raising():
    T, mask = ransac_rigid(np.zeros((2, 3)), np.ones((2, 3)), 100, 0.03, seed=0)
    np.testing.assert_array_equal(T, np.eye(4))
    assert mask.shape == (2,) and not mask.any()
    line = np.c_[np.linspace(0, 1, 20), np.zeros((20, 2))]  # collinear: rotation about the line is free
    T, mask = ransac_rigid(line, line + 0.5, 500, 0.03, seed=0)
    np.testing.assert_array_equal(T, np.eye(4))
    assert not mask.any()


# --------------------------------------------------------------------------- mutual nearest neighbours


def test_mutual_nearest_on_hand_made_features():
    a = np.array([[0.0, 0.0], [1.0, 0.0], [10.0, 0.0], [1.1, 0.0]])
    b = np.array([[0.1, 0.0], [9.0, 0.0], [1.2, 0.0], [5.0, 0.0]])
    # a0<->b0, a2<->b1, a3<->b2 are mutual. a1's nearest is b2, whose nearest is a3; b3's
    # nearest is a3 (3.9) whose nearest is b2: both dropped.
    np.testing.assert_array_equal(mutual_nearest(a, b), [[0, 0], [2, 1], [3, 2]])
    assert mutual_nearest(a, np.zeros((0, 2))).shape == (0, 2)
    with pytest.raises(ValueError):
        mutual_nearest(a, np.zeros((3, 5)))


def test_mutual_nearest_keeps_only_two_way_nearest_in_one_dimension():
    a = np.array([[0.0], [1.0], [5.0]])
    b = np.array([[0.1], [0.9], [1.05]])
    # a1's nearest is b2 (0.05) and b2's nearest is a1: kept; b1's nearest is a1, not mutual;
    # a2's nearest is b2, whose nearest is a1: dropped.
    np.testing.assert_array_equal(mutual_nearest(a, b), [[0, 0], [1, 2]])


@pytest.mark.parametrize(
    ("na", "nb", "exhaustive_max"), [(1, 1, 1), (300, 2500, 10**7), (2500, 40, 10**7), (300, 700, 100)]
)
def test_mutual_nearest_is_the_exhaustive_answer(na, nb, exhaustive_max, monkeypatch):
    """The pairs are those whose nearest neighbours (by the full distance matrix) agree both ways,
    by the blocked distance matrix (small blocks here, so several merge) and by the trees."""
    monkeypatch.setattr(ransac, "_BLOCK_ROWS", 128)
    monkeypatch.setattr(ransac, "_EXHAUSTIVE_MAX", exhaustive_max)
    rng = np.random.default_rng(na + nb)
    a, b = rng.random((na, 33)) * 100, rng.random((nb, 33)) * 100
    d2 = ((a[:, None, :] - b[None, :, :]) ** 2).sum(axis=2)
    ab, ba = d2.argmin(axis=1), d2.argmin(axis=0)
    want = [(i, int(ab[i])) for i in range(na) if ba[ab[i]] == i]
    assert mutual_nearest(a, b).tolist() == [list(p) for p in want] and len(want) >= 1
