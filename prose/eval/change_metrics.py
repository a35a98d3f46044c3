"""Change-detection metrics (the ``changes`` block of the result, :mod:`prose.stages.changes`):
which ground-truth moved and removed objects a synthetic pair shows, and how many of them a
result reports rightly. Nodes are mapped to ground-truth objects through the captures' masks,
as the correspondence metric (:mod:`prose.eval.metrics`) pairs nodes."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from prose.eval.metrics import MATCH_IOU, MATCH_RADIUS_M, node_iou_matrix
from prose.stages import places
from prose.transforms import transform_points


def gt_object_points(parsed) -> dict[int, np.ndarray]:
    """Ground-truth object id -> (n, 3) downsampled points of the pixels its mask covers, in the
    geometry's frame; ``parsed``: a :class:`prose.stages.parsed.ParsedCapture` of a capture that
    ships masks (synthetic bundles: mask ids are the gt.json object ids)."""
    cap, geo = parsed.capture, parsed.geometry
    if cap.masks is None:
        return {}
    pix = geo.pixel_to_down()
    ids = np.ascontiguousarray(geo.to_grid(cap.masks)).reshape(-1)
    sel = (pix >= 0) & (ids >= 0)
    ids, pix = ids[sel], pix[sel]
    order = np.argsort(ids, kind="stable")
    cuts = np.flatnonzero(np.diff(ids[order])) + 1
    out = {}
    for chunk in np.split(order, cuts):
        if len(chunk):
            out[int(ids[chunk[0]])] = geo.down_points[np.unique(pix[chunk])]
    return out


def node_objects(graph, objects: dict[int, np.ndarray], radius: float = MATCH_RADIUS_M) -> dict[int, int | None]:
    """Node id -> the ground-truth object it is, as the correspondence metric pairs nodes: the
    object of highest symmetric IoU with the node's points, when above :data:`MATCH_IOU` (else None)."""
    keys = sorted(objects)
    if not keys:
        return {n.id: None for n in graph.nodes}
    iou = node_iou_matrix([graph.node_points(n.id) for n in graph.nodes], [objects[k] for k in keys], radius)
    best = iou.argmax(axis=1) if len(graph.nodes) else np.zeros(0, int)
    return {n.id: (keys[best[i]] if iou[i, best[i]] > MATCH_IOU else None) for i, n in enumerate(graph.nodes)}


@dataclass
class ChangeCounts:
    """One kind of change (moved or removed) in one scene pair: entries reported, how many of them
    are right, ground-truth objects that could be found and how many were. Summaries pool them."""

    n_predicted: int = 0
    n_correct: int = 0
    n_gt: int = 0
    n_found: int = 0

    def to_json(self) -> dict:
        return {k: getattr(self, k) for k in ("n_predicted", "n_correct", "n_gt", "n_found")}


def judged_objects(parsed: tuple, node_gt: tuple[dict, dict], conf) -> tuple[set, set]:
    """The ground-truth objects each capture shows as a node change detection judges (of
    ``conf.min_points`` points or more; smaller ones are fragments it lists as ``small``).
    ``parsed``: (reference, source) ParsedCapture; ``node_gt``: their :func:`node_objects`."""
    ref, src = (
        {g for node, g in gt.items() if g is not None and len(p.graph.node_points(node)) >= conf.min_points}
        for p, gt in zip(parsed, node_gt)
    )
    return ref, src


def shown_changes(truth: dict, parsed: tuple, node_gt: tuple[dict, dict], conf) -> dict:
    """gt.json's ``moved`` and ``removed`` as the two captures can show them: a moved object the
    source shows no judged node of (:func:`judged_objects`: it stands where the source did not
    look, or only a fragment of it was seen) has no counterpart there, which is what ``removed``
    means in the result (a reference node with no counterpart), so it counts as removed."""
    in_src = judged_objects(parsed, node_gt, conf)[1]
    gone = [g for g in truth["moved"] if g not in in_src]
    return {"moved": [g for g in truth["moved"] if g in in_src], "removed": sorted({*truth["removed"], *gone})}


