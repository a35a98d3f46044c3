"""Stage 3, instance segmentation (method.md §3): per-frame instance label maps of one capture.

Backends:
- ``geometric`` (no weights, class-agnostic): the large planar structure (floor, walls, ceiling)
  is removed from the downsampled cloud, the rest is split into connected components, and the
  components are projected back into every frame through the 2D-3D index (label maps on the
  geometry's pixel grid, :attr:`prose.stages.geometry.Geometry.pixel_down`). Instances are named
  ``"<colour> object"``.
- ``provided``: label maps shipped with the capture (``masks/`` + ``instances.json``).
- ``sam3``: each object name of the listing stage is a text prompt of SAM 3's video model
  (``prose.models.sam3``), run over windows of consecutive frames; ids are carried from window to
  window by mask IoU on the frames they share (``prose.stages.tracking``).

All produce a :class:`Segmentation`; fusion consumes it unchanged. Where several masks claim a
pixel, the smallest mask wins (method.md §3, :func:`prose.stages.tracking.label_map`). Artifact:
``segmentation.npz`` (``label_maps``) + ``segmentation.json`` (instances, backend, info).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from prose.config import Sam3SegmentationConfig, SegmentationConfig
from prose.io.artifacts import read_npz, write_json, write_npz
from prose.io.capture import Capture, CaptureError
from prose.models import sam3 as sam3_model
from prose.stages.geometry import Geometry
from prose.stages.tracking import SegmentationError, track_in_windows

SCHEMA_VERSION = 1


@dataclass
class Segmentation:
    """label_maps: raw instance id per pixel, -1 = none (ids are this stage's own; fusion assigns
    the canonical node ids): (F, H, W) int32 from ``sam3``; on the geometry's pixel grid
    (F, Hg, Wg) from ``provided`` (int32; (F, H, W) when no geometry is given) and ``geometric``
    (:func:`label_dtype`). names / scores: per raw instance id."""

    label_maps: np.ndarray
    names: dict[int, str]
    scores: dict[int, float]
    backend: str
    info: dict = field(default_factory=dict)

    def to_json(self) -> dict:
        return {
            "schema_version": SCHEMA_VERSION,
            "backend": self.backend,
            "instances": [
                {"id": int(i), "name": self.names[i], "score": round(float(self.scores.get(i, 1.0)), 5)}
                for i in sorted(self.names)
            ],
            "info": self.info,
        }

    def save(self, directory: str | Path) -> None:
        directory = Path(directory)
        write_npz(directory / "segmentation.npz", compress=True, label_maps=self.label_maps)
        write_json(directory / "segmentation.json", self.to_json())

    @classmethod
    def load(cls, directory: str | Path) -> Segmentation:
        directory = Path(directory)
        doc = json.loads((directory / "segmentation.json").read_text())
        names = {int(d["id"]): d["name"] for d in doc["instances"]}
        scores = {int(d["id"]): float(d["score"]) for d in doc["instances"]}
        return cls(
            read_npz(directory / "segmentation.npz")["label_maps"], names, scores, doc["backend"], doc.get("info", {})
        )


def check(path: str, has_masks: bool, conf: SegmentationConfig, models: bool = True) -> None:
    """Refuse, before any stage runs, a capture the configured backend cannot segment, and
    (``models``) a ``sam3`` set-up that cannot run here (packages, weights, GPU: ConfigError
    naming the setting; the service checks those on the worker that loads the model)."""
    if conf.backend == "provided" and not has_masks:
        raise _no_masks(path)
    if models and conf.backend == "sam3":
        sam3_model.check(conf.sam3)


def run(
    conf: SegmentationConfig, capture: Capture, geometry: Geometry | None, names: Sequence[str] | None = None
) -> Segmentation:
    """Segment one capture with the configured backend; ``names`` (the listing stage's object
    names) are the text prompts of ``sam3`` and are ignored by the other backends."""
    if conf.backend == "provided":
        if capture.masks is None:
            raise _no_masks(capture.path)
        # On the geometry's pixel grid, where fusion reads them (read a frame at a time).
        maps = np.asarray(capture.masks if geometry is None else geometry.to_grid(capture.masks), np.int32)
        present = [int(i) for i in np.unique(maps) if i >= 0]
        shipped = {i: capture.instance_names.get(i, "object") for i in present}
        return Segmentation(maps, shipped, {i: 1.0 for i in shipped}, "provided")
    if conf.backend == "sam3":
        return sam3(conf.sam3, capture, names)
    if geometry is None:
        raise ValueError(f"segmentation.backend={conf.backend!r} segments the geometry stage's cloud; none was given")
    return geometric(conf, geometry)


def _no_masks(path: str) -> CaptureError:
    return CaptureError(
        f"{path}: segmentation.backend='provided' but the capture ships no masks/ "
        "(frames[].mask_path and instances.json)"
    )


# --------------------------------------------------------------------------- geometric backend


def geometric(conf: SegmentationConfig, geometry: Geometry) -> Segmentation:
    """Class-agnostic segmentation of the downsampled cloud, projected to per-frame label maps."""
    pts = geometry.down_points
    noise = geometry.noise_scale
    structural, planes = structural_mask(pts, geometry.down_voxel, conf, noise)
    labels = np.full(len(pts), -1, np.int32)
    keep = np.flatnonzero(~structural)
    comp = connected_components(pts[keep], conf.cluster_voxel_m, conf.min_cell_points)
    keep, comp = keep[comp >= 0], comp[comp >= 0]
    counts = np.bincount(comp) if comp.size else np.zeros(0, np.int64)
    # Instance ids by decreasing size, so the largest object is 0 in every run.
    order = np.argsort(-counts, kind="stable")
    order = order[counts[order] >= conf.min_instance_points]
    remap = np.full(counts.size, -1, np.int32)
    remap[order] = np.arange(order.size, dtype=np.int32)
    labels[keep] = remap[comp]
    pix = geometry.pixel_down
    dtype = label_dtype(order.size)
    maps = np.append(labels.astype(dtype), dtype.type(-1))[pix]  # on the pixel grid; pix -1 reads the -1 appended
    colors = mean_colors(labels, geometry.down_colors, order.size)
    names = {i: f"{color_name(colors[i])} object" for i in range(order.size)}
    info = {
        "planes": planes,
        "structural_points": int(structural.sum()),
        "instances": int(order.size),
        "noise_scale": noise,
    }
    return Segmentation(maps, names, {i: 1.0 for i in names}, "geometric", info)


def label_dtype(n_ids: int) -> np.dtype:
    """The type of label maps holding ids 0 .. n_ids - 1 and -1: int16 while they fit (half the
    memory of a long capture's maps), else int32."""
    return np.dtype(np.int16 if n_ids < np.iinfo(np.int16).max else np.int32)


def structural_mask(
    points: np.ndarray, voxel: float, conf: SegmentationConfig, noise: float = 1.0
) -> tuple[np.ndarray, list[dict]]:
    """Points of the room's boundary (floor, walls, ceiling): (Q,) bool, and each plane found.

    Planes come out of a sequential RANSAC, largest first. A plane is structure when it is large
    and bounds the capture: almost no point lies more than ``boundary_tolerance_m`` behind it.
    Structure is then everything behind it or less than ``boundary_tolerance_m`` in front of it.
    A table top, a shelf side or a wardrobe front has the room on both sides and stays an object
    (it still leaves the search pool, so smaller planes can be found).

    ``noise`` (:attr:`Geometry.noise_scale`, 1 at the defaults' depth noise) widens what noise
    widens: the plane's inlier slab and how far behind a wall noisy points scatter (the "beyond"
    test). The structure band in front of a boundary is not scaled: at 4x noise it would reach
    40 cm and take everything standing on the floor; it only never falls below the inlier slab.
    """
    distance = conf.plane_distance_m * noise
    beyond_tolerance = conf.boundary_tolerance_m * noise
    band = max(conf.boundary_tolerance_m, distance) if noise != 1.0 else conf.boundary_tolerance_m
    rng = np.random.default_rng(conf.seed)
    structural = np.zeros(len(points), bool)
    pool = np.arange(len(points))
    planes: list[dict] = []
    min_inliers = max(int(conf.min_plane_area_m2 / voxel**2), 50)
    for _ in range(conf.max_planes):
        if pool.size < min_inliers:
            break
        candidates = points[pool]
        normal, offset = fit_plane_ransac(candidates, distance, conf.plane_iterations, rng)
        in_plane = np.abs(candidates @ normal - offset) <= distance
        inl = pool[in_plane]
        if inl.size < min_inliers:
            break
        side = points @ normal - offset
        below, above = (side < -beyond_tolerance).mean(), (side > beyond_tolerance).mean()
        behind = min(below, above)
        kind = "boundary" if behind <= conf.boundary_outlier_frac else "object"
        planes.append(
            {
                "normal": np.round(normal, 4).tolist(),
                "offset": round(float(offset), 4),
                "n_points": int(inl.size),
                "beyond_fraction": round(float(behind), 5),
                "kind": kind,
            }
        )
        if kind == "boundary":
            # Everything beyond the plane and within the band in front of it is structure: noisy
            # far-range depth turns a wall into a slab several centimetres thick.
            inward = side if below <= above else -side
            structural |= inward <= band
        pool = pool[~in_plane]  # pool stays sorted, as setdiff1d would leave it
    return structural, planes


def fit_plane_ransac(
    points: np.ndarray, threshold: float, iterations: int, rng: np.random.Generator, max_score_points: int = 20_000
) -> tuple[np.ndarray, float]:
    """Dominant plane n·x = d of ``points`` (n unit): seeded, vectorised RANSAC scored on a
    subsample, then a least-squares refit on the inliers of the whole set."""
    sample = (
        points if len(points) <= max_score_points else points[rng.choice(len(points), max_score_points, replace=False)]
    )
    tri = sample[rng.integers(0, len(sample), size=(iterations, 3))].astype(np.float64)
    normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    norm = np.linalg.norm(normals, axis=1)
    ok = norm > 1e-9
    normals, tri = normals[ok] / norm[ok, None], tri[ok]
    offsets = np.einsum("ij,ij->i", normals, tri[:, 0])
    best = _best_plane(normals, offsets, sample, threshold)
    normal, offset = normals[best], offsets[best]
    inliers = points[np.abs(points @ normal - offset) <= threshold].astype(np.float64)
    if len(inliers) >= 3:
        centre = inliers.mean(axis=0)
        normal = np.linalg.svd(inliers - centre, full_matrices=False)[2][-1]
        offset = float(normal @ centre)
    return normal, float(offset)


_PRE_POINTS = 2048  # preemptive scoring: every hypothesis on this many evenly strided points first,
_PRE_KEEP, _PRE_MIN = 0.1, 32  # then this share of them (at least _PRE_MIN) on the whole sample


def _best_plane(normals: np.ndarray, offsets: np.ndarray, points: np.ndarray, threshold: float) -> int:
    """Index of the hypothesis with most inliers among ``points``, scored preemptively (Nistér's
    preemptive RANSAC): all hypotheses on :data:`_PRE_POINTS` evenly strided points, then the
    best tenth on all of them. A plane with the most inliers also has a large count on an even
    subsample, so the winner is the same unless two planes are within the subsample's noise of
    each other (then either is a good plane); it costs a fifth of scoring everything on all points."""
    keep = max(_PRE_MIN, int(len(normals) * _PRE_KEEP))
    if len(points) <= 2 * _PRE_POINTS or len(normals) <= keep:
        return int(np.argmax(_inlier_counts(normals, offsets, points, threshold)))
    pre = _inlier_counts(normals, offsets, points[:: len(points) // _PRE_POINTS], threshold)
    top = np.sort(np.argsort(-pre, kind="stable")[:keep])
    return int(top[np.argmax(_inlier_counts(normals[top], offsets[top], points, threshold))])


def _inlier_counts(normals: np.ndarray, offsets: np.ndarray, points: np.ndarray, threshold: float) -> np.ndarray:
    """(H,) number of ``points`` within ``threshold`` of each plane (normals (H, 3), offsets (H,)).

    Blocks of points bound the (hypotheses x points) matrix; the blocks run along the points so
    the count is a contiguous row sum, and the buffers are reused (measured 1.5x faster than
    blocks of hypotheses; the distances are the same products, so the counts are identical).
    """
    block = 2048
    counts = np.zeros(len(normals), np.int64)
    columns = np.ascontiguousarray(points.T, np.float64)
    dist = np.empty((len(normals), block))
    near = np.empty((len(normals), block), bool)
    for start in range(0, columns.shape[1], block):
        part = columns[:, start : start + block]
        d = np.matmul(normals, part, out=dist[:, : part.shape[1]])
        np.subtract(d, offsets[:, None], out=d)
        np.abs(d, out=d)
        hit = np.less_equal(d, threshold, out=near[:, : part.shape[1]])
        counts += np.count_nonzero(hit, axis=1)
    return counts


def connected_components(points: np.ndarray, cell: float, min_cell_points: int = 1) -> np.ndarray:
    """(N,) int32 component id of each point: 26-connected cells of a ``cell`` grid holding at
    least ``min_cell_points`` points; points of sparser cells get -1.

    Depth noise grows with range and scatters far surfaces into a thin haze of isolated points;
    requiring a few points per cell keeps that haze from bridging separate objects.
    """
    from scipy import ndimage

    if len(points) == 0:
        return np.zeros(0, np.int32)
    grid = np.floor((points - points.min(axis=0)) / cell).astype(np.int64)
    shape = grid.max(axis=0) + 1
    flat = np.ravel_multi_index(grid.T, shape)
    occ = (np.bincount(flat, minlength=int(np.prod(shape))) >= min_cell_points).reshape(shape)
    lab, _ = ndimage.label(occ, structure=np.ones((3, 3, 3), bool))
    return (lab.reshape(-1)[flat] - 1).astype(np.int32)


def mean_colors(labels: np.ndarray, colors: np.ndarray, n: int) -> np.ndarray:
    """(n, 3) mean RGB in [0, 1] of the points of each label 0..n-1."""
    sel = labels >= 0
    cnt = np.maximum(np.bincount(labels[sel], minlength=n), 1)
    return (
        np.stack([np.bincount(labels[sel], weights=colors[sel, i] / 255.0, minlength=n) for i in range(3)], 1)
        / cnt[:, None]
    )


_HUES = [
    (15, "red"),
    (40, "orange"),
    (70, "yellow"),
    (165, "green"),
    (195, "cyan"),
    (255, "blue"),
    (290, "purple"),
    (335, "pink"),
    (360, "red"),
]
#: Every word :func:`color_name` returns (the geometric segmentation names a node "*word* object").
COLOR_WORDS = frozenset({"black", "white", "gray", "brown", *(name for _, name in _HUES)})


def color_name(rgb: np.ndarray) -> str:
    """A basic colour word for an RGB triple in [0, 1] (names nodes when no VLM does)."""
    r, g, b = (float(x) for x in rgb)
    mx, mn = max(r, g, b), min(r, g, b)
    sat = 0.0 if mx <= 0 else (mx - mn) / mx
    if mx < 0.2:
        return "black"
    if sat < 0.18:
        return "white" if mx > 0.8 else "gray"
    if mx == r:
        hue = (60 * (g - b) / (mx - mn)) % 360
    elif mx == g:
        hue = 60 * (b - r) / (mx - mn) + 120
    else:
        hue = 60 * (r - g) / (mx - mn) + 240
    if 15 <= hue < 45 and mx < 0.65:
        return "brown"
    return next(name for edge, name in _HUES if hue < edge)


# --------------------------------------------------------------------------- sam3 backend


def prompt_names(names: Sequence[str] | None) -> list[str]:
    """The text prompts: names stripped, empty ones dropped, duplicates removed (first kept)."""
    prompts = list(dict.fromkeys(n.strip() for n in (names or []) if n and n.strip()))
    if not prompts:
        raise SegmentationError(
            "segmentation.backend='sam3' prompts SAM 3 with the object names of the listing stage, and "
            "got none: run the listing stage first (if it ran, its VLM returned no usable names), or "
            "use segmentation.backend='geometric'"
        )
    return prompts


def sam3(conf: Sam3SegmentationConfig, capture: Capture, names: Sequence[str] | None) -> Segmentation:
    """SAM 3 over the capture's RGB frames, one window at a time (see
    :func:`prose.stages.tracking.track_in_windows`)."""
    prompts = prompt_names(names)
    model = sam3_model.load(conf)  # fails here, before the first frame, on weights / device / packages
    maps, inst_names, scores, info = track_in_windows(
        lambda start, end: model.segment(capture.images[start:end], prompts),
        capture.images.shape[0],
        capture.image_size,
        conf.window_frames,
        conf.window_overlap,
        conf.link_iou,
    )
    info.update(prompts=prompts, model=conf.model, **model.describe())
    return Segmentation(maps, inst_names, scores, "sam3", info)
