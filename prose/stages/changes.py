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
  grown alike; its groups' other nodes are its ``parts``. Leftover pairs' rivals are grown so.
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

from dataclasses import dataclass, field

import numpy as np

from prose.assignment import linear_sum_assignment
from prose.config import ChangesConfig, MatcherConfig, PipelineConfig
from prose.stages.correspondence.appearance import appearance_scores
from prose.stages.correspondence.correspondences import Correspondences, Match
from prose.stages.objects import Objects, touches
from prose.stages.parsed import ParsedCapture
from prose.stages.places import Place, object_motion, overlay, place
from prose.stages.registration.gravity import gravity_pair_hypotheses
from prose.stages.registration.result import Registration
from prose.stages.registration.scoring import subsample
from prose.stages.scene_graph import SceneGraph
from prose.transforms import transform_points


@dataclass
class _Scene:
    """Both captures' node points, registered into the reference geometry's frame, their places,
    the appearance scores of every (reference, source) pair and the nodes that could have changed."""

    reference: SceneGraph
    source: SceneGraph
    ref_points: dict[int, np.ndarray]
    src_points: dict[int, np.ndarray]
    ref_places: dict[int, Place]
    src_places: dict[int, Place]
    unit: float  # reference geometry units per reference capture unit
    scores: np.ndarray  # (N_ref, N_src) appearance similarity, rows and columns in node order
    open: dict[str, set[int]]  # role -> nodes of min_points or more not seen occupied (and not in place)
    index: dict[str, dict[int, int]] = field(default_factory=dict)  # role -> node id -> row / column of scores
    scale: float = 1.0  # reference units per source unit (the registration's), for appearance lengths
    objects: Objects | None = None  # groups of nodes judged as objects (prose.stages.objects)

    @classmethod
    def build(
        cls,
        conf: ChangesConfig,
        matcher: MatcherConfig,
        reference: ParsedCapture,
        source: ParsedCapture,
        T: np.ndarray,
        scale: float,
    ) -> _Scene:
        R, S = reference.graph, source.graph
        ref_points = {n.id: subsample(R.node_points(n.id), conf.max_points).astype(np.float64) for n in R.nodes}
        src_points = {
            n.id: transform_points(T, subsample(S.node_points(n.id), conf.max_points).astype(np.float64))
            for n in S.nodes
        }
        to_source = np.linalg.inv(T)
        ref_places = {i: place(p, source.geometry, to_source, conf) for i, p in ref_points.items()}
        src_places = {i: place(p, reference.geometry, np.eye(4), conf) for i, p in src_points.items()}
        open_ = {
            role: {
                i
                for i, p in places.items()
                if len(points[i]) >= conf.min_points and not p.occupied(conf, conf.veto_observed)
            }
            for role, places, points in (("reference", ref_places, ref_points), ("source", src_places, src_points))
        }
        return cls(
            R,
            S,
            ref_points,
            src_points,
            ref_places,
            src_places,
            reference.geometry.capture_scale,
            appearance_scores(matcher, R, S, scale),
            open_,
            {role: {n.id: k for k, n in enumerate(g.nodes)} for role, g in (("reference", R), ("source", S))},
            scale,
            Objects({"reference": R, "source": S}, matcher, scale),
        )

    def lengths(self, v: np.ndarray) -> list[float]:
        return [round(float(x), 4) for x in np.asarray(v, float) / self.unit]

    def score(self, ref_node: int, src_node: int) -> float:
        return float(self.scores[self.index["reference"][ref_node], self.index["source"][src_node]])

    def could_have_moved(self, conf: ChangesConfig, ref_node: int, src_node: int) -> bool:
        """The depth evidence of a move: one of the two places seen vacated, neither seen still
        holding the object (on ``veto_observed`` of its points, mostly in place)."""
        places = (self.ref_places[ref_node], self.src_places[src_node])
        return any(p.vacated(conf) for p in places) and not any(p.occupied(conf, conf.veto_observed) for p in places)

    def distinct(
        self,
        conf: ChangesConfig,
        ref_node: int,
        src_node: int,
        members: dict[str, list[int]] | None = None,
        covered: dict[str, set[int]] | None = None,
    ) -> bool:
        """Whether the two nodes look more alike than either looks like a *rival* by ``min_margin``:
        another node of the other's capture that could have changed too (``open``), not a part of
        the node it stands in for (within ``part_gap_m`` of it), of the same label under
        ``same_label``. The depth cannot tell a moved object from a removed one whose look-alike
        stands where the other capture did not look; only a clear appearance margin can. The two
        stand for their groups ``members`` (role -> node ids, the pair's node first; default: the
        nodes alone). With ``covered`` (role -> nodes the moves found so far cover) a rival stands
        for its own group too (:meth:`Objects.grow`, from nodes no move covers): a look-alike split into
        parts; without, for itself (the matcher's pairs judged as nodes, as before groups)."""
        members = members or {"reference": [ref_node], "source": [src_node]}
        assert self.objects is not None
        best, labels = self.objects.judge(members)
        points = {"reference": self.ref_points, "source": self.src_points}
        rival_score = -np.inf
        for role, own in (("reference", ref_node), ("source", src_node)):
            for x in sorted(self.open[role] - set(members[role])):
                if touches(points[role][x], points[role][own], conf.part_gap_m):
                    continue
                rival = {**members, role: [x]}
                if covered is not None:
                    pool = self.open[role] - set(members[role]) - covered[role]
                    rival = self.objects.grow(conf, rival, role, pool, points[role])
                score, rival_labels = self.objects.judge(rival)
                if conf.same_label and rival_labels[role] != labels[role]:
                    continue
                rival_score = max(rival_score, score)
        return bool(rival_score < best - conf.min_margin)

    def graph(self, role: str) -> SceneGraph:
        return self.reference if role == "reference" else self.source

    def grouped(self, conf: ChangesConfig, ref_node: int, src_node: int, exclude: dict[str, set[int]]) -> dict | None:
        """The pair judged as objects (module docstring, "Objects in parts"): the source node, then
        the reference node, grown into its group (:meth:`Objects.grow`; ``exclude``: role -> nodes other
        moves cover); role -> the groups' other nodes (the move's parts) when a group grew and the
        two pass the checks a node pair is held to (``same_label``, :meth:`distinct`), else None."""
        members: dict[str, list[int]] = {"reference": [ref_node], "source": [src_node]}
        assert self.objects is not None
        points = {"reference": self.ref_points, "source": self.src_points}
        for role in ("source", "reference"):
            members = self.objects.grow(conf, members, role, self.open[role] - exclude[role], points[role])
        if all(len(ids) == 1 for ids in members.values()):
            return None
        labels = self.objects.judge(members)[1]
        if conf.same_label and labels["reference"] != labels["source"]:
            return None
        if not self.distinct(conf, ref_node, src_node, members, exclude):
            return None
        return {role: sorted(ids[1:]) for role, ids in members.items()}


