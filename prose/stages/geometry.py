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
from prose.io.frames import Frames
from prose.models import geometry_backends
from prose.models.base import Prediction
from prose.models.reconstruction import camera_height_scale, predict_capture
from prose.stages import depth_noise
from prose.stages.voxels import VoxelAccumulator

SCHEMA_VERSION = 2  # 2: the 2D-3D index on a pixel grid, no full-resolution cloud


@dataclass
class Geometry:
    """The geometry artifact of one capture.

    Pixels are sampled on a grid of stride ``s = pixel_stride``: grid cell (i, j) of a frame is
    image pixel (row ``s i + s // 2``, column ``s j + s // 2``) and stands for the s x s block
    of pixels from (s i, s j) (:meth:`to_grid`, :meth:`from_grid`, :meth:`cell_of_pixel`).
    Every later per-pixel map (segmentation and fusion label maps) lives on this grid.

    pixel_down:     (F, Hg, Wg) int32 voxel of each sampled pixel in the downsampled cloud, -1
                    where its depth is unusable: the 2D-3D index.
    pixel_depth:    (F, Hg, Wg) float32 z-depth of each sampled pixel (OpenCV camera, geometry
                    units), 0 where unusable.
    down_points:    (Q, 3) float32 voxel centroids (``down_voxel`` grid), world frame.
    down_colors:    (Q, 3) uint8 mean colour per voxel.
    down_counts:    (Q,) int32 number of sampled pixels per voxel.
    intrinsics:     (F, 3, 3) float64; cam_to_world: (F, 4, 4) float64, OpenCV axes.
    up:             (3,) float64 unit vector opposite to gravity, world frame.
    floor_height:   float, height of the floor along ``up`` (``up · x`` of floor points).
    n_points:       number of sampled pixels back-projected (``pixel_down >= 0``).
    info:           backend details; ``capture_scale`` (rgbd, non-metric bundle): every length
                    here is the capture's own times this factor (:attr:`capture_scale`).
    """

    pixel_down: np.ndarray
    pixel_depth: np.ndarray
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
    pixel_stride: int
    n_points: int
    up_source: str
    metric: bool
    backend: str
    info: dict = field(default_factory=dict)  # model backends: windows, alignments, scale prior; rgbd: capture_scale

    _SCALARS = (
        "floor_height",
        "image_size",
        "n_frames",
        "down_voxel",
        "pixel_stride",
        "n_points",
        "up_source",
        "metric",
        "backend",
        "info",
    )

    @property
    def noise_scale(self) -> float:
        """Factor on the metre thresholds for this capture's depth noise (:mod:`prose.stages.depth_noise`):
        1 unless the rgbd backend measured noise well above the defaults' (``info["depth_noise"]``)."""
        return float(self.info.get("depth_noise", {}).get("scale", 1.0))

    @property
    def capture_scale(self) -> float:
        """Geometry units per unit of the capture's own frame: 1 unless the rgbd backend applied
        the camera-height prior to a non-metric bundle (points = capture-frame points x this)."""
        return float(self.info.get("capture_scale", 1.0))

    @property
    def grid_size(self) -> tuple[int, int]:
        """(Hg, Wg): rows and columns of the pixel grid."""
        return grid_size(self.image_size, self.pixel_stride)

    def pixel_to_down(self) -> np.ndarray:
        """(F * Hg * Wg,) int32 downsampled point of each grid pixel (frame-major), -1 where none."""
        return self.pixel_down.reshape(-1)

    def to_grid(self, maps: Frames) -> np.ndarray:
        """Per-pixel maps (F, H, W, ...) sampled on the grid: (F, Hg, Wg, ...), a view (of a
        :class:`~prose.io.frames.FrameStack`: the grid pixels read frame by frame)."""
        return to_grid(maps, self.pixel_stride)

    def from_grid(self, maps: np.ndarray) -> np.ndarray:
        """Grid maps (F, Hg, Wg) back at image size (F, H, W): each pixel takes its block's cell."""
        return from_grid(maps, self.pixel_stride, self.image_size)

    def cell_of_pixel(self, row: np.ndarray, col: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Grid cell (i, j) of image pixels (row, col), integer arrays inside the image."""
        hg, wg = self.grid_size
        s = self.pixel_stride
        return np.minimum(row // s, hg - 1), np.minimum(col // s, wg - 1)

    def pixel_points(self, frame: int) -> np.ndarray:
        """(Hg, Wg, 3) float32 world points of frame ``frame``'s grid pixels, NaN where none."""
        hg, wg = self.grid_size
        s, o = self.pixel_stride, self.pixel_stride // 2
        out = np.full((hg * wg, 3), np.nan, np.float32)
        depth = self.pixel_depth[frame].reshape(-1)
        idx = np.flatnonzero(depth > 0)
        out[idx] = _frame_points(
            depth[idx], s * (idx % wg) + o, s * (idx // wg) + o, self.intrinsics[frame], self.cam_to_world[frame]
        )
        return out.reshape(hg, wg, 3)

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
        version = meta.pop("schema_version", None)
        if version != SCHEMA_VERSION:
            raise ValueError(
                f"{directory}: geometry artifact schema {version}, this code reads {SCHEMA_VERSION}; "
                "rerun the geometry stage"
            )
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
    prior, factor = None, 1.0
    if not capture.metric and conf.model.camera_height_m is not None:
        factor, prior = depth_scale_prior(capture, conf)
        cam_to_world = np.array(cam_to_world, np.float64)
        cam_to_world[:, :3, 3] *= factor
    geo = from_depth(
        capture,
        depths,
        intrinsics,
        cam_to_world,
        conf,
        confidence=None,
        metric=capture.metric,
        backend="rgbd",
        depth_factor=factor,
    )
    if prior is not None:
        geo.info = {"scale_prior": prior, "capture_scale": float(prior["factor"])}
    if conf.noise_adaptive:
        noise = depth_noise.measure(depths, conf.min_depth_m, conf.max_depth_m, scale=factor)
        noise["scale"] = depth_noise.noise_scale(noise["k"], conf.noise_reference_k, conf.noise_tolerance)
        geo.info["depth_noise"] = noise
    return geo


def depth_scale_prior(capture: Capture, conf: GeometryConfig) -> tuple[float, dict]:
    """Factor (geometry units per capture unit) that puts the median camera height of a
    non-metric RGB-D capture at ``conf.model.camera_height_m`` above its floor, and the report
    of :func:`prose.models.reconstruction.camera_height_scale`. The bundle's gravity gives up
    when present (and ``conf.gravity`` is not 'estimate'); otherwise it is estimated
    (:func:`prose.gravity.up_axis`)."""
    if conf.model.camera_height_m is None:
        raise ValueError("depth_scale_prior needs geometry.model.camera_height_m (it is null)")
    frames, intrinsics, cam_to_world = _rgbd(capture)
    depths = np.asarray(frames)  # every frame (a non-metric capture's prior reads them all at once)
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


def _rgbd(capture: Capture) -> tuple[Frames, np.ndarray, np.ndarray]:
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
    depths: Frames,
    intrinsics: np.ndarray,
    cam_to_world: np.ndarray,
    conf: GeometryConfig,
    confidence: np.ndarray | None,
    metric: bool,
    backend: str,
    depth_factor: float = 1.0,
) -> Geometry:
    """Back-project per-frame depth on the pixel grid into one downsampled world cloud with its
    2D-3D index.

    depths: (F, H, W) metres (0 = none); intrinsics: (F, 3, 3); cam_to_world: (F, 4, 4) OpenCV;
    confidence: optional (F, H, W), pixels below ``conf.min_confidence`` are dropped;
    ``depth_factor`` multiplies every depth (a non-metric capture's scale prior) as it is read.
    Frames go into a :class:`~prose.stages.voxels.VoxelAccumulator` a chunk at a time, so no
    full-resolution cloud is ever held: memory grows with the grid maps (8 bytes per grid pixel)
    and the voxels, and each chunk's temporaries stay small.
    """
    n_frames, height, width = depths.shape
    pixel_down, pixel_depth, voxels = _grid_voxels(
        capture, depths, intrinsics, cam_to_world, conf, confidence, depth_factor
    )
    if voxels.n_voxels == 0:
        raise CaptureError(f"{capture.path}: no pixel has a usable depth (all depths 0 or beyond range)")
    table, down_points, down_colors, down_counts = voxels.finish()
    n_points = 0
    for start in range(0, n_frames, _CHUNK_FRAMES):  # provisional -> final ids, a chunk at a time
        window = pixel_down[start : start + _CHUNK_FRAMES]
        used = window >= 0
        window[used] = table[window[used]]
        n_points += int(used.sum())
    up, up_source = up_axis(capture.gravity, down_points, cam_to_world, conf.gravity, str(capture.path))
    return Geometry(
        pixel_down=pixel_down,
        pixel_depth=pixel_depth,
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
        pixel_stride=conf.pixel_stride,
        n_points=n_points,
        up_source=up_source,
        metric=metric,
        backend=backend,
    )


def _grid_voxels(
    capture: Capture,
    depths: Frames,
    intrinsics: np.ndarray,
    cam_to_world: np.ndarray,
    conf: GeometryConfig,
    confidence: np.ndarray | None,
    depth_factor: float = 1.0,
) -> tuple[np.ndarray, np.ndarray, VoxelAccumulator]:
    """The grid pixels' provisional voxel ids (F, Hg, Wg) int32 (-1 none) and depths (F, Hg, Wg)
    float32 (0 none), and the voxel sums they went into, a chunk of frames at a time."""
    n_frames, height, width = depths.shape
    s, o = conf.pixel_stride, conf.pixel_stride // 2
    hg, wg = grid_size((height, width), s)
    pixel_down = np.full((n_frames, hg, wg), -1, np.int32)
    pixel_depth = np.zeros((n_frames, hg, wg), np.float32)
    voxels = VoxelAccumulator(conf.down_voxel_m)
    cell = np.arange(hg * wg)
    grid_u, grid_v = s * (cell % wg) + o, s * (cell // wg) + o  # pixel column and row of each grid cell
    for start in range(0, n_frames, _CHUNK_FRAMES):
        frames = range(start, min(start + _CHUNK_FRAMES, n_frames))
        points, colors, kept = [], [], []
        for f in frames:
            depth = depths[f, o::s, o::s]
            if depth_factor != 1.0:
                depth = depth * np.float32(depth_factor)
            idx = _kept_pixels(depth, None if confidence is None else confidence[f, o::s, o::s], conf)
            d = depth.reshape(-1)[idx]
            pixel_depth[f].reshape(-1)[idx] = d
            u, v = grid_u[idx], grid_v[idx]
            points.append(_frame_points(d, u, v, intrinsics[f], cam_to_world[f]))
            colors.append(np.take(capture.images[f].reshape(-1, 3), v * width + u, axis=0))  # take: 4x indexing
            kept.append(idx)
        ids = voxels.add(np.concatenate(points), np.concatenate(colors))
        ends = np.cumsum([len(k) for k in kept])
        for f, idx, stop in zip(frames, kept, ends):
            pixel_down[f].reshape(-1)[idx] = ids[stop - len(idx) : stop]
    return pixel_down, pixel_depth, voxels


_CHUNK_FRAMES = 8  # frames per voxel-accumulator update (a few hundred thousand points at 640 x 480, stride 2)


def grid_size(image_size: tuple[int, int], stride: int) -> tuple[int, int]:
    """(Hg, Wg) of the pixel grid of stride ``stride`` on images (H, W): the pixels s k + s // 2 inside."""
    o = stride // 2
    return ((image_size[0] - o + stride - 1) // stride, (image_size[1] - o + stride - 1) // stride)


def to_grid(maps: Frames, stride: int) -> np.ndarray:
    """Per-pixel maps (F, H, W, ...) sampled on the grid of stride ``stride``: (F, Hg, Wg, ...), a view
    (of a :class:`~prose.io.frames.FrameStack`: a new array, read frame by frame)."""
    o = stride // 2
    return maps[:, o::stride, o::stride]


def from_grid(maps: np.ndarray, stride: int, image_size: tuple[int, int]) -> np.ndarray:
    """Grid maps (F, Hg, Wg) of stride ``stride`` at image size (F, H, W): each pixel takes the
    cell of its block (:class:`Geometry`)."""
    rows, cols = (np.minimum(np.arange(n) // stride, g - 1) for n, g in zip(image_size, grid_size(image_size, stride)))
    return maps[:, rows][:, :, cols]


def _kept_pixels(depth: np.ndarray, confidence: np.ndarray | None, conf: GeometryConfig) -> np.ndarray:
    """(n,) int64 flat pixel ids of one frame (or grid) whose depth (and confidence) is usable."""
    valid = (depth > conf.min_depth_m) & (depth <= conf.max_depth_m) & np.isfinite(depth)
    if confidence is not None:
        valid &= confidence >= conf.min_confidence
    return np.flatnonzero(valid.reshape(-1))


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
        if start < stop:
            f = int(frame[start])
            out[start:stop] = _frame_points(
                depth[start:stop], u[start:stop], v[start:stop], intrinsics[f], cam_to_world[f]
            )
    if order is not None:
        restored = np.empty_like(out)
        restored[order] = out
        out = restored
    return out


_MATMUL_ROWS = 16384  # BLAS runs a product this small on one thread (see _frame_points)


def _frame_points(depth: np.ndarray, u: np.ndarray, v: np.ndarray, K: np.ndarray, T: np.ndarray) -> np.ndarray:
    """World points (n, 3) float32 of pixels (u, v) of one frame with intrinsics K and pose T.

    The rotation is a BLAS product in blocks of rows: one (n, 3) x (3, 3) product on all points
    lets OpenBLAS spread it over threads whose spin-waiting costs 7x its CPU time on a shared
    machine; blocks run on one thread with the same kernel, so the bits are the same.
    """
    d = depth.astype(np.float32)
    cam = np.empty((len(d), 3), np.float32)
    cam[:, 0] = (u + 0.5 - K[0, 2]) / K[0, 0] * d
    cam[:, 1] = (v + 0.5 - K[1, 2]) / K[1, 1] * d
    cam[:, 2] = d
    rotation = np.ascontiguousarray(T[:3, :3].T, np.float32)
    out = np.empty_like(cam)
    for start in range(0, len(d), _MATMUL_ROWS):
        np.matmul(cam[start : start + _MATMUL_ROWS], rotation, out=out[start : start + _MATMUL_ROWS])
    out += T[:3, 3].astype(np.float32)
    return out
