"""Small builders shared by the unit tests (no rendering)."""

from __future__ import annotations

import numpy as np

from prose.stages.geometry import Geometry
from prose.stages.segmentation import Segmentation


def box_surface(center, size, spacing=0.02, rng=None) -> np.ndarray:
    """Points on the surface of an axis-aligned box, about ``spacing`` apart, (n, 3) float32."""
    center, size = np.asarray(center, float), np.asarray(size, float)
    faces = []
    for axis in range(3):
        a, b = [i for i in range(3) if i != axis]
        ua = np.arange(-size[a] / 2, size[a] / 2 + 1e-9, spacing)
        ub = np.arange(-size[b] / 2, size[b] / 2 + 1e-9, spacing)
        ga, gb = np.meshgrid(ua, ub, indexing="ij")
        for sign in (-1, 1):
            p = np.zeros((ga.size, 3))
            p[:, a], p[:, b], p[:, axis] = ga.ravel(), gb.ravel(), sign * size[axis] / 2
            faces.append(p)
    pts = np.concatenate(faces) + center
    if rng is not None:
        pts += rng.normal(0, 0.002, pts.shape)
    return pts.astype(np.float32)


def geometry_from_points(
    points: np.ndarray, n_frames: int, colors: np.ndarray | None = None, up=(0.0, 0.0, 1.0), voxel: float = 0.02
) -> Geometry:
    """A Geometry whose every frame is one row of pixels, pixel i seeing downsampled point i.

    Lets a test paint per-frame label maps directly onto known 3D points.
    """
    q = len(points)
    if colors is None:
        colors = np.full((q, 3), 128, np.uint8)
    pix = np.tile(np.arange(q, dtype=np.int32), (n_frames, 1, 1))
    return Geometry(
        pixel_down=pix,
        pixel_depth=np.ones(pix.shape, np.float32),
        down_points=points.astype(np.float32),
        down_colors=colors,
        down_counts=np.full(q, n_frames, np.int32),
        intrinsics=np.tile(np.eye(3), (n_frames, 1, 1)),
        cam_to_world=np.tile(np.eye(4), (n_frames, 1, 1)),
        up=np.asarray(up, float),
        floor_height=0.0,
        image_size=(1, q),
        n_frames=n_frames,
        down_voxel=voxel,
        pixel_stride=1,
        n_points=q * n_frames,
        up_source="bundle",
        metric=True,
        backend="test",
    )


def segmentation_from_rows(rows: list[np.ndarray], names: dict[int, str] | None = None) -> Segmentation:
    """Label maps from one (Q,) int row per frame."""
    maps = np.stack(rows).astype(np.int32)[:, None, :]
    ids = sorted(int(i) for i in np.unique(maps) if i >= 0)
    names = names or {i: f"thing{i}" for i in ids}
    return Segmentation(maps, {i: names.get(i, "object") for i in ids}, {i: 1.0 for i in ids}, "test")


def marked_scene(objects, n_frames: int = 2, size=(96, 128)):
    """A tiny capture for rendering and matching tests, without any geometry.

    ``objects``: list of (height_m, rgb uint8 triple, (w_px, h_px)); node i is a filled
    rectangle of that colour in frame ``i % n_frames`` (its best frame), laid out left to right.
    Returns (images (F, H, W, 3) uint8, label_maps (F, H, W) int32 node ids, SceneGraph).
    """
    from types import SimpleNamespace

    from prose.stages.scene_graph import OBB, Node, SceneGraph

    h, w = size
    images = np.full((n_frames, h, w, 3), 200, np.uint8)
    labels = np.full((n_frames, h, w), -1, np.int32)
    nodes, cursor = [], [4] * n_frames
    for i, (height, rgb, (bw, bh)) in enumerate(objects):
        f = i % n_frames
        x0, y0 = cursor[f], h // 2 - bh // 2
        cursor[f] += bw + 4
        images[f, y0 : y0 + bh, x0 : x0 + bw] = rgb
        labels[f, y0 : y0 + bh, x0 : x0 + bw] = i
        extent = np.array([bw, bh, bw]) / 100.0
        centroid = np.array([x0 / 50.0, 0.0, height])
        nodes.append(
            Node(
                i,
                f"thing{i}",
                centroid,
                OBB(centroid, np.eye(3), extent),
                bw * bh,
                [f],
                f,
                float(height),
                np.asarray(rgb, float) / 255.0,
            )
        )
    graph = SceneGraph(nodes, [], np.array([0.0, 0.0, 1.0]), 0.0)
    parsed = SimpleNamespace(
        capture=SimpleNamespace(images=images, masks=None, path="toy"),
        fusion=SimpleNamespace(label_maps=labels, graph=graph),
        geometry=SimpleNamespace(to_grid=lambda maps: maps, pixel_stride=1),  # a pixel grid of stride 1
    )
    return images, labels, graph, parsed


def grid_points(geo: Geometry) -> np.ndarray:
    """(F, Hg, Wg, 3) world points of every grid pixel of ``geo`` (NaN where none)."""
    return np.stack([geo.pixel_points(f) for f in range(geo.n_frames)])
