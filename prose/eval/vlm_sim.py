"""A simulated VLM for the correspondence stage: it answers the very queries the real client
receives, from ground truth, with a stated error model. It makes the stage and its ablations
measurable without a GPU; its numbers describe the pipeline *under this error model*, not a
particular VLM.

Ground truth. On captures that ship instance masks (synthetic bundles: ``masks/`` +
``instances.json``), a fused node is GT object ``g`` when at least ``min_overlap`` of its fused
pixels (``Fusion.label_maps``, all frames) carry ``g`` in the capture's masks; otherwise it is
no object (a fragment of structure, or a blend of several objects). A pair is *truly the same*
when both nodes are the same GT object — also when that object was moved between the captures,
as a person looking at the crops would say.

Each answer reads :attr:`prose.models.vlm.Query.context` (never sent to a server): bin and cross-bin
queries carry ``markers`` (marker -> [capture, node id]) and ``views``; verification queries
carry ``reference`` and ``source`` node ids. Per pair of nodes (a, b):

- visual similarity ``sim = exp(-|c_a - c_b| / similarity_colour) * exp(-mean|log(e_a / e_b)| /
  similarity_size)`` from the mean RGB colour ``c`` (0-1) and the sorted OBB extents ``e``;
- height spread ``spread = 1 - exp(-|h_a - h_b| / height_scale_m)`` (heights above each floor):
  0 for two nodes at the same height, towards 1 far apart.

Bin and cross-bin queries (n objects shown, ``x = max(0, n - crowd_free)``):

- a true pair is *hard* with probability ``hard_rate``, drawn once per pair (from the seed and
  the two node ids): a hard pair is never returned, so misses repeat across overlapping bins
  and the cross-bin pass, as a real model's do;
- any other true pair is returned with probability ``(1 - miss_rate) * exp(-crowd_miss * x)``,
  times ``(1 - context_only_miss)`` when the query shows the context frames only;
- a wrong pair is returned with probability ``hallucination_rate * sim**similarity_power *
  (1 + height_growth * spread) * (1 + crowd_hallucination * x)`` (at most 0.95): look-alikes
  are confused, more so at different heights and in crowded queries. Crops cut an object out of
  its surroundings, so nothing in a grid tells a cushion on the floor from its twin on the sofa;
  the height bins keep such pairs out of one query, and this term is what they protect from;
- the drawn pairs are made one-to-one greedily, true pairs and the most similar first.

Verification (independent draws for the two questions, given the pair):

- "same?": yes with ``same_yes_true`` on a true pair, else with ``same_yes_floor +
  (same_yes_false - same_yes_floor) * sim**similarity_power`` — the yes-bias;
- "different?": no with ``different_no_true`` on a true pair, else with ``different_no_false *
  sim**similarity_power``.

Any answer is, with probability ``unparseable_rate``, prose without JSON (``value`` None).
Every answer is a function of ``seed``, the query kind and its context only, so it does not
depend on the order or concurrency of the queries, and the same question gets the same answer
in every ablation run (paired comparisons).
"""

from __future__ import annotations

import asyncio
import hashlib
import json
from dataclasses import dataclass

import numpy as np

from prose.config import MatcherConfig, SimulatorConfig, VLMConfig
from prose.models.vlm_types import Query, Reply


@dataclass
class NodeTruth:
    """What the simulator knows of one node: its GT object (None: none), mean colour (3,) in
    [0, 1], sorted OBB extents (3,) metres, height above the floor (metres)."""

    gt: int | None
    colour: np.ndarray
    extent: np.ndarray
    height: float


def node_objects(gt_masks: np.ndarray, label_maps: np.ndarray, min_overlap: float) -> dict[int, int | None]:
    """GT object of every fused node: node id -> GT id, or None under ``min_overlap``.

    ``gt_masks`` int32 GT instance ids and ``label_maps`` int32 fused node ids (-1 none in both),
    the same pixels: the fused maps' grid (:meth:`prose.stages.geometry.Geometry.to_grid`).
    """
    if gt_masks.shape != label_maps.shape:
        raise ValueError(f"GT masks {gt_masks.shape} and fused label maps {label_maps.shape} differ")
    sel = label_maps >= 0
    node, gt = label_maps[sel].astype(np.int64), gt_masks[sel].astype(np.int64)
    if node.size == 0:
        return {}
    base = int(gt.max()) + 2  # column 0: no GT object
    table = np.bincount(node * base + (gt + 1), minlength=(int(node.max()) + 1) * base).reshape(-1, base)
    total = table.sum(1)
    best = np.argmax(table[:, 1:], axis=1)
    out: dict[int, int | None] = {}
    for n in np.flatnonzero(total):
        hit = table[n, 1 + best[n]]
        out[int(n)] = int(best[n]) if hit > 0 and hit >= min_overlap * total[n] else None
    return out


def _stream(seed: int, query: Query) -> np.random.Generator:
    blob = json.dumps([seed, query.kind, query.context], sort_keys=True).encode()
    return np.random.default_rng(int.from_bytes(hashlib.sha256(blob).digest()[:8], "little"))


def _pair_uniform(seed: int, reference: int, source: int) -> float:
    """A uniform number in [0, 1) fixed for one (reference, source) node pair."""
    blob = json.dumps([seed, "pair", int(reference), int(source)]).encode()
    return int.from_bytes(hashlib.sha256(blob).digest()[:8], "little") / 2.0**64


