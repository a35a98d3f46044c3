"""Tests of prose.stages.registration.descriptors: FPFH and the per-pair descriptor voxel."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from prose.normals import estimate_normals
from prose.stages.registration.descriptors import descriptor_voxel, fpfh, fpfh_features, pair_features
from tests.helpers import box_surface
from tests.registration_scenes import sample_box


def test_fpfh_features_shapes_and_tiny_input():
    pts = sample_box(np.random.default_rng(0), (0, 0, 0), (0.5, 0.4, 0.3), 4000)
    down, feats = fpfh_features(pts, 0.025)
    assert down.ndim == 2 and down.shape[1] == 3 and 100 < len(down) < len(pts)
    assert feats.shape == (len(down), 33) and np.isfinite(feats).all() and (feats.sum(1) > 0).all()
    # A capped subset keeps each point's full-neighbourhood descriptor.
    sub_down, sub_feats = fpfh_features(pts, 0.025, max_points=50, seed=1)
    assert len(sub_down) == 50
    rows = cKDTree(down).query(sub_down)[1]
    np.testing.assert_array_equal(down[rows], sub_down)
    np.testing.assert_allclose(feats[rows], sub_feats)
    down, feats = fpfh_features(pts[:2], 0.025)
    assert down.shape == (0, 3) and feats.shape == (0, 33)


def test_fpfh_keypoint_subset_follows_the_seed():
    pts = box_surface((0, 0, 0), (0.6, 0.4, 0.3), 0.01, np.random.default_rng(0)).astype(np.float64)
    keypoints, feats = fpfh_features(pts, 0.025, 200, 1)
    assert keypoints.shape == (200, 3) and feats.shape == (200, 33)
    # Same seed, same subset and values; another seed, another subset.
    again = fpfh_features(pts, 0.025, 200, 1)
    assert np.array_equal(keypoints, again[0]) and np.array_equal(feats, again[1])
    assert not np.array_equal(keypoints, fpfh_features(pts, 0.025, 200, 2)[0])


def test_descriptor_voxel_grows_by_steps_until_every_set_fits():
    grid = (
        np.stack(np.meshgrid(*[np.arange(10) * 0.1] * 3, indexing="ij"), -1).reshape(-1, 3) + 0.05
    )  # 1000 cells at 0.1
    assert descriptor_voxel([grid, grid[:10]], 0.1, 1000) == 0.1  # both fit already
    # The larger set decides, for both: 512 cells at 0.125, 343 at 0.156, 125 at 0.195.
    assert descriptor_voxel([grid[:10], grid], 0.1, 200) == pytest.approx(0.1 * 1.25**3, rel=1e-12)
    assert descriptor_voxel([grid], 0.1, 0) == pytest.approx(0.1 * 1.25**12, rel=1e-12)  # never fits: at most 12 steps


def test_normals_and_fpfh_are_open3ds():
    """The numpy FPFH is Open3D's: same normals (up to sign), same histograms except, in a few
    rows, one pair of one neighbour in the adjacent phi bin (at most one 100 / 99 increment)."""
    o3d = pytest.importorskip("open3d")
    rng = np.random.default_rng(0)
    pts = np.concatenate(
        [box_surface((0, 0, 0.3), (0.6, 0.4, 0.6), 0.02, rng), box_surface((0.8, 0, 0.2), (0.3, 0.3, 0.4), 0.02, rng)]
    ).astype(np.float64)
    pts += rng.normal(0, 0.003, pts.shape)
    normals = estimate_normals(pts, 0.05, 30)
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=0.05, max_nn=30))
    assert np.abs(np.einsum("ni,ni->n", normals, np.asarray(cloud.normals))).min() > 1 - 1e-9
    cloud.normals = o3d.utility.Vector3dVector(normals)
    keys = np.sort(rng.choice(len(pts), 300, replace=False))
    theirs = o3d.pipelines.registration.compute_fpfh_feature(
        cloud, o3d.geometry.KDTreeSearchParamHybrid(radius=0.125, max_nn=100), keys.tolist()
    )
    diff = np.abs(fpfh(pts, normals, 0.125, 100, keys) - np.asarray(theirs.data).T)
    assert diff[:, :22].max() < 1e-9  # theta and alpha: identical
    assert diff.max() <= 100 / 99 + 1e-9 and (diff.max(axis=1) > 1e-9).mean() < 0.2


def test_pair_features_of_known_pairs():
    # Two points on a plane, normals both +z: theta 0, alpha 0, phi 0 (the line is in the plane).
    theta, alpha, phi = pair_features(np.zeros(3), np.array([0, 0, 1.0]), np.array([1.0, 0, 0]), np.array([0, 0, 1.0]))
    assert (float(theta), float(alpha), float(phi)) == (0.0, 0.0, 0.0)
    # A normal tilted towards the line: phi is the cosine between the first normal and the line.
    n = np.array([np.sqrt(0.5), 0, np.sqrt(0.5)])
    _, _, phi = pair_features(np.zeros(3), n, np.array([1.0, 0, 0]), np.array([0, 0, 1.0]))
    assert float(phi) == pytest.approx(np.sqrt(0.5))
    # Coincident points have no frame: zeros.
    assert all(float(x) == 0.0 for x in pair_features(np.zeros(3), n, np.zeros(3), n))
