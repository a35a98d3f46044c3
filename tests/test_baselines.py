"""Scene-level baselines (Open3D FPFH + RANSAC, then ICP) on the registration tests' room."""

import numpy as np
import pytest

from prose.eval.baselines import BASELINES, run_baseline
from prose.eval.metrics import pair_error
from tests.registration_scenes import make_pair


def test_fpfh_ransac_icp_registers_a_clean_room():
    pair = make_pair(0)
    result = run_baseline("fpfh_ransac_icp", pair.reference_cloud, pair.source_cloud)
    err = pair_error(result.transform, pair.T_gt, result.valid)
    assert err.rre_deg < 2.0 and err.rte_m < 0.05, err


def test_unknown_baseline_is_refused():
    with pytest.raises(ValueError, match="unknown baseline 'teaser'"):
        run_baseline("teaser", np.zeros((10, 3)), np.zeros((10, 3)))
    assert BASELINES == ("fpfh_ransac", "fpfh_ransac_icp", "teaser_fpfh")
