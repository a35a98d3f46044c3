"""Objects in parts (change detection, :mod:`prose.stages.changes`): groups of nodes of the two
captures' scene graphs taken as one object each, and grown where segmentation split an object
in one capture and not in the other.

Segmentation may split an object in one capture and not in the other: a plant seen whole in the
reference ("gray": its pot and leaves together) is green leaves and a purple pot 15 cm apart in
the source. As nodes the two disagree in label and box; as objects (the leaves with the pot)
they are the one plant. A group is scored as one node (:func:`merged`: the union's points,
colours, box, height; its label the colour word of its mean colour when its parts are named by
colour, :func:`group_label`) with the matcher's appearance score
(:func:`~prose.stages.correspondence.appearance.appearance_scores`). A group grows
(:meth:`Objects.grow`) by nearby nodes, the one that raises the pair's score most first, while
one does.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
from scipy.spatial import cKDTree

from prose.config import ChangesConfig, MatcherConfig
from prose.stages.correspondence.appearance import appearance_scores
from prose.stages.fusion import pca_obb
from prose.stages.scene_graph import SceneGraph
from prose.stages.segmentation import COLOR_WORDS, color_name

ROLES = ("reference", "source")


class Objects:
    """The two captures' graphs (role -> graph), the matcher's appearance weights and the scale
    (reference units per source unit); groups made and judged once (role -> node ids, each
    group's first node the pair's)."""

    def __init__(self, graphs: dict[str, SceneGraph], matcher: MatcherConfig, scale: float) -> None:
        self.graphs, self.matcher, self.scale = graphs, matcher, scale
        self._judged: dict = {}  # (reference ids, source ids) -> judge()
        self._objects: dict = {}  # (role, node ids) -> obj()
        self._rows: dict = {}  # role -> node id -> indices of its points in the graph

    def judge(self, members: dict[str, list[int]]) -> tuple[float, dict[str, str]]:
        """The appearance score of two groups of nodes (role -> node ids), each taken as one object
        (:func:`merged`), and their labels (role -> label)."""
        key = tuple(tuple(members[role]) for role in ROLES)
        if key not in self._judged:
            objects = {role: self.obj(role, ids) for role, ids in members.items()}
            score = appearance_scores(self.matcher, objects["reference"], objects["source"], self.scale)
            self._judged[key] = float(score[0, 0]), {role: g.nodes[0].label for role, g in objects.items()}
        return self._judged[key]

    def obj(self, role: str, members: list[int]) -> SceneGraph:
        """The nodes ``members`` of the ``role`` capture as one object (:func:`merged`), made once."""
        key = (role, tuple(members))
        if key not in self._objects:
            graph = self.graphs[role]
            if role not in self._rows:
                order = np.argsort(graph.point_node, kind="stable")
                ids = [n.id for n in graph.nodes]
                cuts = np.searchsorted(graph.point_node[order], [*ids, np.iinfo(np.int32).max])
                self._rows[role] = {i: order[cuts[k] : cuts[k + 1]] for k, i in enumerate(ids)}
            rows = np.concatenate([self._rows[role][i] for i in members])
            self._objects[key] = merged(graph, members, rows)
        return self._objects[key]

    def grow(
        self,
        conf: ChangesConfig,
        members: dict[str, list[int]],
        role: str,
        pool: set[int],
        points: dict[int, np.ndarray],
    ) -> dict[str, list[int]]:
        """``members[role]`` (its first node the pair's) grown by nodes of ``pool`` (of its capture)
        of ``min_points`` or more within the other group's size (its box's longest side) of that
        node, one at a time, the one that raises the pair's appearance score (:meth:`judge`) most,
        while one does: an object segmentation split into parts in this capture and not in the
        other. ``points``: node id -> the role's node points, for the distances."""
        other = "reference" if role == "source" else "source"
        own = members[role][0]
        partner = self.obj(other, members[other]).nodes[0]
        reach = float(np.max(partner.obb.extent)) * (self.scale if other == "source" else 1.0)
        lo, hi = points[own].min(axis=0), points[own].max(axis=0)
        candidates = [
            x
            for x in sorted(pool - set(members[role]))
            if len(points[x]) >= conf.min_points
            and np.all(points[x].min(axis=0) <= hi + reach)
            and np.all(points[x].max(axis=0) >= lo - reach)
            and touches(points[x], points[own], reach)
        ]
        best = self.judge(members)[0]
        while candidates:
            score, x = max((self.judge({**members, role: [*members[role], x]})[0], x) for x in candidates)
            if score <= best:
                break
            best, members = score, {**members, role: [*members[role], x]}
            candidates.remove(x)
        return members


def touches(a: np.ndarray, b: np.ndarray, gap: float) -> bool:
    """Whether a point of ``a`` lies within ``gap`` of one of ``b``."""
    return bool(len(a) and len(b) and np.isfinite(cKDTree(b).query(a, distance_upper_bound=gap)[0]).any())


def merged(graph: SceneGraph, members: list[int], rows: np.ndarray) -> SceneGraph:
    """A graph of one node: the nodes ``members`` of ``graph`` (their points: ``rows``) as one
    object, with the id of the first, the union's points, colours, box, height and label
    (:func:`group_label`)."""
    p, rgb = graph.points[rows].astype(np.float64), graph.colors[rows]
    first = graph.node(members[0])
    if len(members) == 1:
        node = first
    else:
        centroid, color = p.mean(axis=0), rgb.mean(axis=0) / 255.0
        node = replace(
            first,
            label=group_label([graph.node(i) for i in members], color),
            centroid=centroid,
            obb=pca_obb(p),
            n_points=len(p),
            height=float(centroid @ graph.up - graph.floor_height),
            color=color,
        )
    owner = np.full(len(p), members[0], np.int32)
    return replace(graph, nodes=[node], edges=[], points=p.astype(np.float32), colors=rgb, point_node=owner)


def group_label(parts: list, color: np.ndarray) -> str:
    """The label of an object split into ``parts`` (nodes): the segmentation's colour word of the
    union's mean ``color`` when every part is named by colour (the geometric segmentation's
    "*colour* object"), else the one label they share, else the largest part's."""
    if all(n.label.endswith(" object") and n.label.split(" ", 1)[0] in COLOR_WORDS for n in parts):
        return f"{color_name(color)} object"
    labels = {n.label for n in parts}
    return labels.pop() if len(labels) == 1 else max(parts, key=lambda n: n.n_points).label
