"""Change detection (a project addition to method.md): which objects moved, which were removed
and which were added between the reference and the source capture, from the objects the chain
matched and the depth both captures recorded. The finalize stage runs it (``changes`` in the
result document, :mod:`prose.io.result`); configuration: ``ChangesConfig`` (``changes`` section).

Evidence is about *places*. A node's place is tested against the other capture's frames: each of
its points (registered into that capture's frame with the returned transform) is projected into
every frame; where it lands inside the image, in front of the camera and on a pixel with depth
``d``, the frame *votes*: ``|d - z| <= tol`` (z: the point's own depth; ``tol = depth_tol_m +
depth_tol_rel * z``) says the surface is there (*in place*), ``d > z + tol`` says the camera saw
past the point (*free*); ``d < z - tol`` is an occlusion and no vote, nor are pixels without
depth. A point is *seen* when any frame voted, *free* when most of its votes say free. A place is
*vacated* when at least ``min_observed`` of the node's points were seen and ``min_free`` of those
were free, and *occupied* when as many were seen but fewer were free.

A node *could have changed* when it has ``min_points`` points or more and its place was not
seen occupied (on ``veto_observed`` of its points): the nodes of in-place pairs and of objects seen
still standing are out.

- ``moved``: a pair whose instances the returned transform does not lay onto each other (less
  than ``min_overlay`` of either's points within ``overlay_m`` of the other's), with one label on
  both nodes (``same_label``), at least one of its two places vacated and neither seen still
  holding the object (then the pair is a wrong match, not a move), and *distinct*: the two nodes
  look more alike (appearance score of the matcher section) than either looks like a rival, by
  ``min_margin``. A rival is another node of the other capture that could have changed (same
  label under ``same_label``, not a part of the node it stands in for): depth cannot tell an
  object moved to where the reference did not look from one removed while its look-alike stood
  there all along, and a guessed move would hide a true removal. The pairs come from the matcher
  and, for the nodes it left (or paired wrongly), from a one-to-one assignment on appearance
  above ``matcher.min_score`` (``repair_leftovers``), each judged by the same rules.
  Its motion is the object's own: the source instance (with its parts), registered, is aligned
  onto the reference instance (with its parts) by a yaw about gravity and a translation
  (:func:`~prose.stages.registration.gravity.gravity_pair_hypotheses`); ``translation`` is where
  the reference instance's centroid went and ``rotation_deg`` the yaw (counter-clockwise seen
  from above), in the reference capture's frame. When that alignment fits less than
  ``min_overlay`` of the points (the two captures saw different sides), the translation is the
  centroids' difference and the rotation is null.
- Objects in parts: a matched pair refused as nodes (labels differ, no clear margin) is judged
  again as objects, each node grown by the nearby nodes of its capture that make the two look
  more alike (:mod:`prose.stages.objects`), held to the same label and margin rules, its rivals
  grown alike; its groups' other nodes are its ``parts``. Leftover pairs' rivals are grown so,
  and the leftovers no pair as nodes explains are paired again as objects, whatever their labels.
- Parts: segmentation splits one object into several nodes. A node within ``part_gap_m`` of a
  moved node in its capture, and a pair of nodes that one of the move's own well-fitting motions
  lays onto each other (a lamp's shade and stand, farther apart), are ``parts`` of that move,
  never removed, added or a second move.
- ``removed`` (``added``): a reference (source) node with no counterpart, neither in place nor
  moved, whose place the other capture saw vacated, on ``removed_min_free`` of its seen points
  (stricter than a move's places: only the depth supports a removal, and thin parts or fragments
  of objects still there are seen past on part of their points). A node the other capture did
  not see enough of is ``unobserved``: outside the shared region nothing can be said, so it is
  never removed.
- ``in_place``: the matched pairs laid onto each other.
- ``small``: unmatched nodes of fewer than ``min_points`` points (segmentation fragments), too
  small to judge; a fragment touching a moved object is folded into it first.

Confidence, in [0, 1]: for ``moved``, the match's score times the mean free share of its seen
places; for ``removed`` / ``added``, the free share times ``min(1, seen / (2 * min_observed))``
(a node seen only in part counts less). Nothing is reported when the registration is invalid:
without a transform no place of one capture can be found in the other.
"""

from __future__ import annotations

import numpy as np

from prose.assignment import linear_sum_assignment
from prose.config import ChangesConfig, MatcherConfig, PipelineConfig
from prose.stages.change_scene import Move, Scene, in_moves
from prose.stages.correspondence.correspondences import Correspondences, Match
from prose.stages.objects import touches
from prose.stages.parsed import ParsedCapture
from prose.stages.places import object_motion, overlay
from prose.stages.registration.gravity import gravity_pair_hypotheses
from prose.stages.registration.result import Registration
from prose.transforms import transform_points


