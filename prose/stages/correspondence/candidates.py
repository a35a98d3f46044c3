"""Candidate correspondences of the VLM matcher: what the queries proposed and what verification
decided, their resolution to one-to-one, and the batches of the cross-bin queries."""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field


@dataclass
class Candidate:
    """One proposed pair. ``proposed_by``: names of the queries that returned it; ``shown``:
    how many queries showed both nodes; ``same`` / ``different``: verification answers (None:
    not asked or unreadable); ``kept``: in the final one-to-one set; ``why``: why not."""

    reference_node: int
    source_node: int
    proposed_by: list[str] = field(default_factory=list)
    shown: int = 0
    same: bool | None = None
    different: bool | None = None
    verified: bool = False
    kept: bool = False
    why: str | None = None

    @property
    def support(self) -> float:
        return len(self.proposed_by) / max(self.shown, 1)

    def to_json(self) -> dict:
        return {
            "reference_node": self.reference_node,
            "source_node": self.source_node,
            "proposed_by": self.proposed_by,
            "shown_together": self.shown,
            "support": round(self.support, 4),
            "same": self.same,
            "different": self.different,
            "verified": self.verified,
            "kept": self.kept,
            "why": self.why,
        }


def resolve_one_to_one(candidates: list[Candidate]) -> None:
    """Mark the verified candidates ``kept`` one-to-one (module docstring); others get a ``why``."""
    pool = sorted((c for c in candidates if c.verified), key=lambda c: (-c.support, c.reference_node, c.source_node))
    taken_ref: set[int] = set()
    taken_src: set[int] = set()
    i = 0
    while i < len(pool):
        level = [c for c in pool[i:] if c.support == pool[i].support]
        i += len(level)
        live = []
        for c in level:
            if c.reference_node in taken_ref or c.source_node in taken_src:
                c.why = "a node of this pair has a better-supported match"
            else:
                live.append(c)
        n_ref = Counter(c.reference_node for c in live)
        n_src = Counter(c.source_node for c in live)
        for c in live:
            c.kept = n_ref[c.reference_node] == 1 and n_src[c.source_node] == 1
            c.why = None if c.kept else "equally supported rival pairs share a node"
            taken_ref.add(c.reference_node)
            taken_src.add(c.source_node)


def batches(node_ids: list[int], size: int) -> list[list[int]]:
    """``node_ids`` cut into ``ceil(n / size)`` consecutive batches of near-equal length (at most
    ``size`` each, in the given order); [] for no ids."""
    if size < 1:
        raise ValueError(f"batch size must be >= 1, got {size}")
    k = -(-len(node_ids) // size)
    edges = [round(i * len(node_ids) / k) for i in range(k + 1)] if k else []
    return [list(node_ids[a:b]) for a, b in zip(edges[:-1], edges[1:])]