@dataclass
class _Move:
    """A moved object: its match, who paired it ("matcher" or "changes": leftovers paired by
    appearance) and the other nodes it covers in each capture (over-segmentation)."""

    match: Match
    matched_by: str = "matcher"
    parts: dict[str, list[int]] = field(default_factory=lambda: {"reference": [], "source": []})


def classify_matches(conf: ChangesConfig, scene: _Scene, matches: list[Match]) -> tuple[list[Match], list[_Move]]:
    """The matches laid onto each other (in place; their nodes leave ``scene.open``), and those that
    moved (module docstring): judged as nodes first, then the pairs refused as nodes (labels or
    margin) judged again as objects, each node with its parts (:meth:`_Scene.grouped`); the rest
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
            moved.append(_Move(m))
        else:
            refused.append(m)
    for m in refused:
        covered = _in_moves(moved)
        if m.reference_node in covered["reference"] or m.source_node in covered["source"]:
            continue
        parts = scene.grouped(conf, m.reference_node, m.source_node, covered)
        if parts is not None:
            moved.append(_Move(m, parts=parts))
    return in_place, moved


def fold_parts(conf: ChangesConfig, scene: _Scene, moves: list[_Move], vacated: dict[str, list[int]]) -> list[_Move]:
    """Over-segmentation splits one object into several nodes: a moved pair whose two nodes both
    touch (``part_gap_m``) another moved pair's nodes is folded into the larger pair, and a vacated
    node touching a moved pair's node in its capture is a part of that move. ``vacated``: role ->
    unmatched vacated node ids, the folded ones removed from it in place."""
    points = {"reference": scene.ref_points, "source": scene.src_points}
    kept: list[_Move] = []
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
    conf: ChangesConfig, scene: _Scene, moves: list[_Move], vacated: dict[str, list[int]], used: dict[str, set[int]]
) -> None:
    """A rigid object split into nodes that lie apart (a lamp's shade and its stand, farther than
    ``part_gap_m``) moves as one: a reference node and a source node that no match or move
    explains (``scene.open``), which one of the move's own motions lays onto each other
    (``min_overlay`` within ``overlay_m``), are parts of that move. The motions are the yaws that
    fit the move's nodes (``min_overlay``; a symmetric stand fits several, and only its other part
    tells them apart). Folds into ``moves``, out of ``vacated`` and into ``used`` (role -> nodes
    any move covers) in place."""
    for mv in moves:
        ref_node, src_node = mv.match.reference_node, mv.match.source_node
        up = scene.reference.up
        hypotheses = gravity_pair_hypotheses(
            scene.ref_points[ref_node], scene.src_points[src_node], up, up, conf.overlay_m
        )
        carries = [np.linalg.inv(motion) for motion, fit in hypotheses if fit >= conf.min_overlay]  # ref -> src place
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
    conf: ChangesConfig, matcher: MatcherConfig, scene: _Scene, vacated: dict[str, list[int]], used: dict[str, set[int]]
) -> list[_Move]:
    """Nodes no match explains (``scene.open`` less ``used``: role -> nodes already in a move)
    that look alike, assigned one-to-one (Hungarian) on the appearance score above
    ``matcher.min_score``, each pair judged as a matched one is (:meth:`_Scene.could_have_moved`,
    :meth:`_Scene.distinct`): an object the matcher did not pair, seen gone from one place and
    new at another (or new where the other capture did not look), moved. The pairs leave
    ``vacated`` (role -> unmatched vacated node ids)."""
    R, S = scene.reference, scene.source
    rows = [n.id for n in R.nodes if n.id in scene.open["reference"] and n.id not in used["reference"]]
    cols = [n.id for n in S.nodes if n.id in scene.open["source"] and n.id not in used["source"]]
    if not rows or not cols:
        return []
    score = np.array([[scene.score(r, c) for c in cols] for r in rows])
    allowed = np.array([[scene.could_have_moved(conf, r, c) for c in cols] for r in rows], bool)
    if conf.same_label:
        allowed &= np.array([[R.node(r).label == S.node(c).label for c in cols] for r in rows], bool)
    score = np.where(allowed, score, -1.0)
    out = []
    for a, b in zip(*linear_sum_assignment(-score)):
        r, c = rows[a], cols[b]
        if score[a, b] < matcher.min_score or not scene.distinct(conf, r, c, covered=used):
            continue
        out.append(
            _Move(Match(r, c, R.node(r).label, S.node(c).label, float(score[a, b]), False), matched_by="changes")
        )
        for role, node_id in (("reference", r), ("source", c)):
            if node_id in vacated[role]:
                vacated[role].remove(node_id)
    return out


def _moved_entry(conf: ChangesConfig, scene: _Scene, mv: _Move) -> dict:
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


def _unmatched_entry(conf: ChangesConfig, scene: _Scene, role: str, node_id: int) -> dict:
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


def _in_moves(moves: list[_Move]) -> dict[str, set[int]]:
    """role -> the nodes the moves cover (their match's and their parts)."""
    return {
        "reference": {mv.match.reference_node for mv in moves} | {i for mv in moves for i in mv.parts["reference"]},
        "source": {mv.match.source_node for mv in moves} | {i for mv in moves for i in mv.parts["source"]},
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
    scene = _Scene.build(cc, conf.matcher, reference, source, np.asarray(reg.transform, float), float(reg.scale))
    in_place, moves = classify_matches(cc, scene, corr.matches)
    covered = _in_moves(moves)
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
    used = _in_moves(moves)
    fold_rigid_parts(cc, scene, moves, vacated, used)  # parts of the matcher's moves before any leftover pairs
    if cc.repair_leftovers:
        leftovers = fold_parts(cc, scene, pair_leftovers(cc, conf.matcher, scene, vacated, used), vacated)
        used = _in_moves(moves + leftovers)
        fold_rigid_parts(cc, scene, leftovers, vacated, used)
        moves += leftovers
    taken = {r: taken[r] | covered for r, covered in _in_moves(moves).items()}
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
