"""Height bins of the VLM correspondence stage (method.md §5, "Height bins").

The heights of both captures' nodes (centroid along each capture's own up axis, above its own
floor, so the two captures' heights are comparable without knowing the transform) are pooled.
``K`` equal-count bins have the edges ``q_k = Quantile(h, k/K)``, ``k = 0..K`` (numpy's linear
interpolation) and widths ``w_k = q_k - q_{k-1}``. Each inner edge ``q_k`` is pushed outwards by
``alpha * min(w_k, w_{k+1})``, the two widths that meet there; the outermost edges by ``alpha``
times the width of their own bin; every expanded interval is clipped to ``[h_min, h_max]``. A
node joins every expanded (closed) interval that contains its height. Only bins with nodes of
both captures are queried.

With tied heights several bins can hold exactly the same nodes; a bin whose members equal those
of an earlier bin is marked ``duplicate_of`` and not queried again (the same question twice).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike


@dataclass
class HeightBin:
    """One expanded bin. ``lo``/``hi``: expanded, clipped bounds (metres above the floor);
    ``core``: the un-expanded quantile interval; ``reference``/``source``: member indices into
    each capture's height array; ``duplicate_of``: index of an earlier bin with the same members."""

    index: int
    lo: float
    hi: float
    core: tuple[float, float]
    reference: np.ndarray
    source: np.ndarray
    duplicate_of: int | None = None

    @property
    def queried(self) -> bool:
        """Only bins with nodes from both captures, and not a repeat of an earlier bin."""
        return self.reference.size > 0 and self.source.size > 0 and self.duplicate_of is None

    def to_json(self, reference_ids=None, source_ids=None) -> dict:
        ref = self.reference if reference_ids is None else np.asarray(reference_ids)[self.reference]
        src = self.source if source_ids is None else np.asarray(source_ids)[self.source]
        return {
            "index": self.index,
            "lo": round(self.lo, 5),
            "hi": round(self.hi, 5),
            "core": [round(self.core[0], 5), round(self.core[1], 5)],
            "reference": [int(i) for i in ref],
            "source": [int(i) for i in src],
            "queried": self.queried,
            "duplicate_of": self.duplicate_of,
        }


def bin_edges(heights: np.ndarray, k: int, alpha: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Quantile edges and expanded bounds of ``k`` bins over ``heights`` (n,) float, n ≥ 1.

    Returns ``q`` (k+1,) the quantile edges, ``lo`` (k,) and ``hi`` (k,) the expanded and
    clipped bounds of each bin.
    """
    h = np.asarray(heights, float)
    if h.ndim != 1 or h.size == 0:
        raise ValueError(f"bin_edges needs a non-empty (n,) height array, got shape {h.shape}")
    if k < 1:
        raise ValueError(f"the number of bins must be at least 1, got {k}")
    q = np.quantile(h, np.arange(k + 1) / k)
    w = np.diff(q)  # w[i]: width of bin i (0-based), between q[i] and q[i+1]
    # Expansion at every edge: inner edges take the smaller neighbouring width, outer ones their own.
    grow = np.empty(k + 1)
    grow[0], grow[k] = w[0], w[-1]
    grow[1:k] = np.minimum(w[:-1], w[1:])
    grow *= alpha
    lo = np.clip(q[:-1] - grow[:-1], q[0], q[-1])
    hi = np.clip(q[1:] + grow[1:], q[0], q[-1])
    return q, lo, hi


def height_bins(
    reference_heights: ArrayLike, source_heights: ArrayLike, k: int = 5, alpha: float = 0.2
) -> list[HeightBin]:
    """The ``k`` expanded bins over the pooled heights of both captures (module docstring).

    ``reference_heights`` (N,), ``source_heights`` (M,): node heights in metres above each
    capture's floor. With no node at all there are no bins.
    """
    ref = np.asarray(reference_heights, float).reshape(-1)
    src = np.asarray(source_heights, float).reshape(-1)
    pooled = np.concatenate([ref, src])
    if pooled.size == 0:
        return []
    q, lo, hi = bin_edges(pooled, k, alpha)
    bins: list[HeightBin] = []
    seen: dict[tuple, int] = {}
    for i in range(k):
        r = np.flatnonzero((ref >= lo[i]) & (ref <= hi[i]))
        s = np.flatnonzero((src >= lo[i]) & (src <= hi[i]))
        key = (tuple(r), tuple(s))
        b = HeightBin(i, float(lo[i]), float(hi[i]), (float(q[i]), float(q[i + 1])), r, s, seen.get(key))
        seen.setdefault(key, i)
        bins.append(b)
    return bins


def single_bin(reference_heights: ArrayLike, source_heights: ArrayLike) -> list[HeightBin]:
    """Every node in one bin spanning all heights (the 'without bins' ablation)."""
    ref = np.asarray(reference_heights, float).reshape(-1)
    src = np.asarray(source_heights, float).reshape(-1)
    pooled = np.concatenate([ref, src])
    if pooled.size == 0:
        return []
    span = (float(pooled.min()), float(pooled.max()))
    return [HeightBin(0, span[0], span[1], span, np.arange(ref.size), np.arange(src.size))]
