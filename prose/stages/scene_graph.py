"""The object-level scene graph of one capture (method.md §4.5-4.6) and its artifact layout.

A node id is the fused id: the same integer names the node in the graph, in the fused label
maps, in correspondences and in registration. Everything is in the capture's own world frame.

Artifact: ``scene_graph.json`` (the document returned to users, :meth:`SceneGraph.to_json`) and
``scene_graph.npz`` with ``points (N,3) float32``, ``colors (N,3) uint8`` and
``point_node (N,) int32`` (the fused points of every node, downsampled cloud resolution).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from prose.io.artifacts import read_npz, write_json, write_npz

SCHEMA_VERSION = 1


@dataclass
class OBB:
    """Oriented bounding box. rotation: (3,3), columns are the box axes (world frame);
    extent: (3,) full side lengths along those axes, metres; center: (3,) world frame."""

    center: np.ndarray
    rotation: np.ndarray
    extent: np.ndarray

    def to_json(self, digits: int | None = 5) -> dict:
        return {
            "center": _r(self.center, digits),
            "rotation": _r(self.rotation, digits),
            "extent": _r(self.extent, digits),
        }

    @classmethod
    def from_json(cls, d: dict) -> OBB:
        return cls(np.asarray(d["center"], float), np.asarray(d["rotation"], float), np.asarray(d["extent"], float))


@dataclass
class Node:
    """One fused object instance.

    centroid: (3,) world frame; height: centroid along ``up`` above the floor, metres;
    color: (3,) mean RGB in [0, 1]; frames: indices of the frames where it is visible;
    best_frame: the frame with its largest mask area.
    """

    id: int
    label: str
    centroid: np.ndarray
    obb: OBB
    n_points: int
    frames: list[int]
    best_frame: int
    height: float
    color: np.ndarray
    score: float = 1.0

    def to_json(self, digits: int | None = 5) -> dict:
        return {
            "id": int(self.id),
            "label": self.label,
            "centroid": _r(self.centroid, digits),
            "obb": self.obb.to_json(digits),
            "n_points": int(self.n_points),
            "frames": [int(f) for f in self.frames],
            "best_frame": int(self.best_frame),
            "height": _f(self.height, digits),
            "color": _r(self.color, digits),
            "score": _f(self.score, digits),
        }

    @classmethod
    def from_json(cls, d: dict) -> Node:
        return cls(
            id=int(d["id"]),
            label=str(d["label"]),
            centroid=np.asarray(d["centroid"], float),
            obb=OBB.from_json(d["obb"]),
            n_points=int(d["n_points"]),
            frames=[int(f) for f in d["frames"]],
            best_frame=int(d["best_frame"]),
            height=float(d["height"]),
            color=np.asarray(d["color"], float),
            score=float(d.get("score", 1.0)),
        )


@dataclass
class Edge:
    """Undirected edge stored once (source < target); relation describes source w.r.t. target:
    'above' / 'below' along up when the vertical offset dominates, else 'near'."""

    source: int
    target: int
    distance: float
    relation: str

    def to_json(self, digits: int | None = 5) -> dict:
        return {
            "source": int(self.source),
            "target": int(self.target),
            "distance": _f(self.distance, digits),
            "relation": self.relation,
        }


@dataclass
class SceneGraph:
    """Nodes, edges, the up vector used (unit, world frame) and the floor height along it."""

    nodes: list[Node]
    edges: list[Edge]
    up: np.ndarray
    floor_height: float
    points: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.float32))
    colors: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.uint8))
    point_node: np.ndarray = field(default_factory=lambda: np.zeros((0,), np.int32))
    up_source: str = "bundle"

    def node(self, node_id: int) -> Node:
        for n in self.nodes:
            if n.id == node_id:
                return n
        raise KeyError(f"no node with id {node_id}")

    def node_points(self, node_id: int) -> np.ndarray:
        """(n, 3) float32 fused points of one node, world frame."""
        return self.points[self.point_node == node_id]

    def to_json(self, digits: int | None = 5) -> dict:
        """The scene graph document, its floats rounded to ``digits`` (the result's); None: exact
        (the stage artifact, so that a graph loads back as it was made: a worker that reads it
        computes what the process that made it would have)."""
        return {
            "schema_version": SCHEMA_VERSION,
            "up": _r(self.up, digits),
            "up_source": self.up_source,
            "floor_height": _f(self.floor_height, digits),
            "nodes": [n.to_json(digits) for n in self.nodes],
            "edges": [e.to_json(digits) for e in self.edges],
        }

    @classmethod
    def from_json(cls, d: dict, arrays: dict[str, np.ndarray] | None = None) -> SceneGraph:
        arrays = arrays or {}
        return cls(
            nodes=[Node.from_json(n) for n in d["nodes"]],
            edges=[
                Edge(int(e["source"]), int(e["target"]), float(e["distance"]), str(e["relation"])) for e in d["edges"]
            ],
            up=np.asarray(d["up"], float),
            floor_height=float(d["floor_height"]),
            points=arrays.get("points", np.zeros((0, 3), np.float32)),
            colors=arrays.get("colors", np.zeros((0, 3), np.uint8)),
            point_node=arrays.get("point_node", np.zeros((0,), np.int32)),
            up_source=str(d.get("up_source", "bundle")),
        )

    def save(self, directory: str | Path) -> None:
        directory = Path(directory)
        write_npz(directory / "scene_graph.npz", points=self.points, colors=self.colors, point_node=self.point_node)
        write_json(directory / "scene_graph.json", self.to_json(digits=None))

    @classmethod
    def load(cls, directory: str | Path) -> SceneGraph:
        directory = Path(directory)
        arrays = read_npz(directory / "scene_graph.npz")
        return cls.from_json(json.loads((directory / "scene_graph.json").read_text()), arrays)


def _r(a: np.ndarray, nd: int | None = 5) -> list:
    a = np.asarray(a, dtype=float)
    return (a if nd is None else np.round(a, nd)).tolist()


def _f(x: float, nd: int | None = 5) -> float:
    return float(x) if nd is None else round(float(x), nd)
