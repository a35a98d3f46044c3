"""Scene-level baselines a user would try instead of PROSE, on the same clouds.

- ``fpfh_ransac``: Open3D global registration, FPFH features of the whole downsampled clouds
  matched by RANSAC (Open3D's own, seeded through ``open3d.utility.random``);
- ``fpfh_ransac_icp``: the same, followed by point-to-plane ICP;
- ``teaser_fpfh``: TEASER++ (Python module ``teaserpp_python``) on mutual-nearest-neighbour FPFH
  correspondences of the same features. It has no PyPI wheel (the ``cmeel-teaser-plusplus``
  sdist downloads sources while building and fails offline), so it runs only where the module
  was built by hand; :func:`available` says whether it can run here.

All take each capture's whole cloud (world frame) and return a (4, 4) source -> reference
transform, whether it is non-degenerate, and seconds per stage. Parameters follow Open3D's global
registration tutorial (FPFH radius 5 voxels, RANSAC distance 1.5 voxels, edge-length and
distance checkers, 100 000 iterations); the voxel is 8 cm (5 cm failed on the registration
tests' synthetic room, 8 cm passed). TEASER++ gets a noise bound of one voxel, no scale.
"""

from __future__ import annotations

import importlib.util
import time
from dataclasses import dataclass, field

import numpy as np

from prose.stages.registration.ransac import mutual_nearest

BASELINES = ("fpfh_ransac", "fpfh_ransac_icp", "teaser_fpfh")
_MODULES = {"teaser_fpfh": "teaserpp_python"}  # baselines that need an optional module


@dataclass
class BaselineResult:
    transform: np.ndarray
    valid: bool
    fitness: float
    timings_s: dict = field(default_factory=dict)


def available(name: str) -> str | None:
    """None when baseline ``name`` can run here, else why not."""
    if name not in BASELINES:
        return f"unknown baseline {name!r}"
    module = _MODULES.get(name)
    if module and importlib.util.find_spec(module) is None:
        return f"Python module {module} not installed"
    return None


def _prepare(points: np.ndarray, voxel: float):
    import open3d as o3d

    reg = o3d.pipelines.registration
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, np.float64))).voxel_down_sample(voxel)
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2 * voxel, max_nn=30))
    search = o3d.geometry.KDTreeSearchParamHybrid(radius=5 * voxel, max_nn=100)
    # indices defaults to every point; open3d's generated stub drops that default
    feat = reg.compute_fpfh_feature(pcd, search)  # type: ignore[call-arg]
    return pcd, feat


def _valid(T: np.ndarray) -> bool:
    R = T[:3, :3]
    return bool(np.isfinite(T).all() and abs(np.linalg.det(R) - 1) < 1e-3 and not np.allclose(T, np.eye(4)))


def run_baseline(
    name: str, reference_cloud: np.ndarray, source_cloud: np.ndarray, voxel: float = 0.08, seed: int = 42
) -> BaselineResult:
    """Register ``source_cloud`` onto ``reference_cloud`` ((N, 3), (M, 3)) with one of :data:`BASELINES`."""
    import open3d as o3d

    if name not in BASELINES:
        raise ValueError(f"unknown baseline {name!r}; known: {', '.join(BASELINES)}")
    missing = available(name)
    if missing:
        raise RuntimeError(f"baseline {name} cannot run: {missing}")
    reg = o3d.pipelines.registration
    o3d.utility.random.seed(seed)
    times = {}
    t0 = time.perf_counter()
    ref, ref_feat = _prepare(reference_cloud, voxel)
    src, src_feat = _prepare(source_cloud, voxel)
    times["features"] = time.perf_counter() - t0
    if name == "teaser_fpfh":
        return _teaser(
            np.asarray(src.points),
            np.asarray(ref.points),
            np.asarray(src_feat.data).T,
            np.asarray(ref_feat.data).T,
            voxel,
            times,
        )
    t0 = time.perf_counter()
    distance = 1.5 * voxel
    result = reg.registration_ransac_based_on_feature_matching(
        src,
        ref,
        src_feat,
        ref_feat,
        False,
        distance,
        reg.TransformationEstimationPointToPoint(False),
        3,
        [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9), reg.CorrespondenceCheckerBasedOnDistance(distance)],
        reg.RANSACConvergenceCriteria(100_000, 0.999),
    )
    times["ransac"] = time.perf_counter() - t0
    T = np.asarray(result.transformation)
    if name == "fpfh_ransac_icp":
        t0 = time.perf_counter()
        for d in (2 * voxel, voxel, voxel / 2):
            T = np.asarray(
                reg.registration_icp(
                    src,
                    ref,
                    d,
                    T,
                    reg.TransformationEstimationPointToPlane(),
                    reg.ICPConvergenceCriteria(max_iteration=30),
                ).transformation
            )
        times["icp"] = time.perf_counter() - t0
    return BaselineResult(T, _valid(T), float(result.fitness), _rounded(times))


def _teaser(src_pts, ref_pts, src_feat, ref_feat, voxel: float, times: dict) -> BaselineResult:
    """TEASER++ on the mutual-NN FPFH correspondences (source (N, 3) -> reference (M, 3))."""
    import teaserpp_python

    t0 = time.perf_counter()
    corr = mutual_nearest(src_feat, ref_feat)
    i, j = corr[:, 0], corr[:, 1]
    times["matching"] = time.perf_counter() - t0
    T = np.eye(4)
    if len(i) < 3:
        return BaselineResult(T, False, 0.0, _rounded(times))
    t0 = time.perf_counter()
    solver_cls = teaserpp_python.RobustRegistrationSolver
    params = solver_cls.Params()
    params.cbar2 = 1.0
    params.noise_bound = voxel
    params.estimate_scaling = False
    params.rotation_estimation_algorithm = solver_cls.ROTATION_ESTIMATION_ALGORITHM.GNC_TLS
    params.rotation_gnc_factor = 1.4
    params.rotation_max_iterations = 100
    params.rotation_cost_threshold = 1e-12
    solver = solver_cls(params)
    solver.solve(np.ascontiguousarray(src_pts[i].T), np.ascontiguousarray(ref_pts[j].T))  # (3, K) each
    solution = solver.getSolution()
    times["teaser"] = time.perf_counter() - t0
    T[:3, :3] = np.asarray(solution.rotation, float)
    T[:3, 3] = np.asarray(solution.translation, float).ravel()
    return BaselineResult(T, bool(solution.valid) and _valid(T), float(len(i)), _rounded(times))


def _rounded(times: dict) -> dict:
    return {k: round(v, 4) for k, v in times.items()}
