"""Stage 1, geometry (method.md §1): one world-frame point cloud per capture with its 2D-3D index.

Backend ``rgbd`` back-projects the capture's own depth with its intrinsics and poses (no
model). Model backends (``vggt``, ``vggt_omega``, ``mapanything``; ``prose.models``) produce the
same :class:`Geometry` through :func:`from_depth` from their predicted depth, intrinsics, poses
and confidence, resampled to the capture's own pixels so the 2D-3D index matches its frames.

Artifact ``geometry.npz`` (all arrays of :class:`Geometry`) + ``geometry.json`` (scalars).
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from prose.config import GeometryConfig
from prose.gravity import floor_height, up_axis
from prose.io.artifacts import read_npz, write_json, write_npz
from prose.io.capture import Capture, CaptureError
from prose.models import geometry_backends
from prose.models.base import Prediction
from prose.models.reconstruction import camera_height_scale, predict_capture

SCHEMA_VERSION = 1


@dataclass
class Geometry:
    """The geometry artifact of one capture.

    points:         (P, 3) float32, every kept pixel back-projected, world frame of the capture.
    colors:         (P, 3) uint8 RGB of those pixels.
    confidence:     (P,) float32 (``rgbd``: 1 for every valid depth).
    point_frame:    (P,) int32 frame of each point.
    point_pixel:    (P,) int32 flat pixel index ``v * W + u`` of each point in its frame.
    pixel_to_point: (F * H * W,) int32 point of each pixel (frame-major), -1 where none.
    point_to_down:  (P,) int32 index of each point's voxel in the downsampled cloud.
    down_points:    (Q, 3) float32 voxel centroids (``down_voxel`` grid), world frame.
    down_colors:    (Q, 3) uint8 mean colour per voxel.
    down_counts:    (Q,) int32 number of points per voxel.
    intrinsics:     (F, 3, 3) float64; cam_to_world: (F, 4, 4) float64, OpenCV axes.
    up:             (3,) float64 unit vector opposite to gravity, world frame.
    floor_height:   float, height of the floor along ``up`` (``up · x`` of floor points).
    info:           backend details; ``capture_scale`` (rgbd, non-metric bundle): every length
                    here is the capture's own times this factor (:attr:`capture_scale`).
    """

    points: np.ndarray
    colors: np.ndarray
    confidence: np.ndarray
    point_frame: np.ndarray
    point_pixel: np.ndarray
    pixel_to_point: np.ndarray
    point_to_down: np.ndarray
    down_points: np.ndarray
    down_colors: np.ndarray
    down_counts: np.ndarray
    intrinsics: np.ndarray
    cam_to_world: np.ndarray
    up: np.ndarray
    floor_height: float
    image_size: tuple[int, int]
    n_frames: int
    down_voxel: float
    up_source: str
    metric: bool
    backend: str
    info: dict = field(default_factory=dict)  # model backends: windows, alignments, scale prior; rgbd: capture_scale

    _SCALARS = ("floor_height", "image_size", "n_frames", "down_voxel", "up_source", "metric", "backend", "info")

    @property
    def capture_scale(self) -> float:
        """Geometry units per unit of the capture's own frame: 1 unless the rgbd backend applied
        the camera-height prior to a non-metric bundle (points = capture-frame points x this)."""
        return float(self.info.get("capture_scale", 1.0))

    def pixel_to_down(self) -> np.ndarray:
        """(F * H * W,) int32 downsampled point of each pixel, -1 where none."""
        out = np.full(self.pixel_to_point.shape, -1, np.int32)
        valid = self.pixel_to_point >= 0
        out[valid] = self.point_to_down[self.pixel_to_point[valid]]
        return out

    def save(self, directory: str | Path) -> None:
        directory = Path(directory)
        d = asdict(self)
        scalars = {k: d.pop(k) for k in self._SCALARS}
        scalars["image_size"] = list(self.image_size)
        write_npz(directory / "geometry.npz", **d)
        write_json(directory / "geometry.json", {"schema_version": SCHEMA_VERSION, **scalars})

    @classmethod
    def load(cls, directory: str | Path) -> Geometry:
        directory = Path(directory)
        meta = json.loads((directory / "geometry.json").read_text())
        meta.pop("schema_version", None)
        meta["image_size"] = tuple(meta["image_size"])
        arrays: dict[str, Any] = read_npz(directory / "geometry.npz")  # the array fields, by name
        return cls(**arrays, **meta)


def check(capture_kind: str, has_depth: bool, conf: GeometryConfig, models: bool = True) -> None:
    """Refuse, before any stage runs, a capture the configured backend cannot use, and (``models``)
    a model backend that cannot start here (weights, GPU, package: ConfigError naming the setting;
    the service checks those on the worker that loads the model)."""
    if conf.backend == "rgbd":
        if not has_depth:
            raise CaptureError(
                f"this {capture_kind} capture is RGB-only (no depth, intrinsics and poses); geometry backend "
                "'rgbd' needs them. Upload a capture bundle with depth, or run a model geometry backend "
                f"(geometry.backend = {' or '.join(repr(b) for b in geometry_backends.SPECS)}) on a GPU worker"
            )
    elif models and not (has_depth and conf.model.skip_with_depth):
        geometry_backends.check_backend(conf)


def run(conf: GeometryConfig, capture: Capture, network=None) -> Geometry:
    """Geometry of one capture with the configured backend.

    ``network``: model backends only, the numpy network to use instead of loading the released
    one (tests pass a double; see ``prose.models.vggt`` / ``prose.models.mapanything``).
    """
    if conf.backend == "rgbd" or (capture.has_depth and conf.model.skip_with_depth):
        check(capture.kind, capture.has_depth, conf.model_copy(update={"backend": "rgbd"}))
        return _run_rgbd(conf, capture)
    return _run_model(conf, capture, network)


def _run_rgbd(conf: GeometryConfig, capture: Capture) -> Geometry:
    """The capture's own depth back-projected. A non-metric bundle's depth and camera positions
    are first multiplied by the camera-height prior (:func:`depth_scale_prior`), so the metre
    thresholds of this and later stages mean metres; ``info["capture_scale"]`` keeps the factor
    (the result document maps back to the capture's own frame) and the capture stays non-metric."""
    depths, intrinsics, cam_to_world = _rgbd(capture)
    prior = None
    if not capture.metric and conf.model.camera_height_m is not None:
        factor, prior = depth_scale_prior(capture, conf)
        depths = depths * np.float32(factor)
        cam_to_world = np.array(cam_to_world, np.float64)
        cam_to_world[:, :3, 3] *= factor
    geo = from_depth(
        capture, depths, intrinsics, cam_to_world, conf, confidence=None, metric=capture.metric, backend="rgbd"
    )
    if prior is not None:
        geo.info = {"scale_prior": prior, "capture_scale": float(prior["factor"])}
    return geo


def depth_scale_prior(capture: Capture, conf: GeometryConfig) -> tuple[float, dict]:
    """Factor (geometry units per capture unit) that puts the median camera height of a
    non-metric RGB-D capture at ``conf.model.camera_height_m`` above its floor, and the report
    of :func:`prose.models.reconstruction.camera_height_scale`. The bundle's gravity gives up
    when present (and ``conf.gravity`` is not 'estimate'); otherwise it is estimated
    (:func:`prose.gravity.up_axis`)."""
    if conf.model.camera_height_m is None:
        raise ValueError("depth_scale_prior needs geometry.model.camera_height_m (it is null)")
    depths, intrinsics, cam_to_world = _rgbd(capture)
    valid = (depths > 0) & np.isfinite(depths)
    pred = Prediction(
        depths,
        np.broadcast_to(np.float32(1.0), depths.shape),
        valid,
        np.asarray(cam_to_world, np.float64),
        np.asarray(intrinsics, np.float64),
    )
    try:
        return camera_height_scale(
            pred, conf.model.camera_height_m, gravity=capture.gravity, mode=conf.gravity, where=str(capture.path)
        )
    except RuntimeError as exc:
        raise CaptureError(
            f"{capture.path}: cannot apply the camera-height scale prior to this non-metric capture "
            f"({exc}); set geometry.model.camera_height_m = null to keep the bundle's units"
        ) from None


def _rgbd(capture: Capture) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Depths, intrinsics and camera-to-world of a capture with depth (:func:`check` refuses others)."""
    if capture.depths is None or capture.intrinsics is None or capture.cam_to_world is None:
        raise CaptureError(f"{capture.path}: geometry backend 'rgbd' needs depth, intrinsics and poses")
    return capture.depths, capture.intrinsics, capture.cam_to_world


def _run_model(conf: GeometryConfig, capture: Capture, network) -> Geometry:
    """A model backend: windows -> one prediction -> :func:`from_depth` on the original pixels."""
    if network is None:
        check(capture.kind, False, conf)
        network = geometry_backends.load_network(conf)
    spec = geometry_backends.spec_for(conf.backend)
    adapter = geometry_backends.make_adapter(conf.backend, network, conf.model)
    pred, info, in_capture_frame = predict_capture(adapter, spec, capture, conf.model, conf.min_confidence)
    metric = capture.metric if in_capture_frame else spec.metric
    if not in_capture_frame:
        # The bundle's gravity is in the capture's world frame, not the model's.
        if conf.gravity == "bundle":
            raise CaptureError(
                f"{capture.path}: geometry.gravity='bundle' needs the prediction in the capture's own frame "
                "(a capture with poses and geometry.model.use_capture_poses = true); use 'auto' to estimate it"
            )
        capture = replace(capture, gravity=None)
    if not metric and info["scale_prior"] is None:
        conf = conf.model_copy(
            update={"min_depth_m": 0.0, "max_depth_m": float("inf")}
        )  # metre limits mean nothing here
    info["weights"] = geometry_backends.weights_for(conf)
    info["licence"] = spec.licence
    # Which world frame the points and cameras are in: the capture's own (its poses) or the model's.
    info["frame"] = "capture" if in_capture_frame else "model"
    geo = from_depth(
        capture,
        pred.depth,
        pred.intrinsics,
        pred.cam_to_world,
        conf,
        confidence=pred.confidence,
        metric=metric,
        backend=conf.backend,
    )
    geo.info = info
    return geo


def from_depth(
    capture: Capture,
    depths: np.ndarray,
    intrinsics: np.ndarray,
    cam_to_world: np.ndarray,
    conf: GeometryConfig,
    confidence: np.ndarray | None,
    metric: bool,
    backend: str,
) -> Geometry:
    """Back-project per-frame depth into one world cloud with its 2D-3D index.

    depths: (F, H, W) metres (0 = none); intrinsics: (F, 3, 3); cam_to_world: (F, 4, 4) OpenCV;
    confidence: optional (F, H, W), pixels below ``conf.min_confidence`` are dropped.
    """
    n_frames, height, width = depths.shape
    valid = (depths > conf.min_depth_m) & (depths <= conf.max_depth_m) & np.isfinite(depths)
    if confidence is not None:
        valid &= confidence >= conf.min_confidence
    flat = np.flatnonzero(valid.reshape(-1))  # frame-major flat pixel ids
    if flat.size == 0:
        raise CaptureError(f"{capture.path}: no pixel has a usable depth (all depths 0 or beyond range)")
    frame = (flat // (height * width)).astype(np.int32)
    pixel = (flat % (height * width)).astype(np.int32)
    points = backproject(depths.reshape(-1)[flat], pixel % width, pixel // width, frame, intrinsics, cam_to_world)
    pixel_to_point = np.full(n_frames * height * width, -1, np.int32)
    pixel_to_point[flat] = np.arange(flat.size, dtype=np.int32)
    colors = capture.images.reshape(-1, 3)[flat]
    conf_values = (
        np.ones(flat.size, np.float32) if confidence is None else confidence.reshape(-1)[flat].astype(np.float32)
    )
    point_to_down, down_points, down_colors, down_counts = voxel_downsample(points, colors, conf.down_voxel_m)
    up, up_source = up_axis(capture.gravity, down_points, cam_to_world, conf.gravity, str(capture.path))
    return Geometry(
        points=points,
        colors=colors,
        confidence=conf_values,
        point_frame=frame,
        point_pixel=pixel,
        pixel_to_point=pixel_to_point,
        point_to_down=point_to_down,
        down_points=down_points,
        down_colors=down_colors,
        down_counts=down_counts,
        intrinsics=np.asarray(intrinsics, np.float64),
        cam_to_world=np.asarray(cam_to_world, np.float64),
        up=up,
        floor_height=floor_height(down_points, up),
        image_size=(height, width),
        n_frames=n_frames,
        down_voxel=conf.down_voxel_m,
        up_source=up_source,
        metric=metric,
        backend=backend,
    )


def backproject(
    depth: np.ndarray, u: np.ndarray, v: np.ndarray, frame: np.ndarray, intrinsics: np.ndarray, cam_to_world: np.ndarray
) -> np.ndarray:
    """World points (N, 3) float32 of pixels (u, v) in ``frame`` with z-depth ``depth`` (N,).

    The ray of pixel (u, v) passes through (u + 0.5, v + 0.5): pixel centres, nerfstudio's
    convention. Works frame by frame (a loop over frames, vectorised over pixels) so no
    per-point copy of K or of the pose is ever made.
    """
    order = None if np.all(frame[1:] >= frame[:-1]) else np.argsort(frame, kind="stable")
    if order is not None:
        depth, u, v, frame = depth[order], u[order], v[order], frame[order]
    out = np.empty((len(depth), 3), np.float32)
    cuts = np.flatnonzero(np.diff(frame)) + 1
    for start, stop in zip(np.r_[0, cuts], np.r_[cuts, len(depth)]):
        if start == stop:
            continue
        f = int(frame[start])
        K, T = intrinsics[f], cam_to_world[f]
        d = depth[start:stop].astype(np.float32)
        cam = np.empty((stop - start, 3), np.float32)
        cam[:, 0] = (u[start:stop] + 0.5 - K[0, 2]) / K[0, 0] * d
        cam[:, 1] = (v[start:stop] + 0.5 - K[1, 2]) / K[1, 1] * d
        cam[:, 2] = d
        out[start:stop] = cam @ T[:3, :3].T.astype(np.float32) + T[:3, 3].astype(np.float32)
    if order is not None:
        restored = np.empty_like(out)
        restored[order] = out
        out = restored
    return out


def voxel_keys(points: np.ndarray, voxel: float) -> np.ndarray:
    """(N,) int64 key of each point's voxel on the fixed grid ``floor(x / voxel)``.

    Keys do not depend on which points are passed, so subsets of one cloud share voxels.
    """
    grid = np.floor(points / voxel).astype(np.int64) + (1 << 20)
    if len(grid) and (grid.min() < 0 or grid.max() >= 1 << 21):
        raise ValueError(f"points lie beyond ±{(1 << 20) * voxel:.0f} m of the origin at voxel {voxel} m")
    return (grid[:, 0] << 42) | (grid[:, 1] << 21) | grid[:, 2]


def voxel_downsample(points: np.ndarray, colors: np.ndarray, voxel: float):
    """Voxel-grid downsampling that keeps the index.

    Returns point_to_down (N,) int32, down_points (Q, 3) float32 centroids, down_colors (Q, 3)
    uint8 mean colours, down_counts (Q,) int32.
    """
    _, inverse, counts = np.unique(voxel_keys(points, voxel), return_inverse=True, return_counts=True)
    inverse = inverse.astype(np.int32)
    down = _cell_means(points, inverse, counts).astype(np.float32)
    down_colors = np.clip(np.round(_cell_means(colors, inverse, counts)), 0, 255).astype(np.uint8)
    return inverse, down, down_colors, counts.astype(np.int32)


def voxel_centroids(points: np.ndarray, voxel: float) -> np.ndarray:
    """(M, 3) float64 centroids of the occupied ``voxel`` cells of ``points`` (sorted by cell)."""
    points = np.asarray(points, np.float64).reshape(-1, 3)
    if len(points) == 0:
        return points
    _, inverse, counts = np.unique(voxel_keys(points, voxel), return_inverse=True, return_counts=True)
    return _cell_means(points, inverse.ravel(), counts)


def _cell_means(values: np.ndarray, inverse: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """(Q, 3) float64 mean of ``values`` (N, 3) per cell ``inverse`` (N,)."""
    q = counts.size
    sums = np.stack([np.bincount(inverse, weights=values[:, i], minlength=q) for i in range(3)], axis=1)
    return sums / counts[:, None]
