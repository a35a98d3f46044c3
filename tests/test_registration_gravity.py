"""Gravity-constrained alignment (prose.stages.registration.gravity): rotation helpers (prose.transforms),
4-DOF fit, pair hypotheses; and the point-to-plane ICP (prose.stages.registration.icp)."""

import numpy as np
import pytest
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from prose.config import RegistrationConfig
from prose.stages.registration.gravity import Levelling, fit_yaw_translation, gravity_pair_hypotheses
from prose.stages.registration.icp import PointToPlaneICP, final_icp
from prose.stages.registration.register import noise_scaled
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


def test_levelling_removes_the_tilt_and_keeps_the_placement():
    up_ref, up_src = np.array([0.0, 0.0, 1.0]), np.array([0.2, -0.3, 0.93])
    up_src /= np.linalg.norm(up_src)
    truth = rigid(axis_rotation(up_ref, 1.1) @ rotation_between(up_src, up_ref), [1.0, 2.0, 0.5])
    tilted = rigid(axis_rotation(np.array([1.0, 0.0, 0.0]), np.radians(3.0)), np.zeros(3)) @ truth
    lev = Levelling(up_src, up_ref, 10.0)
    assert lev.tilt_deg(truth) == pytest.approx(0.0, abs=1e-6) and lev.tilt_deg(tilted) == pytest.approx(3.0)
    assert lev.applies(tilted) and not Levelling(up_src, up_ref, 2.0).applies(tilted)
    pivot = apply(tilted, np.array([[0.5, 0.5, 0.5]]))[0]
    level = lev.level(tilted, pivot)
    assert lev.tilt_deg(level) == pytest.approx(0.0, abs=1e-6)
    np.testing.assert_allclose(apply(level, np.array([[0.5, 0.5, 0.5]]))[0], pivot, atol=1e-9)


def noisy_room(seed, sigma):
    """A room with furniture (reference), the same room with heavy-tailed noise in another frame
    (source), and the true transform (a yaw and a translation: the up axes agree under it)."""
    rng = np.random.default_rng(seed)
    room = np.concatenate(
        [box_surface((2.5, 2, 1.3), (5, 4, 2.6), 0.05, rng), chair(rng) + [1, 1, 0], chair(rng) + [3.5, 2.5, 0]]
    )
    truth = rigid(Rotation.from_euler("xyz", [0, 0, 65], degrees=True).as_matrix(), [1.0, -0.5, 0.3])
    seen = room + rng.standard_t(2, room.shape) * sigma
    return room, apply(np.linalg.inv(truth), seen), truth


def test_the_levelled_fine_icp_keeps_the_up_axes_aligned_on_noisy_depth():
    """noise-x4 of the graded suite: on thick depth noise the 6-DOF fine ICP tilted the answer
    (1.7-4.3° there) where the two up axes agree. From a start tilted by 2°, the levelled fine
    ICP (robust kernel, noise scale 4) returns an exactly level answer near the truth."""
    room, src, truth = noisy_room(5, 0.03)
    up = np.array([0.0, 0.0, 1.0])
    icp = PointToPlaneICP(room, src, 0.05)
    conf = noise_scaled(RegistrationConfig(), 4.0)
    assert conf.icp_kernel_m == pytest.approx(0.04)  # noisy_icp_kernel_m x the noise scale
    assert noise_scaled(RegistrationConfig(), 1.0).icp_kernel_m is None  # clean captures: no kernel
    start = rigid(axis_rotation(np.array([1.0, 0.0, 0.0]), np.radians(2.0)), [0.05, 0.0, 0.0]) @ truth
    tree = cKDTree(room)

    def inliers(T):  # the vote's kind of score: the share of the source within 20 cm
        return float(np.isfinite(tree.query(apply(T, src), distance_upper_bound=0.2)[0]).mean())

    lev = Levelling(truth[:3, :3].T @ up, up, conf.level_max_tilt_deg)
    T, _, used = final_icp(start, inliers(start), icp, inliers, conf, lev)
    assert used and lev.tilt_deg(T) < 1e-6
    assert rre(T, truth) < 0.5 and np.linalg.norm(T[:3, 3] - truth[:3, 3]) < 0.03
    # Up axes that do not describe the start (turned 30° off them): the 6-DOF pass, not levelled.
    turned = rigid(Rotation.from_euler("x", 30, degrees=True).as_matrix(), np.zeros(3)) @ truth
    assert not lev.applies(turned)
    T, _, _ = final_icp(turned, inliers(turned), icp, inliers, conf, lev)
    assert lev.tilt_deg(T) > 1.0  # moved towards the truth by 6-DOF steps, not levelled