def classify_matches(conf: ChangesConfig, scene: Scene, matches: list[Match]) -> tuple[list[Match], list[Move]]:
    """The matches laid onto each other (in place; their nodes leave ``scene.open``), and those that
    moved (module docstring): judged as nodes first, then the pairs refused as nodes (labels or
    margin) judged again as objects, each node with its parts (:meth:`Scene.grouped`); the rest
    are wrong matches whose nodes are treated as unmatched."""
    in_place = [
        m
        for m in matches
        if overlay(scene.ref_points[m.reference_node], scene.src_points[m.source_node], conf.overlay_m)
        >= conf.min_overlay
    ]
    for m in in_place:
        scene.open["reference"].discard(m.reference_node)
        scene.open["source"].discard(m.source_node)
    moved, refused = [], []
    for m in matches:
        if m in in_place:
            continue
        if min(len(scene.ref_points[m.reference_node]), len(scene.src_points[m.source_node])) < conf.min_points:
            continue
        if not scene.could_have_moved(conf, m.reference_node, m.source_node):
            continue
        labelled = not conf.same_label or m.reference_label == m.source_label
        if labelled and scene.distinct(conf, m.reference_node, m.source_node):
            moved.append(Move(m))
        else:
            refused.append(m)
    for m in refused:
        covered = in_moves(moved)
        if m.reference_node in covered["reference"] or m.source_node in covered["source"]:
            continue
        parts = scene.grouped(conf, m.reference_node, m.source_node, covered)
        if parts is not None:
            moved.append(Move(m, parts=parts))
    return in_place, moved


def fold_parts(conf: ChangesConfig, scene: Scene, moves: list[Move], vacated: dict[str, list[int]]) -> list[Move]:
    """Over-segmentation splits one object into several nodes: a moved pair whose two nodes both
    touch (``part_gap_m``) another moved pair's nodes is folded into the larger pair, and a vacated
    node touching a moved pair's node in its capture is a part of that move. ``vacated``: role ->
    unmatched vacated node ids, the folded ones removed from it in place."""
    points = {"reference": scene.ref_points, "source": scene.src_points}
    kept: list[Move] = []
    for mv in sorted(moves, key=lambda mv: -len(scene.ref_points[mv.match.reference_node])):
        host = next(
            (
                k
                for k in kept
                if touches(
                    points["reference"][mv.match.reference_node],
                    points["reference"][k.match.reference_node],
                    conf.part_gap_m,
                )
                and touches(
                    points["source"][mv.match.source_node], points["source"][k.match.source_node], conf.part_gap_m
                )
            ),
            None,
        )
        if host is None:
            kept.append(mv)
            continue
        host.parts["reference"].append(mv.match.reference_node)
        host.parts["source"].append(mv.match.source_node)
    for role, key in (("reference", "reference_node"), ("source", "source_node")):
        for node_id in list(vacated[role]):
            host = next(
                (
                    k
                    for k in kept
                    if touches(points[role][node_id], points[role][getattr(k.match, key)], conf.part_gap_m)
                ),
                None,
            )
            if host is not None:
                host.parts[role].append(node_id)
                vacated[role].remove(node_id)
    return kept


def fold_rigid_parts(
    conf: ChangesConfig, scene: Scene, moves: list[Move], vacated: dict[str, list[int]], used: dict[str, set[int]]
) -> None:
    """A rigid object split into nodes that lie apart (a lamp's shade and its stand, farther than
    ``part_gap_m``) moves as one: a reference node and a source node that no match or move
    explains (``scene.open``), which one of the move's own motions lays onto each other
    (``min_overlay`` within ``overlay_m``), are parts of that move. The motions are the yaws that
    fit the move's nodes (``min_overlay``; a symmetric stand fits several, and only its other part
    tells them apart). Another of ``moves`` whose pair one of those motions lays onto each other
    (the matcher paired the shades and the stands apart) is folded into it, its nodes and parts
    the move's parts. Folds into ``moves``, out of ``vacated`` and into ``used`` (role -> nodes
    any move covers) in place."""
    for mv in list(moves):
        if mv not in moves:
            continue  # folded into an earlier move
        ref_node, src_node = mv.match.reference_node, mv.match.source_node
        up = scene.reference.up
        hypotheses = gravity_pair_hypotheses(
            scene.ref_points[ref_node], scene.src_points[src_node], up, up, conf.overlay_m
        )
        carries = [np.linalg.inv(motion) for motion, fit in hypotheses if fit >= conf.min_overlay]  # ref -> src place
        for other in [k for k in moves if k is not mv]:  # the other part's own move: one object, one entry
            r_k, s_k = other.match.reference_node, other.match.source_node
            if any(
                overlay(transform_points(carry, scene.ref_points[r_k]), scene.src_points[s_k], conf.overlay_m)
                >= conf.min_overlay
                for carry in carries
            ):
                for role, node_id in (("reference", r_k), ("source", s_k)):
                    mv.parts[role] += [node_id, *other.parts[role]]
                moves.remove(other)
        for r in sorted(scene.open["reference"] - used["reference"]):
            s = next(
                (
                    s
                    for s in sorted(scene.open["source"] - used["source"])
                    for carry in carries
                    if overlay(transform_points(carry, scene.ref_points[r]), scene.src_points[s], conf.overlay_m)
                    >= conf.min_overlay
                ),
                None,
            )
            if s is None:
                continue
            for role, node_id in (("reference", r), ("source", s)):
                mv.parts[role].append(node_id)
                used[role].add(node_id)
                if node_id in vacated[role]:
                    vacated[role].remove(node_id)


