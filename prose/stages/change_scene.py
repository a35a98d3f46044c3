"""The two captures as change detection (:mod:`prose.stages.changes`) sees them: each node's
points in the reference frame, its place tested against the other capture's depth
(:mod:`prose.stages.places`), the appearance scores, the nodes that could have changed, and the
rules a pair of nodes (or of groups, :mod:`prose.stages.objects`) is held to before it is called
a move (:meth:`Scene.could_have_moved`, :meth:`Scene.distinct`, :meth:`Scene.grouped`); and a
move (:class:`Move`) with the nodes it covers."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from prose.config import ChangesConfig, MatcherConfig
from prose.stages.correspondence.appearance import appearance_scores
from prose.stages.correspondence.correspondences import Match
from prose.stages.objects import Objects, touches
from prose.stages.parsed import ParsedCapture
from prose.stages.places import Place, place
from prose.stages.registration.scoring import subsample
from prose.stages.scene_graph import SceneGraph
from prose.transforms import transform_points


@dataclass
class Scene:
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
    index: dict[str, dict[int, int]]  # role -> node id -> row / column of scores
    scale: float  # reference units per source unit (the registration's), for appearance lengths
    objects: Objects  # groups of nodes judged as objects (prose.stages.objects)

    @classmethod
    def build(
        cls,
        conf: ChangesConfig,
        matcher: MatcherConfig,
        reference: ParsedCapture,
        source: ParsedCapture,
        T: np.ndarray,
        scale: float,
    ) -> Scene:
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

    def grouped(
        self,
        conf: ChangesConfig,
        ref_node: int,
        src_node: int,
        exclude: dict[str, set[int]],
        roles: tuple[str, ...] = ("source", "reference"),
    ) -> dict | None:
        """The pair judged as objects (module docstring, "Objects in parts"): the node of each of
        ``roles`` in turn (the source's, then the reference's) grown into its group
        (:meth:`Objects.grow`; ``exclude``: role -> nodes other moves cover); role -> the groups'
        other nodes (the move's parts) when a group grew and the two pass the checks a node pair is
        held to (``same_label``, :meth:`distinct`), else None."""
        members: dict[str, list[int]] = {"reference": [ref_node], "source": [src_node]}
        points = {"reference": self.ref_points, "source": self.src_points}
        for role in roles:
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
class Move:
    """A moved object: its match, who paired it ("matcher" or "changes": leftovers paired by
    appearance) and the other nodes it covers in each capture (over-segmentation)."""

    match: Match
    matched_by: str = "matcher"
    parts: dict[str, list[int]] = field(default_factory=lambda: {"reference": [], "source": []})


def in_moves(moves: list[Move]) -> dict[str, set[int]]:
    """role -> the nodes the moves cover (their match's and their parts)."""
    return {
        "reference": {mv.match.reference_node for mv in moves} | {i for mv in moves for i in mv.parts["reference"]},
        "source": {mv.match.source_node for mv in moves} | {i for mv in moves for i in mv.parts["source"]},
    }
