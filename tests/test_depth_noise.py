"""Depth noise measured from the depth maps, and the voxel index against np.unique."""

import numpy as np
import pytest

from prose.stages.depth_noise import measure, noise_scale
from prose.stages.voxels import voxel_index, voxel_keys


def tilted_plane_depth(k: float, seed: int, frames: int = 3, h: int = 120, w: int = 160) -> np.ndarray:
    """z-depth of a tilted plane (1/z affine in the pixel) with noise sigma = k z^2 and holes."""
    rng = np.random.default_rng(seed)
    v, u = np.mgrid[0:h, 0:w]
    inv = 0.25 + 0.002 * u + 0.001 * v  # 1/z from 4 m down to about 1.5 m
    z = 1.0 / inv
    depth = np.stack([z + rng.normal(0.0, 1.0, z.shape) * k * z**2 for _ in range(frames)]).astype(np.float32)
    depth[rng.random(depth.shape) < 0.05] = 0.0
    return depth


@pytest.mark.parametrize("k", [0.0025, 0.01])
def test_measured_noise_recovers_the_quadratic_model(k):
    got = measure(tilted_plane_depth(k, seed=1), 0.1, 8.0)
    assert got["k"] == pytest.approx(k, rel=0.05)
    assert got["frames"] == 3 and got["triplets"] > 40_000


def test_noise_scale_keeps_the_defaults_up_to_the_tolerance():
    assert noise_scale(0.0037, 0.0025, 1.5) == 1.0
    assert noise_scale(None, 0.0025, 1.5) == 1.0
    assert noise_scale(0.01, 0.0025, 1.5) == pytest.approx(4.0)


def test_voxel_index_is_np_unique():
    rng = np.random.default_rng(3)
    points = (rng.random((50_000, 3)) * [6.0, 4.0, 3.0] - 2.0).astype(np.float32)
    _, inverse, counts = np.unique(voxel_keys(points, 0.05), return_inverse=True, return_counts=True)
    got_inverse, got_counts = voxel_index(points, 0.05)
    assert np.array_equal(got_inverse, inverse.ravel()) and np.array_equal(got_counts, counts)
    with pytest.raises(ValueError, match="beyond"):
        voxel_index(np.array([[1e6, 0.0, 0.0]]), 0.02)