def findable_changes(truth: dict, parsed: tuple, objects: tuple[dict, dict], node_gt: tuple[dict, dict], T_geo, conf):
    """The moved and removed ground-truth objects a scene pair can show: present as nodes that
    change detection judges (``conf.min_points`` points or more: smaller ones are fragments it
    lists as ``small``, never moved or removed; a moved object needs one in both captures), and a
    place of theirs seen by the other capture (a removed object's old place by the source; for a
    moved one, either place), tested as ``prose.stages.changes`` tests a node's place but with the
    ground-truth transform ``T_geo`` (source geometry -> reference geometry) and the objects' own
    points. ``parsed``: (reference, source) ParsedCapture; ``objects``: their
    :func:`gt_object_points`; ``conf``: the ChangesConfig."""
    (ref, src), (obj_ref, obj_src) = parsed, objects
    in_ref, in_src = judged_objects(parsed, node_gt, conf)
    to_src = np.linalg.inv(T_geo)

    def seen(points, geometry, T) -> bool:
        return places.place(points, geometry, T, conf).observed >= conf.min_observed

    moved = {
        g
        for g in truth["moved"]
        if g in in_ref
        and g in in_src
        and (
            seen(obj_ref[g], src.geometry, to_src) or seen(transform_points(T_geo, obj_src[g]), ref.geometry, np.eye(4))
        )
    }
    removed = {g for g in truth["removed"] if g in in_ref and seen(obj_ref[g], src.geometry, to_src)}
    return {"moved": moved, "removed": removed}


def change_counts(result_changes: dict, node_gt: tuple[dict, dict], truth: dict, findable: dict[str, set]) -> dict:
    """Counts of the result's ``changes`` against a synthetic gt.json's ``moved`` / ``removed``.

    ``node_gt``: (reference, source) node id -> object (:func:`node_objects`); ``findable``: the
    ground-truth ids the pair could show (:func:`findable_changes`). A moved entry is right when
    both its nodes are one moved object, a removed entry when its node is a removed object. Added
    entries are counted (``n_added``): the synthetic scenes add nothing, so each is a false alarm.
    """
    ref, src = node_gt
    hits: dict[str, list] = {"moved": [], "removed": []}
    for e in result_changes["moved"]:
        g = ref.get(e["reference_node"])
        if g in truth["moved"] and src.get(e["source_node"]) == g:
            hits["moved"].append(g)
    for e in result_changes["removed"]:
        g = ref.get(e["reference_node"])
        if g in truth["removed"]:
            hits["removed"].append(g)
    out = {
        kind: ChangeCounts(
            len(result_changes[kind]), len(found), len(findable[kind]), len(set(found) & findable[kind])
        ).to_json()
        for kind, found in hits.items()
    }
    return {**out, "n_added": len(result_changes["added"])}


def summarize_changes(counts: list[dict]) -> dict:
    """Precision and recall of ``moved`` and ``removed``, pooled over scene pairs (a pair has one
    or two changes, too few for a per-pair ratio), and the added entries per pair."""
    out: dict = {"pairs": len(counts)}
    for kind in ("moved", "removed"):
        c = [ChangeCounts(**x[kind]) for x in counts]
        pred, correct = sum(x.n_predicted for x in c), sum(x.n_correct for x in c)
        gt, found = sum(x.n_gt for x in c), sum(x.n_found for x in c)
        out[kind] = {
            "P": correct / pred if pred else float("nan"),
            "R": found / gt if gt else float("nan"),
            **{"predicted": pred, "correct": correct, "gt": gt, "found": found},
        }
    out["added_per_pair"] = float(np.mean([x["n_added"] for x in counts])) if counts else float("nan")
    return out