class SimulatedVLM:
    """Implements the :class:`prose.models.vlm.VLM` protocol from ground truth (module docstring)."""

    name = "simulated"

    def __init__(self, conf: SimulatorConfig, truth: dict[str, dict[int, NodeTruth]]):
        self.conf, self.truth = conf, truth

    @classmethod
    def from_captures(cls, conf: SimulatorConfig, reference, source) -> SimulatedVLM:
        """From two ``prose.stages.parsed.ParsedCapture`` whose captures carry GT masks."""
        truth = {}
        for role, parsed in (("reference", reference), ("source", source)):
            if parsed.capture.masks is None:
                raise ValueError(
                    f"the simulated VLM needs ground-truth instance masks: the {role} capture "
                    f"{parsed.capture.path} has no masks/ (use a synthetic bundle from `prose synth`)"
                )
            masks = parsed.geometry.to_grid(parsed.capture.masks)
            gt = node_objects(masks, parsed.fusion.label_maps, conf.min_overlap)
            truth[role] = {
                n.id: NodeTruth(gt.get(n.id), np.asarray(n.color, float), np.sort(n.obb.extent), float(n.height))
                for n in parsed.fusion.graph.nodes
            }
        return cls(conf, truth)

    def similarity(self, a: NodeTruth, b: NodeTruth) -> float:
        colour = np.linalg.norm(a.colour - b.colour) / self.conf.similarity_colour
        size = np.abs(np.log((a.extent + 0.02) / (b.extent + 0.02))).mean() / self.conf.similarity_size
        return float(np.exp(-colour - size))

    def same(self, a: NodeTruth, b: NodeTruth) -> bool:
        return a.gt is not None and a.gt == b.gt

    async def ask(self, query: Query) -> Reply:
        query.sent()  # no wire: the query is "out" as soon as it is asked
        if self.conf.latency_s > 0:
            await asyncio.sleep(self.conf.latency_s)
        rng = _stream(self.conf.seed, query)
        if rng.random() < self.conf.unparseable_rate:
            return Reply(
                "Looking at the images, I believe the objects are probably related.",
                None,
                self.name,
                self.conf.latency_s,
                parse_error="no JSON value in the answer",
            )
        value: list[dict] | dict
        if query.kind in ("bin", "cross_bin"):
            value = self.bin_answer(query, rng)
        elif query.kind in ("verify_same", "verify_different"):
            value = self.verify_answer(query, rng)
        else:
            raise ValueError(f"the simulated VLM answers correspondence queries only, not {query.kind!r}")
        return Reply(json.dumps(value), value, self.name, self.conf.latency_s)

    def _node(self, role: str, node_id: int) -> NodeTruth:
        try:
            return self.truth[role][int(node_id)]
        except KeyError:
            raise ValueError(f"query names {role} node {node_id}, which the simulator's captures do not have") from None

    def bin_answer(self, query: Query, rng: np.random.Generator) -> list[dict]:
        c = self.conf
        markers = sorted((int(m), r, int(n)) for m, (r, n) in query.context["markers"].items())
        refs = [(m, n, self._node(r, n)) for m, r, n in markers if r == "reference"]
        srcs = [(m, n, self._node(r, n)) for m, r, n in markers if r == "source"]
        excess = max(0, len(markers) - c.crowd_free)
        detect = (1 - c.miss_rate) * np.exp(-c.crowd_miss * excess)
        if query.context.get("views") == "context":
            detect *= 1 - c.context_only_miss
        proposals = []
        draws = rng.random((len(refs), len(srcs), 2))
        for i, (mr, nr, a) in enumerate(refs):
            for j, (ms, ns, b) in enumerate(srcs):
                sim = self.similarity(a, b)
                spread = 1.0 - np.exp(-abs(a.height - b.height) / c.height_scale_m)
                true = self.same(a, b)
                if true and _pair_uniform(c.seed, nr, ns) < c.hard_rate:
                    continue
                p = (
                    detect
                    if true
                    else min(
                        0.95,
                        c.hallucination_rate
                        * sim**c.similarity_power
                        * (1 + c.height_growth * spread)
                        * (1 + c.crowd_hallucination * excess),
                    )
                )
                if draws[i, j, 0] < p:
                    proposals.append((float(true) + sim + 0.1 * draws[i, j, 1], mr, ms))
        used: set[int] = set()
        answer = []
        for _, mr, ms in sorted(proposals, reverse=True):
            if mr not in used and ms not in used:
                used |= {mr, ms}
                answer.append({"ref": mr, "src": ms})
        return sorted(answer, key=lambda d: d["ref"])

    def verify_answer(self, query: Query, rng: np.random.Generator) -> dict:
        c = self.conf
        a, b = self._node("reference", query.context["reference"]), self._node("source", query.context["source"])
        look = self.similarity(a, b) ** c.similarity_power
        if query.kind == "verify_same":
            p_yes = (
                c.same_yes_true if self.same(a, b) else c.same_yes_floor + (c.same_yes_false - c.same_yes_floor) * look
            )
            return {"same": bool(rng.random() < p_yes)}
        p_no = c.different_no_true if self.same(a, b) else c.different_no_false * look
        return {"different": not bool(rng.random() < p_no)}


def matcher_backend(conf: MatcherConfig, vlm_conf: VLMConfig, reference, source) -> SimulatedVLM:
    """Matcher backend ``simulated``: declared in pyproject.toml as an entry point of group
    ``prose.vlm_backends`` (``prose.stages.correspondence.vlm_backends``), so that the runtime
    finds it without importing this module. ``reference`` / ``source``: the two
    ``prose.stages.parsed.ParsedCapture``, whose captures carry GT masks."""
    return SimulatedVLM.from_captures(conf.simulator, reference, source)
