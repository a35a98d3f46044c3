"""The depth noise of a capture, measured from its own depth maps (issue 15, item 5).

Model: depth noise grows with the square of range, sigma(d) = k * d^2 (stereo, structured light
and time-of-flight sensors all roughly do; the synthetic renderer draws exactly this). On a
plane, inverse depth is affine in the pixel coordinates, so its second difference along an image
row is zero, and an error dz on depth z is an error dz / z^2 on 1 / z: the second difference of
inverse depth has a spread of sqrt(6) * k wherever the surface is locally planar, whatever the
range. k is therefore the robust spread (1.4826 x the median absolute value) of those second
differences over a few evenly spaced frames, divided by sqrt(6). Depth edges and curved surfaces
are a minority of the triplets, and the median ignores them.

:func:`noise_scale` turns k into the factor the metre thresholds of plane fitting, segmentation
and registration are multiplied by: k over the noise the defaults were set at, and exactly 1 up
to ``tolerance`` times that noise, so captures as clean as the default benchmark keep the
defaults bit for bit.
"""

from __future__ import annotations

import math

import numpy as np

from prose.io.frames import Frames

#: Frames sampled (evenly spaced) for the estimate: a few are enough, and the cost stays fixed.
NOISE_FRAMES = 8
_MAD_TO_SIGMA = 1.4826  # median absolute deviation -> standard deviation of a normal


def measure(depths: Frames, min_depth: float, max_depth: float, frames: int = NOISE_FRAMES, scale: float = 1.0) -> dict:
    """{"k": k of sigma(d) = k d^2, "triplets": how many second differences it rests on,
    "frames": frames used}; k is None when no three consecutive valid pixels exist. ``scale``
    multiplies the depths as they are read (the limits are in scaled units)."""
    n = len(depths)
    picks = np.unique(np.linspace(0, n - 1, min(frames, n)).round().astype(int)) if n else np.zeros(0, int)
    values = []
    for f in picks:
        z = np.asarray(depths[f] * np.float32(scale) if scale != 1.0 else depths[f], np.float64)
        ok = (z > min_depth) & (z <= max_depth) & np.isfinite(z)
        inv = np.where(ok, 1.0 / np.where(ok, z, 1.0), 0.0)
        second = inv[:, :-2] - 2.0 * inv[:, 1:-1] + inv[:, 2:]
        usable = ok[:, :-2] & ok[:, 1:-1] & ok[:, 2:]
        values.append(np.abs(second[usable]))
    pooled = np.concatenate(values) if values else np.zeros(0)
    k = float(_MAD_TO_SIGMA * np.median(pooled) / math.sqrt(6.0)) if pooled.size else None
    return {"k": k, "triplets": int(pooled.size), "frames": int(len(picks))}


def noise_scale(k: float | None, reference_k: float, tolerance: float) -> float:
    """Factor for noise-dependent thresholds: k / reference_k above ``tolerance`` x reference_k,
    else 1 (and 1 when k is unknown: model depth, or no measurement)."""
    if k is None or not math.isfinite(k) or k <= tolerance * reference_k:
        return 1.0
    return float(k / reference_k)
