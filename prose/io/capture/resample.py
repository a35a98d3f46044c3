"""Bringing a frame's layers onto one pinhole pixel grid: depth maps smaller than their image
(nearest or edge-aware, never blending across a depth edge), and the undistortion remap of
images (bilinear), depth, confidence and masks (nearest), all from the continuous input
coordinates each output pixel sees (:func:`prose.io.capture.camera._source_grid`).

Coordinates are continuous pixel coordinates: pixel (u, v) covers [u, u+1) x [v, v+1) and its
centre is (u + 0.5, v + 0.5) (docs/formats.md). Arrays of coordinates broadcast: the identity
grid is a (1, W) row and an (H, 1) column, an undistortion grid two (H, W) arrays.
"""

from __future__ import annotations

from typing import Literal

import numpy as np

#: Edge-aware interpolation: the four depth neighbours must agree within this fraction.
EDGE_TOLERANCE = 0.05

Grid = tuple[np.ndarray, np.ndarray]  # (xs, ys), broadcastable, continuous pixel coordinates


def identity_grid(w: int, h: int) -> Grid:
    """Pixel centres of a (w, h) image, as a broadcastable pair."""
    return (np.arange(w, dtype=np.float64) + 0.5)[None, :], (np.arange(h, dtype=np.float64) + 0.5)[:, None]


def scaled(grid: Grid, factor_x: float, factor_y: float) -> Grid:
    """The same points in the coordinates of an image ``factor`` times the size (same view)."""
    return grid[0] * factor_x, grid[1] * factor_y


def sample_nearest(layer: np.ndarray, grid: Grid, fill: float | int = 0) -> np.ndarray:
    """``layer`` (H, W[, C]) at the pixel containing each point; ``fill`` outside the image."""
    h, w = layer.shape[:2]
    xs, ys = grid
    ix, iy = np.floor(xs).astype(np.intp), np.floor(ys).astype(np.intp)
    inside = (ix >= 0) & (ix < w) & (iy >= 0) & (iy < h)
    out = layer[np.clip(iy, 0, h - 1), np.clip(ix, 0, w - 1)]
    if not inside.all():
        out = np.where(inside[..., None] if layer.ndim == 3 else inside, out, fill).astype(layer.dtype)
    return out


def _taps(grid: Grid, w: int, h: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Bilinear neighbours (x0, x1, y0, y1, clamped to the image) and weights (wx, wy) of x1 / y1."""
    fx, fy = grid[0] - 0.5, grid[1] - 0.5  # index space: pixel centres at integers
    x0, y0 = np.floor(fx), np.floor(fy)
    wx, wy = fx - x0, fy - y0
    x0i, y0i = x0.astype(np.intp), y0.astype(np.intp)
    return (
        np.clip(x0i, 0, w - 1),
        np.clip(x0i + 1, 0, w - 1),
        np.clip(y0i, 0, h - 1),
        np.clip(y0i + 1, 0, h - 1),
        wx,
        wy,
    )


def sample_bilinear_rgb(image: np.ndarray, grid: Grid) -> np.ndarray:
    """(H, W, 3) uint8 ``image`` interpolated at each point; black outside the image."""
    h, w = image.shape[:2]
    x0, x1, y0, y1, wx, wy = _taps(grid, w, h)
    wx, wy = wx[..., None], wy[..., None]
    top = image[y0, x0] * (1 - wx) + image[y0, x1] * wx
    bottom = image[y1, x0] * (1 - wx) + image[y1, x1] * wx
    out = np.rint(top * (1 - wy) + bottom * wy)
    xs, ys = grid
    inside = (xs >= 0) & (xs <= w) & (ys >= 0) & (ys <= h)
    return np.where(inside[..., None], out, 0).astype(np.uint8)


def depth_on_grid(depth: np.ndarray, grid: Grid, method: Literal["nearest", "edge_aware"]) -> np.ndarray:
    """(H, W) float32 metres (0 = no measurement) sampled at each point (in depth-pixel coordinates).

    ``nearest`` copies the depth pixel containing the point. ``edge_aware`` interpolates
    bilinearly where the four neighbours are all measured and agree within ``EDGE_TOLERANCE``
    (one surface), and takes the nearest pixel elsewhere, so that no point is invented between a
    foreground and a background surface.
    """
    nearest = sample_nearest(depth, grid).astype(np.float32)
    if method == "nearest":
        return nearest
    h, w = depth.shape
    x0, x1, y0, y1, wx, wy = _taps(grid, w, h)
    d00, d01, d10, d11 = depth[y0, x0], depth[y0, x1], depth[y1, x0], depth[y1, x1]
    low = np.minimum(np.minimum(d00, d01), np.minimum(d10, d11))
    high = np.maximum(np.maximum(d00, d01), np.maximum(d10, d11))
    smooth = (low > 0) & (high - low <= EDGE_TOLERANCE * low)
    blend = (d00 * (1 - wx) + d01 * wx) * (1 - wy) + (d10 * (1 - wx) + d11 * wx) * wy
    return np.where(smooth & (nearest > 0), blend, nearest).astype(np.float32)
