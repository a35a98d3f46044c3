"""Scene-level baselines a user would try instead of PROSE, on the same clouds.

- ``fpfh_ransac``: Open3D global registration, FPFH features of the whole downsampled clouds
  matched by RANSAC (Open3D's own, seeded through ``open3d.utility.random``);
- ``fpfh_ransac_icp``: the same, followed by point-to-plane ICP.

Both take each capture's whole cloud (world frame) and return a (4, 4) source -> reference
transform and whether Open3D returned a non-degenerate one. Parameters follow Open3D's global
registration tutorial (FPFH radius 5 voxels, RANSAC distance 1.5 voxels, edge-length and
distance checkers, 100 000 iterations); the voxel is 8 cm (5 cm failed on the registration
tests' synthetic room, 8 cm passed).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

BASELINES = ("fpfh_ransac", "fpfh_ransac_icp")


@dataclass
class BaselineResult:
    transform: np.ndarray
    valid: bool
    fitness: float


def _prepare(points: np.ndarray, voxel: float):
    import open3d as o3d

    reg = o3d.pipelines.registration
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, np.float64))).voxel_down_sample(voxel)
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2 * voxel, max_nn=30))
    feat = reg.compute_fpfh_feature(pcd, o3d.geometry.KDTreeSearchParamHybrid(radius=5 * voxel, max_nn=100))
    return pcd, feat


def run_baseline(name: str, reference_cloud: np.ndarray, source_cloud: np.ndarray, voxel: float = 0.08,
                 seed: int = 42) -> BaselineResult:
    """Register ``source_cloud`` onto ``reference_cloud`` with one of :data:`BASELINES`."""
    import open3d as o3d

    if name not in BASELINES:
        raise ValueError(f"unknown baseline {name!r}; known: {', '.join(BASELINES)}")
    reg = o3d.pipelines.registration
    o3d.utility.random.seed(seed)
    ref, ref_feat = _prepare(reference_cloud, voxel)
    src, src_feat = _prepare(source_cloud, voxel)
    distance = 1.5 * voxel
    result = reg.registration_ransac_based_on_feature_matching(
        src, ref, src_feat, ref_feat, False, distance,
        reg.TransformationEstimationPointToPoint(False), 3,
        [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9), reg.CorrespondenceCheckerBasedOnDistance(distance)],
        reg.RANSACConvergenceCriteria(100_000, 0.999),
    )
    T = np.asarray(result.transformation)
    if name == "fpfh_ransac_icp":
        for d in (2 * voxel, voxel, voxel / 2):
            T = np.asarray(reg.registration_icp(src, ref, d, T, reg.TransformationEstimationPointToPlane(),
                                                reg.ICPConvergenceCriteria(max_iteration=30)).transformation)
    R = T[:3, :3]
    valid = bool(np.isfinite(T).all() and abs(np.linalg.det(R) - 1) < 1e-3 and not np.allclose(T, np.eye(4)))
    return BaselineResult(T, valid, float(result.fitness))
