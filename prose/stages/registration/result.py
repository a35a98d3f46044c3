"""What registration returns: the candidate transforms (:class:`Hypothesis`) and the stage's
result (:class:`Registration`), with its artifact ``registration.json`` (:meth:`Registration.to_json`).

Conventions: metres; a transform ``T`` (4, 4) maps source points into the reference frame,
``X_ref = s R @ X_src + t`` (``s`` = 1 unless the scale was estimated).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from prose.io.artifacts import write_json

#: The stage's artifact file.
ARTIFACT = "registration.json"


@dataclass
class Hypothesis:
    """One candidate transform.

    reference_node / source_node: the matched pair that produced it (None for the full-cloud
    fallback). n_correspondences: putative point correspondences (mutual NN of FPFH);
    n_inliers: those within the RANSAC threshold under ``transform``. score: inlier ratio of the
    whole source cloud (see :func:`inlier_ratio`). n_support: matched pairs whose centroids
    ``transform`` aligns (tie-break). transform: (4, 4) float64, source -> reference.
    kind: how it was made: "fpfh" (method.md §6), "gravity" (yaw sweep + 4-DOF ICP under the
    two captures' up axes, :mod:`prose.stages.registration.gravity`) or "fallback" (full-cloud FPFH).
    score_before_icp: set when a coarse ICP from this hypothesis raised its score (``transform``
    and ``score`` are then the polished ones). scores: the inlier ratios the vote combined
    ("cloud": whole source cloud, method.md; "objects": object points), for the artifact.
    """

    reference_node: int | None
    source_node: int | None
    n_correspondences: int
    n_inliers: int
    score: float
    transform: np.ndarray
    n_support: int = 0
    kind: str = "fpfh"
    score_before_icp: float | None = None
    scores: dict = field(default_factory=dict)

    def to_json(self) -> dict:
        return {
            "kind": self.kind,
            "reference_node": None if self.reference_node is None else int(self.reference_node),
            "source_node": None if self.source_node is None else int(self.source_node),
            "n_correspondences": int(self.n_correspondences),
            "n_inliers": int(self.n_inliers),
            "score": float(self.score),
            "n_support": int(self.n_support),
            "score_before_icp": None if self.score_before_icp is None else float(self.score_before_icp),
            "scores": {k: float(v) for k, v in self.scores.items()},
            "transform": np.asarray(self.transform, float).tolist(),
        }

    @classmethod
    def from_json(cls, doc: dict) -> Hypothesis:
        return cls(
            reference_node=doc["reference_node"],
            source_node=doc["source_node"],
            n_correspondences=int(doc["n_correspondences"]),
            n_inliers=int(doc["n_inliers"]),
            score=float(doc["score"]),
            transform=np.asarray(doc["transform"], float),
            n_support=int(doc["n_support"]),
            kind=doc["kind"],
            score_before_icp=doc["score_before_icp"],
            scores=dict(doc["scores"]),
        )


@dataclass
class Registration:
    """The result of :func:`register`.

    transform: (4, 4) float64 source -> reference, ``[[s R, t], [0, 1]]``; identity when
    ``valid`` is False. scale: ``s``, exactly 1.0 unless ``scale_estimated``.
    scale_estimated: True when the captures' metric flags (or ``estimate_scale``) asked for
    Sim(3); scale_info then holds the coarse estimate and how it was made.
    reason: why the result is invalid, or why the full-cloud fallback ran; None otherwise.
    method: "pairs" (a matched pair's hypothesis won), "fallback" (full-cloud FPFH) or "none".
    winner: (reference_node, source_node) of the winning pair; None for fallback / none.
    score: inlier ratio of ``transform``; when invalid, the best ratio any candidate reached.
    hypotheses: every candidate scored, pairs first in input order, then the fallback if it ran.
    supporting_pairs: matched pairs whose centroids the returned transform aligns.
    refined: True when the winner was refitted on the supporting pairs' correspondences.
    skipped: pairs that made no hypothesis, with why (too few points, correspondences...).
    timings_s: wall seconds per phase (scale, vote, descriptors, ransac, gravity, icp_coarse,
    support, fallback, refine, icp_fine), each phase's own time (nested phases not counted twice).
    """

    transform: np.ndarray
    scale: float
    valid: bool
    reason: str | None
    method: str
    winner: tuple[int, int] | None
    score: float
    hypotheses: list[Hypothesis]
    supporting_pairs: list[tuple[int, int]]
    refined: bool = False
    skipped: list[tuple[tuple[int, int], str]] = field(default_factory=list)
    icp: bool = False
    scale_estimated: bool = False
    scale_info: dict = field(default_factory=dict)
    timings_s: dict = field(default_factory=dict)

    def to_json(self) -> dict:
        return {
            "transform": np.asarray(self.transform, float).tolist(),
            "scale": float(self.scale),
            "scale_estimated": bool(self.scale_estimated),
            "scale_info": self.scale_info,
            "valid": bool(self.valid),
            "reason": self.reason,
            "method": self.method,
            "winner": None if self.winner is None else [int(v) for v in self.winner],
            "score": float(self.score),
            "refined": bool(self.refined),
            "icp": bool(self.icp),
            "hypotheses": [h.to_json() for h in self.hypotheses],
            "supporting_pairs": [[int(a), int(b)] for a, b in self.supporting_pairs],
            "skipped": [{"pair": [int(a), int(b)], "why": why} for (a, b), why in self.skipped],
            "timings_s": {k: round(float(v), 4) for k, v in self.timings_s.items()},
        }

    @classmethod
    def from_json(cls, doc: dict) -> Registration:
        """The inverse of :meth:`to_json`."""
        return cls(
            transform=np.asarray(doc["transform"], float),
            scale=float(doc["scale"]),
            valid=bool(doc["valid"]),
            reason=doc["reason"],
            method=doc["method"],
            winner=None if doc["winner"] is None else (int(doc["winner"][0]), int(doc["winner"][1])),
            score=float(doc["score"]),
            hypotheses=[Hypothesis.from_json(h) for h in doc["hypotheses"]],
            supporting_pairs=[(int(a), int(b)) for a, b in doc["supporting_pairs"]],
            refined=bool(doc["refined"]),
            skipped=[((int(s["pair"][0]), int(s["pair"][1])), s["why"]) for s in doc["skipped"]],
            icp=bool(doc["icp"]),
            scale_estimated=bool(doc["scale_estimated"]),
            scale_info=doc["scale_info"],
            timings_s=dict(doc["timings_s"]),
        )

    def save(self, directory: str | Path) -> None:
        """``registration.json`` in ``directory``."""
        write_json(Path(directory) / ARTIFACT, self.to_json())

    @classmethod
    def load(cls, directory: str | Path) -> Registration:
        return cls.from_json(json.loads((Path(directory) / ARTIFACT).read_text()))
