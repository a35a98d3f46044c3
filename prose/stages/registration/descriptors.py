"""Local point descriptors for registration (method.md §6): one small protocol, several back-ends.

A back-end turns an instance's points into keypoints with descriptors; registration matches
them by mutual nearest neighbour and fits RANSAC. Back-ends:

- ``fpfh`` (default): Fast Point Feature Histograms (Open3D), no weights.
- ``fcgf`` and ``geotransformer``: the learned options of method.md. Their slots check at start
  (before any stage runs: :func:`check`) that a weights file is configured and exists and that
  their runtime (torch, plus MinkowskiEngine for FCGF or the ``geotransformer`` package) imports;
  the network itself is not wired in this version, so they then refuse with a message that
  says so. Nothing here imports torch unless such a back-end is configured.

All radii are metric: a non-metric capture must be brought to the reference's scale first
(``prose.stages.registration.core`` does it when it estimates Sim(3)).
"""

from __future__ import annotations

import importlib.util
from pathlib import Path
from typing import Protocol

import numpy as np

from prose.config import ConfigError, RegistrationConfig

#: Neighbour caps of the normal and FPFH searches (Open3D's usual 30 / 100).
NORMAL_MAX_NN = 30
FPFH_MAX_NN = 100


class DescriptorUnavailable(ConfigError):
    """The configured descriptor back-end cannot run here (missing weights or runtime)."""


class Descriptor(Protocol):
    """What registration needs from a descriptor back-end."""

    name: str

    def describe(self, points: np.ndarray, voxel: float, max_points: int | None, seed: int) -> tuple[np.ndarray, np.ndarray]:
        """Keypoints and descriptors of one cloud.

        points: (N, 3) float64, any frame, metres. voxel: sampling resolution of the keypoints;
        max_points: most keypoints (a seeded subset), None for all. Returns
        ``(keypoints (M, 3) float64, features (M, D) float64)``, both empty when N is too small.
        """
        ...


class FPFH:
    """FPFH back-end (:func:`fpfh_features`)."""

    name = "fpfh"

    def describe(self, points, voxel, max_points, seed):
        return fpfh_features(points, voxel, max_points, seed)


class _LearnedSlot:
    """A learned back-end's slot: the configuration and runtime checks, no network yet."""

    name = ""
    modules: tuple[str, ...] = ()

    def __init__(self, weights: str | None):
        if not weights:
            raise DescriptorUnavailable(
                f"registration.descriptor {self.name!r} needs registration.descriptor_weights (a checkpoint path); "
                "set it, or use descriptor 'fpfh' (no weights)")
        if not Path(weights).is_file():
            raise DescriptorUnavailable(f"registration.descriptor_weights: {weights} is not a file ({self.name} checkpoint)")
        missing = [m for m in self.modules if importlib.util.find_spec(m) is None]
        if missing:
            raise DescriptorUnavailable(
                f"descriptor {self.name!r} needs the Python module(s) {', '.join(missing)}, which are not installed; "
                "install them (GPU worker image) or use descriptor 'fpfh'")
        raise DescriptorUnavailable(
            f"descriptor {self.name!r}: weights and runtime found, but this version does not wire the {self.name} network "
            "in yet; use descriptor 'fpfh'")

    def describe(self, points, voxel, max_points, seed):  # pragma: no cover - __init__ always refuses for now
        raise DescriptorUnavailable(f"descriptor {self.name!r} is not available")


class FCGF(_LearnedSlot):
    """Fully Convolutional Geometric Features (sparse 3-D convolutions, MinkowskiEngine)."""

    name = "fcgf"
    modules = ("torch", "MinkowskiEngine")


class GeoTransformer(_LearnedSlot):
    """GeoTransformer's point features (superpoint matching backbone)."""

    name = "geotransformer"
    modules = ("torch", "geotransformer")


BACKENDS = {"fpfh": FPFH, "fcgf": FCGF, "geotransformer": GeoTransformer}


def build(conf: RegistrationConfig) -> Descriptor:
    """The configured back-end; :class:`DescriptorUnavailable` when it cannot run here."""
    cls = BACKENDS[conf.descriptor]
    return cls() if cls is FPFH else cls(conf.descriptor_weights)


def check(conf: RegistrationConfig) -> None:
    """Refuse, before any stage runs, a descriptor back-end that cannot run (raises
    :class:`DescriptorUnavailable`, a :class:`~prose.config.ConfigError`)."""
    build(conf)


def fpfh_features(points: np.ndarray, voxel: float, max_points: int | None = None, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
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
