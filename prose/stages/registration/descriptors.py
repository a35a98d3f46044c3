"""Local point descriptors of registration (method.md §6): FPFH, which needs no weights.

Registration matches the descriptors of two instances (or, in the full-cloud fallback, of two
whole clouds) by mutual nearest neighbour and fits RANSAC. All radii are metric: a non-metric
capture must be brought to the reference's scale first (:mod:`prose.stages.registration.scale`
does it when it estimates Sim(3)). Open3D is imported only when descriptors are computed.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from prose.stages.voxels import voxel_keys

#: The descriptor registration uses (reported as the result's ``backends.descriptor``).
DESCRIPTOR = "fpfh"

#: Neighbour caps of the normal and FPFH searches (Open3D's usual 30 / 100).
NORMAL_MAX_NN = 30
FPFH_MAX_NN = 100


def descriptor_voxel(point_sets: Sequence[np.ndarray], voxel: float, max_points: int) -> float:
    """The descriptor voxel of one pair: ``voxel``, enlarged by steps of 1.25x until every set
    (N_i, 3) occupies at most ``max_points`` cells (at most 12 steps, ~14x). Both instances of
    a pair must be described alike, so the voxel is shared. Open3D's FPFH costs grow with all
    points of the cloud (each needs its own histogram), not only with the keypoints, so this,
    not a keypoint subset, bounds the time of a large instance."""
    for _ in range(12):
        if all(len(np.unique(voxel_keys(np.asarray(p, np.float64), voxel))) <= max_points for p in point_sets):
            break
        voxel *= 1.25
    return voxel


def fpfh_features(
    points: np.ndarray, voxel: float, max_points: int | None = None, seed: int = 0
) -> tuple[np.ndarray, np.ndarray]:
    """FPFH descriptors of a cloud (Open3D).

    points: (N, 3). The cloud is voxel-downsampled at ``voxel``; normals come from a hybrid search
    of radius 2 * voxel and are oriented away from the cloud's centroid (a rotation-invariant
    rule, so both captures orient the same surface alike); FPFH uses radius 5 * voxel. When more
    than ``max_points`` points remain, descriptors are computed only at a seeded random subset of
    that many (each still over its full neighbourhood).
    Returns ``(points_down (M, 3) float64, features (M, 33) float64)``; points whose descriptor
    is all zero (no neighbours) are dropped. Fewer than 3 points give two empty arrays.
    """
    import open3d as o3d  # lazily: importing this module must stay cheap

    pts = np.asarray(points, np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or not np.isfinite(pts).all():
        raise ValueError(f"fpfh_features points: expected a finite (N, 3) array, got shape {pts.shape}")
    empty = (np.zeros((0, 3)), np.zeros((0, 33)))
    if voxel <= 0:
        raise ValueError(f"fpfh_features: voxel must be positive, got {voxel}")
    if len(pts) < 3:
        return empty
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    cloud = cloud.voxel_down_sample(voxel)
    down = np.asarray(cloud.points)
    if len(down) < 3:
        return empty
    cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2.0 * voxel, max_nn=NORMAL_MAX_NN))
    normals = np.asarray(cloud.normals)
    outward = np.einsum("ni,ni->n", down - down.mean(axis=0), normals) < 0
    normals[outward] *= -1.0
    cloud.normals = o3d.utility.Vector3dVector(normals)
    keys = np.arange(len(down))
    if max_points is not None and len(down) > max_points:
        keys = np.sort(np.random.default_rng(seed).choice(len(down), int(max_points), replace=False))
    fpfh = o3d.pipelines.registration.compute_fpfh_feature(
        cloud, o3d.geometry.KDTreeSearchParamHybrid(radius=5.0 * voxel, max_nn=FPFH_MAX_NN), keys.tolist()
    )
    feats = np.asarray(fpfh.data).T.astype(np.float64)
    keep = np.isfinite(feats).all(axis=1) & (np.abs(feats).sum(axis=1) > 0)
    return down[keys[keep]], feats[keep]
