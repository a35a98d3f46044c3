"""Gravity-constrained alignment (prose.stages.registration.gravity): rotation helpers (prose.transforms),
4-DOF fit, pair hypotheses; and the point-to-plane ICP (prose.stages.registration.icp)."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from prose.stages.registration.gravity import fit_yaw_translation, gravity_pair_hypotheses
from prose.stages.registration.icp import PointToPlaneICP
from prose.transforms import axis_rotation, rotation_between
from tests.helpers import box_surface


def rigid(R, t):
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def apply(T, p):
    return p @ T[:3, :3].T + T[:3, 3]


def rre(A, B):
    return np.degrees(np.arccos(np.clip((np.trace(A[:3, :3].T @ B[:3, :3]) - 1) / 2, -1, 1)))


@pytest.mark.parametrize(
    "a, b", [((0, 0, 1), (1, 0, 0)), ((0, 0, 1), (0, 0, 1)), ((0, 0, 1), (0, 0, -1)), ((1, 2, 3), (-3, 1, 0.5))]
)
def test_rotation_between(a, b):
    a, b = np.array(a, float) / np.linalg.norm(a), np.array(b, float) / np.linalg.norm(b)
    R = rotation_between(a, b)
    np.testing.assert_allclose(R @ a, b, atol=1e-9)
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-9)
    assert np.linalg.det(R) == pytest.approx(1.0)


def test_fit_yaw_translation_is_exact_on_exact_data():
    up = np.array([0.3, -0.2, 0.93])
    up /= np.linalg.norm(up)
    T = rigid(axis_rotation(up, 1.1), [0.5, -2.0, 0.7])
    src = np.random.default_rng(0).uniform(-1, 1, (50, 3))
    np.testing.assert_allclose(fit_yaw_translation(src, apply(T, src), up), T, atol=1e-9)


def chair(rng):
    """An asymmetric chair-like instance: seat, back, two legs."""
    return np.concatenate(
        [
            box_surface((0, 0, 0.45), (0.45, 0.45, 0.05), 0.02, rng),
            box_surface((0, 0.2, 0.75), (0.45, 0.05, 0.6), 0.02, rng),
            box_surface((-0.2, -0.2, 0.22), (0.04, 0.04, 0.44), 0.02, rng),
            box_surface((0.2, -0.2, 0.22), (0.04, 0.04, 0.44), 0.02, rng),
        ]
    )


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_gravity_pair_hypothesis_recovers_a_pair_seen_differently(seed):
    rng = np.random.default_rng(seed)
    ref = chair(rng) + [2.0, 1.0, 0.0]
    G = rigid(Rotation.random(random_state=seed).as_matrix(), rng.uniform(-3, 3, 3))  # source world = G ref world
    # The source saw a different, partial view: drop the back's front face and subsample.
    src_ref_frame = chair(rng) + [2.0, 1.0, 0.0]
    src_ref_frame = src_ref_frame[rng.random(len(src_ref_frame)) < 0.7]
    src_ref_frame = src_ref_frame[~((src_ref_frame[:, 1] < 1.18) & (src_ref_frame[:, 2] > 0.5))]
    src = apply(G, src_ref_frame)
    up_ref, up_src = np.array([0, 0, 1.0]), G[:3, :3] @ [0, 0, 1.0]
    candidates = gravity_pair_hypotheses(ref, src, up_ref, up_src, 0.03)
    assert 1 <= len(candidates) <= 3
    assert [c[1] for c in candidates] == sorted((c[1] for c in candidates), reverse=True)
    T, fit = candidates[0]
    truth = np.linalg.inv(G)
    # A hypothesis only has to land in the basin of the final ICP: a few degrees and a partial
    # view's slide of the instance along itself.
    assert rre(T, truth) < 3.0
    assert np.linalg.norm(apply(T, src) - apply(truth, src), axis=1).mean() < 0.2
    assert fit > 0.8


def test_icp_refine_closes_a_small_offset():
    rng = np.random.default_rng(3)
    room = np.concatenate(
        [box_surface((2, 2, 1.3), (4, 4, 2.6), 0.03, rng), chair(rng) + [1, 1, 0], chair(rng) + [3, 2.5, 0]]
    )
    truth = rigid(Rotation.from_euler("xyz", [10, -20, 95], degrees=True).as_matrix(), [1.0, -0.5, 0.3])
    src = apply(np.linalg.inv(truth), room)
    start = rigid(axis_rotation(np.array([0, 0, 1.0]), np.radians(2.5)), [0.05, -0.04, 0.02]) @ truth
    T = PointToPlaneICP(room, src, 0.03)(start, (0.08, 0.04, 0.02), 30)
    assert rre(T, truth) < 0.3 and np.linalg.norm(T[:3, 3] - truth[:3, 3]) < 0.01
