"""Change detection's rules on ray-cast rooms (prose.stages.changes): a moved object the matcher
paired with another object is still found, a look-alike the reference did not see makes the
pairing a guess (the object is reported removed, not moved to a guessed place), a rigid object
split into parts that lie apart moves as one, an object segmented into parts in one capture only
is judged as one object, a removal needs a clearly empty place, and the bench
scores a moved object the source never shows as removed (prose.eval.change_metrics.shown_changes)."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from prose.config import build_config
from prose.eval.change_metrics import shown_changes
from prose.stages import changes, places
from prose.stages.correspondence.correspondences import Correspondences, Match
from prose.stages.geometry import Geometry
from prose.stages.scene_graph import OBB, Node, SceneGraph
from prose.stages.segmentation import color_name
from tests.helpers import box_surface

F, SIZE = 40.0, 80  # focal length (px) and image side: a 90 degree field of view
UP = np.array([0.0, -1.0, 0.0])  # OpenCV camera axes (y down); the floor is y = 1
ROOM = (np.array([-4.0, -2.0, -4.0]), np.array([4.0, 1.0, 4.0]))
FRONT = np.eye(4)  # a camera at the origin looking along +z
BACK = np.diag([-1.0, 1.0, -1.0, 1.0])  # the same camera turned to look along -z


def box(center, size) -> tuple[np.ndarray, np.ndarray]:
    c, s = np.asarray(center, float), np.asarray(size, float)
    return c - s / 2, c + s / 2


def raycast(boxes: list[tuple[np.ndarray, np.ndarray]], cams: list[np.ndarray]) -> Geometry:
    """The geometry of a room (ROOM's walls, floor and ceiling) holding ``boxes`` (lo, hi), seen
    by ``cams`` (cam_to_world): pixel (u, v) of each frame sees the first surface on its ray
    through the pixel's centre, and every pixel has depth."""
    v, u = np.mgrid[0:SIZE, 0:SIZE]
    rays = np.stack([(u.ravel() + 0.5 - SIZE / 2) / F, (v.ravel() + 0.5 - SIZE / 2) / F, np.ones(SIZE * SIZE)], 1)
    points, depths = [], []
    with np.errstate(divide="ignore", invalid="ignore"):
        for c2w in cams:
            d, o = rays @ c2w[:3, :3].T, c2w[:3, 3]
            t = np.min(np.maximum((ROOM[0] - o) / d, (ROOM[1] - o) / d), axis=1)  # leaving the room
            for lo, hi in boxes:
                t1, t2 = (lo - o) / d, (hi - o) / d
                near, far = np.max(np.minimum(t1, t2), axis=1), np.min(np.maximum(t1, t2), axis=1)
                t = np.where((near <= far) & (near > 0), np.minimum(t, near), t)
            points.append(o + t[:, None] * d)
            depths.append(t)  # the camera ray has z = 1: t is the pixel's z-depth
    pts = np.concatenate(points).astype(np.float32)
    n, frames = len(pts), len(cams)
    K = np.array([[F, 0, SIZE / 2], [0, F, SIZE / 2], [0, 0, 1]])
    return Geometry(
        pixel_down=np.arange(n, dtype=np.int32).reshape(frames, SIZE, SIZE),
        pixel_depth=np.stack(depths).astype(np.float32).reshape(frames, SIZE, SIZE),
        down_points=pts,
        down_colors=np.zeros((n, 3), np.uint8),
        down_counts=np.ones(n, np.int32),
        intrinsics=np.tile(K, (frames, 1, 1)),
        cam_to_world=np.stack(cams),
        up=UP,
        floor_height=-1.0,
        image_size=(SIZE, SIZE),
        n_frames=frames,
        down_voxel=0.02,
        pixel_stride=1,
        n_points=n,
        up_source="bundle",
        metric=True,
        backend="test",
    )


def capture(
    objects: dict[int, tuple[str, tuple, tuple, tuple]], cams: list[np.ndarray], extra: dict | None = None
) -> SimpleNamespace:
    """A parsed capture (its ``graph`` and ``geometry``) of a room holding ``objects``: node id ->
    (label, centre, size, RGB in 0-255), each object one box and one node of the points of its
    surface a camera could see, plus ``extra`` (node id -> (n, 3) points) in its node."""
    nodes, points, colors, owner = [], [], [], []
    for node_id, (label, center, size, rgb) in objects.items():
        p = box_surface(center, size)
        p = p[p[:, 1] < center[1] + size[1] / 2 - 1e-6]  # no bottom face: no camera sees it, no node has it
        p = np.concatenate([p, (extra or {}).get(node_id, np.zeros((0, 3)))]).astype(np.float32)
        c = p.mean(axis=0)
        height = float(c @ UP + 1.0)
        extent = np.ptp(p, axis=0)
        nodes.append(Node(node_id, label, c, OBB(c, np.eye(3), extent), len(p), [0], 0, height, np.array(rgb) / 255))
        points.append(p)
        colors.append(np.tile(np.array(rgb, np.uint8), (len(p), 1)))
        owner.append(np.full(len(p), node_id, np.int32))
    graph = SceneGraph(nodes, [], UP, -1.0, np.concatenate(points), np.concatenate(colors), np.concatenate(owner))
    return SimpleNamespace(graph=graph, geometry=raycast([box(c, s) for _, c, s, _ in objects.values()], cams))


REGISTERED = SimpleNamespace(valid=True, transform=np.eye(4), scale=1.0)  # both captures share one frame
TABLE = ("table", (-1.0, 0.6, 2.5), (0.8, 0.8, 0.6), (150, 90, 40))  # stays, in both captures' view
CHAIR = ("chair", (0.0, 0.75, 3.2), (0.5, 0.5, 0.5), (30, 30, 200))  # stays
BOX_AT = {"old": (1.2, 0.7, 2.5), "new": (1.2, 0.7, -2.5), "twin": (-1.2, 0.7, -2.5)}  # "new", "twin": behind


def boxed(where: str) -> tuple:
    return ("box", BOX_AT[where], (0.4, 0.6, 0.4), (120, 120, 120))


def match(ref: SimpleNamespace, src: SimpleNamespace, r: int, s: int, score: float = 0.9) -> Match:
    return Match(r, s, ref.graph.node(r).label, src.graph.node(s).label, score, True)


def detect(ref, src, pairs: list[tuple[int, int]]) -> dict:
    corr = Correspondences([match(ref, src, r, s) for r, s in pairs], "test")
    return changes.detect(build_config(), ref, src, corr, REGISTERED)


def moved_pairs(block: dict) -> list[tuple[int, int]]:
    return [(e["reference_node"], e["source_node"]) for e in block["moved"]]


def test_a_moved_object_the_matcher_paired_with_another_object_is_still_found():
    """The box moved behind the reference camera (the source's second view saw it, the reference
    never looked there): its old place was seen empty, its new place is unobserved. The matcher
    paired it with the chair, which the source saw still in place: that pair is a wrong match, and
    the box pairs with its own new node by appearance, as a matched pair would be judged."""
    ref = capture({0: TABLE, 1: CHAIR, 2: boxed("old")}, [FRONT])
    src = capture({10: TABLE, 11: CHAIR, 12: boxed("new")}, [FRONT, BACK])
    block = detect(ref, src, [(0, 10), (2, 11)])
    assert block["evaluated"] is True
    assert moved_pairs(block) == [(2, 12)], block["moved"]
    entry = block["moved"][0]
    assert entry["matched_by"] == "changes" and entry["reference_place"]["free"] >= build_config().changes.min_free
    np.testing.assert_allclose(entry["translation"], [0.0, 0.0, -5.0], atol=0.1)
    # The box's old place is the move's, not a removal; the chair's wrong pair is no move.
    assert block["removed"] == [] and block["added"] == []
    assert [0, 10] in block["in_place"] and 11 not in {e["source_node"] for e in block["moved"]}


def test_a_look_alike_the_reference_did_not_see_makes_the_pairing_a_guess():
    """The source saw two identical boxes where the reference never looked, and the box's old place
    empty. Either could be the box (the other one stood there all along): the matcher's pick is
    a guess, so nothing is reported moved and the box is reported removed, its place seen empty."""
    ref = capture({0: TABLE, 2: boxed("old")}, [FRONT])
    src = capture({10: TABLE, 12: boxed("new"), 13: boxed("twin")}, [FRONT, BACK])
    for pick in (12, 13):
        block = detect(ref, src, [(0, 10), (2, pick)])
        assert block["moved"] == [], block["moved"]
        assert [e["reference_node"] for e in block["removed"]] == [2]
    # Without the twin the same pair is reported moved.
    alone = capture({10: TABLE, 12: boxed("new")}, [FRONT, BACK])
    assert moved_pairs(detect(ref, alone, [(0, 10), (2, 12)])) == [(2, 12)]


def test_a_rigid_object_in_parts_that_lie_apart_moves_as_one():
    """A lamp whose segmentation split the stand from the shade (15 cm apart, more than
    part_gap_m): the matcher paired the stands only. The move's own motion lays the reference
    shade onto the source shade, so both shades are parts of the one move, not removed and added."""
    stand, shade = ((0.06, 1.0, 0.06), (20, 20, 20)), ((0.3, 0.25, 0.3), (200, 180, 60))

    def lamp(x: float, z: float) -> dict:
        return {
            "stand": ("lamp", (x, 0.5, z), *stand),
            "shade": ("lamp shade", (x, -0.275, z), *shade),
        }

    old, new = lamp(1.0, 2.8), lamp(-1.5, 2.2)  # both places in both captures' view
    ref = capture({0: TABLE, 1: old["stand"], 2: old["shade"]}, [FRONT])
    src = capture({10: TABLE, 11: new["stand"], 12: new["shade"]}, [FRONT])
    block = detect(ref, src, [(0, 10), (1, 11)])
    assert moved_pairs(block) == [(1, 11)], block["moved"]
    assert block["moved"][0]["parts"] == {"reference": [2], "source": [12]}
    assert block["removed"] == [] and block["added"] == []
    # The matcher paired the shades too: still one lamp moved, one entry.
    block = detect(ref, src, [(0, 10), (1, 11), (2, 12)])
    assert len(block["moved"]) == 1, block["moved"]
    entry = block["moved"][0]
    assert {entry["reference_node"], *entry["parts"]["reference"]} == {1, 2}
    assert {entry["source_node"], *entry["parts"]["source"]} == {11, 12}
    assert block["removed"] == [] and block["added"] == []


def test_a_removal_needs_its_place_seen_free_on_removed_min_free_of_its_points():
    """The box is gone in the source, its place seen empty. A node that also holds points of the
    wall behind it (a third as many: seen in place) is seen free on about 0.75 of its points:
    vacated (min_free 0.6), but not clearly enough to report a removal on the depth alone."""
    y, x = np.mgrid[0.4:1.0:0.02, 1.0:1.4:0.02]
    wall = np.stack([x.ravel(), y.ravel(), np.full(x.size, 4.0)], 1)  # on the wall at z = 4, behind the box
    src = capture({10: TABLE}, [FRONT])
    clear = capture({0: TABLE, 2: boxed("old")}, [FRONT])
    assert [e["reference_node"] for e in detect(clear, src, [(0, 10)])["removed"]] == [2]
    n_box = len(clear.graph.node_points(2))
    mixed = capture({0: TABLE, 2: boxed("old")}, [FRONT], extra={2: wall[: n_box // 3]})
    block = detect(mixed, src, [(0, 10)])
    free = places.place(mixed.graph.node_points(2), src.geometry, np.eye(4), build_config().changes).free
    assert build_config().changes.min_free <= free < build_config().changes.removed_min_free, free
    assert block["removed"] == [] and 2 not in block["unobserved"]["reference"]


POT, LEAVES = ((0.3, 0.3, 0.3), (130, 40, 150)), ((0.4, 0.35, 0.4), (50, 130, 50))  # 15 cm apart


def plant(where: str) -> dict:
    """A potted plant at ``BOX_AT[where]``: a purple pot on the floor and green leaves 15 cm above
    it (farther than part_gap_m: the stem between them is too thin for the depth)."""
    x, _, z = BOX_AT[where]
    return {"pot": ("purple object", (x, 0.85, z), *POT), "leaves": ("green object", (x, 0.375, z), *LEAVES)}


def joined(cap: SimpleNamespace, keep: int, other: int) -> SimpleNamespace:
    """``cap`` with node ``other`` segmented into node ``keep``: one node of both boxes' points,
    named by the colour word of their mean colour, as the geometric segmentation names a node."""
    g = cap.graph
    owner = np.where(g.point_node == other, keep, g.point_node).astype(np.int32)
    p, rgb = g.points[owner == keep], g.colors[owner == keep].mean(axis=0) / 255
    c = p.mean(axis=0)
    node = Node(
        keep,
        f"{color_name(rgb)} object",
        c,
        OBB(c, np.eye(3), np.ptp(p, axis=0)),
        len(p),
        [0],
        0,
        float(c @ UP + 1.0),
        rgb,
    )
    nodes = [node if n.id == keep else n for n in g.nodes if n.id != other]
    graph = SceneGraph(nodes, [], UP, -1.0, g.points, g.colors, owner)
    return SimpleNamespace(graph=graph, geometry=cap.geometry)


def test_an_object_segmented_into_parts_in_one_capture_only_is_judged_as_one_object():
    """The reference saw the plant as one node (gray: its pot and leaves together), the source,
    where it moved behind the reference camera, as two (a purple pot, green leaves, 15 cm apart).
    The matcher paired the plant with the leaves: as nodes their labels differ and their boxes do
    not compare, as objects (the leaves with the pot) they are the one plant, moved. A look-alike
    plant the reference did not see makes the pairing a guess again."""
    old, new, twin = plant("old"), plant("new"), plant("twin")
    ref = joined(capture({0: TABLE, 2: old["pot"], 3: old["leaves"]}, [FRONT]), 2, 3)
    src = capture({10: TABLE, 12: new["pot"], 13: new["leaves"]}, [FRONT, BACK])
    assert ref.graph.node(2).label == "gray object" != src.graph.node(13).label
    block = detect(ref, src, [(0, 10), (2, 13)])
    assert moved_pairs(block) == [(2, 13)], block["moved"]
    entry = block["moved"][0]
    assert entry["parts"] == {"reference": [], "source": [12]} and entry["matched_by"] == "matcher"
    np.testing.assert_allclose(entry["translation"], [0.0, 0.0, -5.0], atol=0.1)
    assert block["removed"] == [] and block["added"] == []
    # As nodes only (the source's plant one node whose colour is not the reference's): removed.
    solid = capture({10: TABLE, 12: ("green object", (1.2, 0.6, -2.5), (0.4, 0.8, 0.4), (50, 130, 50))}, [FRONT, BACK])
    assert detect(ref, solid, [(0, 10), (2, 12)])["moved"] == []
    # A second plant where the reference never looked, whole in the source (its node gray too).
    both = joined(
        capture({10: TABLE, 12: new["pot"], 13: new["leaves"], 14: twin["pot"], 15: twin["leaves"]}, [FRONT, BACK]),
        14,
        15,
    )
    block = detect(ref, both, [(0, 10), (2, 13)])
    assert block["moved"] == [] and [e["reference_node"] for e in block["removed"]] == [2], block


def test_an_object_in_parts_the_matcher_did_not_pair_is_found_as_one_object():
    """The same plant, the matcher pairing only the tables: as nodes no leftover pair shares a
    label (gray against purple and green), as objects the plant and the source's pot with its
    leaves are one, moved. With the look-alike plant the pairing is a guess again: removed."""
    old, new, twin = plant("old"), plant("new"), plant("twin")
    ref = joined(capture({0: TABLE, 2: old["pot"], 3: old["leaves"]}, [FRONT]), 2, 3)
    src = capture({10: TABLE, 12: new["pot"], 13: new["leaves"]}, [FRONT, BACK])
    block = detect(ref, src, [(0, 10)])
    assert [e["reference_node"] for e in block["moved"]] == [2], block["moved"]
    entry = block["moved"][0]
    assert entry["matched_by"] == "changes" and entry["parts"]["reference"] == []
    assert {entry["source_node"], *entry["parts"]["source"]} == {12, 13}
    assert entry["confidence"] >= build_config().matcher.min_score * build_config().changes.min_free
    np.testing.assert_allclose(entry["translation"], [0.0, 0.0, -5.0], atol=0.1)
    assert block["removed"] == [] and block["added"] == []
    both = joined(
        capture({10: TABLE, 12: new["pot"], 13: new["leaves"], 14: twin["pot"], 15: twin["leaves"]}, [FRONT, BACK]),
        14,
        15,
    )
    block = detect(ref, both, [(0, 10)])
    assert block["moved"] == [] and [e["reference_node"] for e in block["removed"]] == [2], block


def _graph(sizes: dict[int, int]) -> SceneGraph:
    """A scene graph whose node ``i`` has ``sizes[i]`` points (nothing else is read)."""
    owner = np.concatenate([np.full(n, i, np.int32) for i, n in sizes.items()])
    nodes = [
        Node(i, "x", np.zeros(3), OBB(np.zeros(3), np.eye(3), np.ones(3)), n, [], 0, 0.0, np.zeros(3))
        for i, n in sizes.items()
    ]
    return SceneGraph(
        nodes, [], UP, 0.0, np.zeros((len(owner), 3), np.float32), np.zeros((len(owner), 3), np.uint8), owner
    )


def test_the_bench_scores_a_moved_object_the_source_never_shows_as_removed():
    """gt.json's moved objects 5 (a node in both captures), 6 (only a fragment of 40 points in the
    source: change detection lists it as small) and 7 (no node in the source): only 5 can be
    reported moved; 6 and 7 have no counterpart in the source, which is what removed means."""
    conf = build_config().changes
    parsed = (SimpleNamespace(graph=_graph({0: 500, 1: 500, 2: 500})), SimpleNamespace(graph=_graph({10: 500, 11: 40})))
    node_gt = ({0: 5, 1: 6, 2: 7}, {10: 5, 11: 6})
    shown = shown_changes({"moved": [5, 6, 7], "removed": [9]}, parsed, node_gt, conf)
    assert shown == {"moved": [5], "removed": [6, 7, 9]}