def pair_leftovers(
    conf: ChangesConfig, matcher: MatcherConfig, scene: Scene, vacated: dict[str, list[int]], used: dict[str, set[int]]
) -> list[Move]:
    """Nodes no match explains (``scene.open`` less ``used``: role -> nodes already in a move)
    that look alike, assigned one-to-one (Hungarian) on the appearance score above
    ``matcher.min_score``, each pair judged as a matched one is (:meth:`Scene.could_have_moved`,
    :meth:`Scene.distinct`): an object the matcher did not pair, seen gone from one place and
    new at another (or new where the other capture did not look), moved. Then the pairs of the
    nodes left, whatever their labels, best score first, judged as objects (:meth:`Scene.grouped`,
    their groups' score above ``min_score``): an object segmented into parts in one capture, named
    by other colours there. The pairs and their parts leave ``vacated`` (role -> unmatched vacated
    node ids)."""
    R, S = scene.reference, scene.source
    rows = [n.id for n in R.nodes if n.id in scene.open["reference"] and n.id not in used["reference"]]
    cols = [n.id for n in S.nodes if n.id in scene.open["source"] and n.id not in used["source"]]
    if not rows or not cols:
        return []
    raw = np.array([[scene.score(r, c) for c in cols] for r in rows])
    allowed = np.array([[scene.could_have_moved(conf, r, c) for c in cols] for r in rows], bool)
    labelled = np.array([[R.node(r).label == S.node(c).label or not conf.same_label for c in cols] for r in rows])
    score = np.where(allowed & labelled, raw, -1.0)
    out = []
    for a, b in zip(*linear_sum_assignment(-score)):
        r, c = rows[a], cols[b]
        if score[a, b] < matcher.min_score or not scene.distinct(conf, r, c, covered=used):
            continue
        out.append(Move(Match(r, c, R.node(r).label, S.node(c).label, float(score[a, b]), False), "changes"))
    # The nodes left, whatever their labels, as objects: best-looking pairs first.
    for a, b in sorted(zip(*np.nonzero(allowed)), key=lambda ab: (-raw[ab], ab)):
        r, c = rows[a], cols[b]
        exclude = {role: used[role] | ids for role, ids in in_moves(out).items()}
        if r in exclude["reference"] or c in exclude["source"]:
            continue
        # One side grown, the other whole: an object in parts in one capture only (both grown from
        # a poor pair, unrelated nodes can add up to a look-alike).
        found = [
            (scene.objects.judge({"reference": [r, *g["reference"]], "source": [c, *g["source"]]})[0], g)
            for g in (scene.grouped(conf, r, c, exclude, (role,)) for role in ("source", "reference"))
            if g
        ]
        value, parts = max(found, key=lambda vg: vg[0], default=(0.0, None))
        if parts is not None and value >= matcher.min_score:  # the group's score
            out.append(Move(Match(r, c, R.node(r).label, S.node(c).label, value, False), "changes", parts))
    for role, ids in in_moves(out).items():
        vacated[role][:] = [i for i in vacated[role] if i not in ids]
    return out


def _moved_entry(conf: ChangesConfig, scene: Scene, mv: Move) -> dict:
    m = mv.match
    places = [scene.ref_places[m.reference_node], scene.src_places[m.source_node]]
    seen = [p.free for p in places if p.observed >= conf.min_observed]
    # The object's motion, over all of its nodes in each capture (a part of it may have moved less far).
    ref_pts, src_pts = (
        np.concatenate([points[i] for i in (node, *mv.parts[role])])
        for role, node, points in (
            ("reference", m.reference_node, scene.ref_points),
            ("source", m.source_node, scene.src_points),
        )
    )
    motion = object_motion(ref_pts, src_pts, scene.reference.up, conf)
    t = np.asarray(motion["translation"], float)
    return {
        "reference_node": int(m.reference_node),
        "source_node": int(m.source_node),
        "reference_label": m.reference_label,
        "source_label": m.source_label,
        "translation": scene.lengths(t),
        "displacement_m": round(float(np.linalg.norm(t)) / scene.unit, 4),
        "rotation_deg": None if motion["rotation_deg"] is None else round(motion["rotation_deg"], 2),
        "fit": round(float(motion["fit"]), 4),
        "confidence": round(float(np.clip(m.score * np.mean(seen), 0.0, 1.0)), 4),
        "matched_by": mv.matched_by,
        "parts": {role: sorted(int(i) for i in ids) for role, ids in mv.parts.items()},
        "reference_place": places[0].to_json(),
        "source_place": places[1].to_json(),
    }


