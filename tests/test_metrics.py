"""Registration metrics: hand-computed errors; invalid pairs count as failures."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from prose.metrics import PairError, pair_error, rotation_error_deg, summarize


def rigid(deg_about_z, t):
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("z", deg_about_z, degrees=True).as_matrix()
    T[:3, 3] = t
    return T


def test_pair_error_hand_computed():
    gt = rigid(30, [1, 2, 3])
    est = rigid(34, [1.1, 2, 3.1])
    e = pair_error(est, gt, True)
    assert e.rre_deg == pytest.approx(4.0)
    assert e.rte_m == pytest.approx(np.hypot(0.1, 0.1))
    assert e.registered  # 4° < 5° and 0.141 m < 0.2 m
    assert not pair_error(rigid(35.5, [1, 2, 3]), gt, True).registered   # RRE 5.5°
    assert not pair_error(rigid(30, [1.25, 2, 3]), gt, True).registered   # RTE 0.25 m
    assert not pair_error(gt, gt, False).registered                       # invalid never counts


def test_rotation_error_is_symmetric_and_bounded():
    a = Rotation.random(random_state=1).as_matrix()
    b = Rotation.random(random_state=2).as_matrix()
    assert rotation_error_deg(a, b) == pytest.approx(rotation_error_deg(b, a))
    assert rotation_error_deg(a, a @ Rotation.from_euler("x", 180, degrees=True).as_matrix()) == pytest.approx(180.0)


def test_summary_counts_invalid_pairs_as_failures():
    errors = [PairError(1.0, 0.05, True), PairError(2.0, 0.10, True), PairError(0.5, 0.01, False), PairError(10.0, 1.0, True)]
    s = summarize(errors)
    assert s["RR"] == pytest.approx(2 / 4)          # not 2/3: the invalid pair is a failure
    assert s["VR"] == pytest.approx(3 / 4)
    assert s["RRE_median_deg"] == pytest.approx(2.0)  # over the valid pairs
    assert s["RTE_mean_m"] == pytest.approx((0.05 + 0.10 + 1.0) / 3)
