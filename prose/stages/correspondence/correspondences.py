"""What stage 5 (method.md §5) hands to registration: :class:`Correspondences`, one
:class:`Match` per (reference node, source node) pair with its score and whether it is in the
largest geometrically consistent set (:func:`consistent_subset`), whichever matcher made them.

Artifact ``correspondence.json`` (:meth:`Correspondences.to_json`) and, from the VLM matcher,
its rendered images under ``correspondence/``.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from prose.io.artifacts import write_bytes, write_json

SCHEMA_VERSION = 1
ARTIFACT = "correspondence.json"
#: Folder of the VLM matcher's rendered images inside the artifact.
IMAGE_DIR = "correspondence"


@dataclass
class Match:
    reference_node: int
    source_node: int
    reference_label: str
    source_label: str
    score: float
    consistent: bool
    selected: bool = False

    def to_json(self) -> dict:
        return {
            "reference_node": int(self.reference_node),
            "source_node": int(self.source_node),
            "reference_label": self.reference_label,
            "source_label": self.source_label,
            "score": round(float(self.score), 5),
            "consistent": bool(self.consistent),
            "selected": bool(self.selected),
        }


@dataclass
class Correspondences:
    matches: list[Match]
    backend: str
    info: dict = field(default_factory=dict)
    #: Rendered images (JPEG bytes) by path relative to the artifact (``correspondence/<name>.jpg``).
    images: dict[str, bytes] = field(default_factory=dict, repr=False)

    @property
    def candidate_pairs(self) -> list[tuple[int, int]]:
        """Every assigned pair, the consistent ones first (then by score): registration's input."""
        ordered = sorted(self.matches, key=lambda m: (not m.consistent, -m.score))
        return [(m.reference_node, m.source_node) for m in ordered]

    def mark_selected(self, supporting: list[tuple[int, int]]) -> None:
        """``selected`` = the pair supports the transform registration returned."""
        keep = {tuple(p) for p in supporting}
        for m in self.matches:
            m.selected = (m.reference_node, m.source_node) in keep

    def to_json(self) -> dict:
        return {
            "schema_version": SCHEMA_VERSION,
            "backend": self.backend,
            "matches": [m.to_json() for m in self.matches],
            "info": self.info,
        }

    @classmethod
    def from_json(cls, doc: dict) -> Correspondences:
        matches = [
            Match(
                int(m["reference_node"]),
                int(m["source_node"]),
                m["reference_label"],
                m["source_label"],
                float(m["score"]),
                bool(m["consistent"]),
                bool(m.get("selected", False)),
            )
            for m in doc["matches"]
        ]
        return cls(matches, doc["backend"], doc.get("info", {}))

    def save(self, directory: str | Path) -> None:
        """``correspondence.json`` and, when the VLM matcher rendered them, its Set-of-Marks
        images (``correspondence/*.jpg``) in ``directory``."""
        directory = Path(directory)
        for name, data in self.images.items():
            write_bytes(directory / name, data)
        write_json(directory / ARTIFACT, self.to_json())

    @classmethod
    def load(cls, directory: str | Path) -> Correspondences:
        directory = Path(directory)
        corr = cls.from_json(json.loads((directory / ARTIFACT).read_text()))
        corr.images = {f"{IMAGE_DIR}/{p.name}": p.read_bytes() for p in sorted((directory / IMAGE_DIR).glob("*.jpg"))}
        return corr


def consistent_subset(
    ref_centroids: np.ndarray, src_centroids: np.ndarray, scores: np.ndarray, tol: float, rel: float
) -> np.ndarray:
    """(n,) bool, the pairs kept: drop the pair with most violations (the lowest-scoring one on a
    tie) until every two kept pairs have |d_ref - d_src| ≤ tol + rel·d_ref, d being the centroid
    distance within each capture."""
    n = len(ref_centroids)
    keep = np.ones(n, bool)
    if n < 2:
        return keep
    d_ref = np.linalg.norm(ref_centroids[:, None] - ref_centroids[None], axis=-1)
    d_src = np.linalg.norm(src_centroids[:, None] - src_centroids[None], axis=-1)
    bad = np.abs(d_ref - d_src) > tol + rel * d_ref
    while keep.sum() > 1:
        violations = (bad & keep[None, :] & keep[:, None]).sum(axis=1)
        if violations.max() == 0:
            break
        worst = np.flatnonzero(violations == violations.max())
        keep[worst[np.argmin(scores[worst])]] = False
    return keep