def _unmatched_entry(conf: ChangesConfig, scene: Scene, role: str, node_id: int) -> dict:
    graph = scene.reference if role == "reference" else scene.source
    p = (scene.ref_places if role == "reference" else scene.src_places)[node_id]
    centroid = (scene.ref_points if role == "reference" else scene.src_points)[node_id].mean(axis=0)
    coverage = min(1.0, p.observed / max(2 * conf.min_observed, 1e-9))
    return {
        f"{role}_node": int(node_id),
        "label": graph.node(node_id).label,
        "centroid": scene.lengths(centroid),
        "confidence": round(p.free * coverage, 4),
        "place": p.to_json(),
    }


def not_evaluated(reason: str) -> dict:
    """The ``changes`` block when nothing can be said (an invalid registration, detection off)."""
    return {
        "evaluated": False,
        "reason": reason,
        "moved": [],
        "removed": [],
        "added": [],
        "in_place": [],
        "unobserved": {"reference": [], "source": []},
        "small": {"reference": [], "source": []},
    }


def detect(
    conf: PipelineConfig, reference: ParsedCapture, source: ParsedCapture, corr: Correspondences, reg: Registration
) -> dict:
    """The result's ``changes`` block (module docstring), positions in the reference capture's
    frame; ``conf.changes`` configures it, ``conf.matcher`` scores leftovers' appearance."""
    if not conf.changes.enabled:
        return not_evaluated("change detection is off (changes.enabled = false)")
    if not reg.valid:
        return not_evaluated(
            "the registration is invalid: without a transform no place of one capture can be found in the other"
        )
    cc = conf.changes
    scene = Scene.build(cc, conf.matcher, reference, source, np.asarray(reg.transform, float), float(reg.scale))
    in_place, moves = classify_matches(cc, scene, corr.matches)
    covered = in_moves(moves)
    taken = {
        "reference": {m.reference_node for m in in_place} | covered["reference"],
        "source": {m.source_node for m in in_place} | covered["source"],
    }
    places = {"reference": scene.ref_places, "source": scene.src_places}
    graphs = {"reference": scene.reference, "source": scene.source}
    vacated = {
        r: [n.id for n in graphs[r].nodes if n.id not in taken[r] and places[r][n.id].vacated(cc)] for r in places
    }
    moves = fold_parts(cc, scene, moves, vacated)  # fragments fold into moves first, whatever their size
    points = {"reference": scene.ref_points, "source": scene.src_points}
    small = {
        r: [n.id for n in graphs[r].nodes if n.id not in taken[r] and len(points[r][n.id]) < cc.min_points]
        for r in places
    }
    vacated = {r: [i for i in ids if i not in small[r]] for r, ids in vacated.items()}
    used = in_moves(moves)
    fold_rigid_parts(cc, scene, moves, vacated, used)  # parts of the matcher's moves before any leftover pairs
    if cc.repair_leftovers:
        leftovers = fold_parts(cc, scene, pair_leftovers(cc, conf.matcher, scene, vacated, used), vacated)
        used = in_moves(moves + leftovers)
        fold_rigid_parts(cc, scene, leftovers, vacated, used)
        moves += leftovers
    taken = {r: taken[r] | covered for r, covered in in_moves(moves).items()}
    unmatched = {r: [i for i in ids if places[r][i].free >= cc.removed_min_free] for r, ids in vacated.items()}
    unobserved = {
        r: [
            n.id
            for n in graphs[r].nodes
            if n.id not in taken[r] and n.id not in small[r] and places[r][n.id].observed < cc.min_observed
        ]
        for r in places
    }
    return {
        "evaluated": True,
        "reason": None,
        "moved": [_moved_entry(cc, scene, mv) for mv in moves],
        "removed": [_unmatched_entry(cc, scene, "reference", i) for i in unmatched["reference"]],
        "added": [_unmatched_entry(cc, scene, "source", i) for i in unmatched["source"]],
        "in_place": [[int(m.reference_node), int(m.source_node)] for m in in_place],
        "unobserved": unobserved,
        "small": small,
    }
