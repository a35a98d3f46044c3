"""Change detection (prose.stages.changes): depth votes on a known camera, the object's own motion,
no changes without a valid registration, and moved objects found on a rendered synthetic pair."""

from __future__ import annotations

import json

import numpy as np
import pytest

from prose.config import ChangesConfig, build_config, with_overrides
from prose.eval.change_metrics import gt_object_points, node_objects
from prose.stages import changes, places
from prose.stages.geometry import Geometry
from tests.helpers import box_surface
from tests.report_pair import parsed_pair

F, SIZE = 20.0, 40  # focal length (px) and image side of the test camera


def wall_geometry(depth: float = 2.0, stride: int = 1) -> Geometry:
    """One camera at the origin looking along +z (OpenCV axes) at a wall ``depth`` metres away:
    every pixel has depth, pixel (u, v) sees the wall point on its ray through its centre; with
    ``stride`` > 1 the index holds every stride-th pixel of every stride-th row."""
    v, u = np.mgrid[0:SIZE, 0:SIZE]
    x = (u.ravel() + 0.5 - SIZE / 2) / F * depth
    y = (v.ravel() + 0.5 - SIZE / 2) / F * depth
    points = np.stack([x, y, np.full_like(x, depth)], axis=1).astype(np.float32)
    o = stride // 2
    grid = np.arange(len(points), dtype=np.int32).reshape(1, SIZE, SIZE)[:, o::stride, o::stride]
    points = points[grid.ravel()]
    n = len(points)
    K = np.array([[F, 0, SIZE / 2], [0, F, SIZE / 2], [0, 0, 1]])
    return Geometry(
        pixel_down=np.arange(n, dtype=np.int32).reshape(grid.shape),
        pixel_depth=np.full(grid.shape, depth, np.float32),
        down_points=points,
        down_colors=np.zeros((n, 3), np.uint8),
        down_counts=np.ones(n, np.int32),
        intrinsics=K[None],
        cam_to_world=np.eye(4)[None],
        up=np.array([0.0, -1.0, 0.0]),
        floor_height=0.0,
        image_size=(SIZE, SIZE),
        n_frames=1,
        down_voxel=0.02,
        pixel_stride=stride,
        n_points=n,
        up_source="bundle",
        metric=True,
        backend="test",
    )


@pytest.mark.parametrize("stride", [1, 2])
def test_depth_votes_in_place_free_occluded_and_outside(stride):
    conf = ChangesConfig()
    geo = wall_geometry(2.0, stride)
    points = np.array(
        [
            [0.0, 0.0, 2.0],  # on the wall: in place
            [0.0, 0.0, 1.0],  # the camera saw the wall behind it: free
            [0.0, 0.0, 3.0],  # behind the wall: occluded, no vote
            [5.0, 0.0, 2.0],  # outside the image: no vote
            [0.0, 0.0, -1.0],  # behind the camera: no vote
        ]
    )
    in_place, free = places.place_votes(points, geo, np.eye(4), conf)
    assert in_place.tolist() == [1, 0, 0, 0, 0] and free.tolist() == [0, 1, 0, 0, 0]
    # Moving the points by to_world first: the same points 1 m nearer along z are all seen free.
    shift = np.eye(4)
    shift[2, 3] = -1.0
    assert places.place_votes(points[:1], geo, shift, conf)[1].tolist() == [1]
    # The tolerance grows with depth: 9 cm off at 2 m is within 0.08 + 0.02 * 2 = 0.12 m.
    near = np.array([[0.0, 0.0, 1.91], [0.0, 0.0, 1.85]])
    assert places.place_votes(near, geo, np.eye(4), conf)[0].tolist() == [1, 0]


def test_place_shares_decide_vacated_and_occupied():
    conf = ChangesConfig()
    geo = wall_geometry(2.0)
    gone = box_surface((0.0, 0.0, 1.0), (0.3, 0.3, 0.3))  # 1 m in front of the wall: the wall was seen
    there = box_surface((0.0, 0.0, 2.0), (0.3, 0.3, 0.02))  # flat on the wall
    p_gone, p_there = places.place(gone, geo, np.eye(4), conf), places.place(there, geo, np.eye(4), conf)
    assert p_gone.vacated(conf) and not p_gone.occupied(conf)
    assert p_there.occupied(conf) and not p_there.vacated(conf) and p_there.free < 0.1
    unseen = places.place(gone + [10.0, 0, 0], geo, np.eye(4), conf)
    assert unseen == places.Place(0.0, 0.0) and not unseen.vacated(conf) and not unseen.occupied(conf)


def test_object_motion_is_the_objects_own_translation_and_yaw():
    up = np.array([0.0, 0.0, 1.0])
    obj = box_surface((0.0, 0.0, 0.4), (0.8, 0.3, 0.4), spacing=0.03).astype(np.float64)
    yaw = np.radians(90.0)
    R = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
    moved = obj @ R.T + [1.5, -0.5, 0.0]
    motion = places.object_motion(obj, moved, up, ChangesConfig())
    np.testing.assert_allclose(motion["translation"], [1.5, -0.5, 0.0], atol=0.03)
    # A box turned by 90 degrees is the same box turned by -90: either is its yaw.
    assert abs(abs(motion["rotation_deg"]) - 90.0) < 5.0 and motion["fit"] > 0.9  # the yaw search is coarse
    assert places.yaw_deg(R, up) == pytest.approx(90.0)


class _Invalid:
    valid = False


def test_nothing_is_reported_without_a_valid_registration():
    block = changes.detect(build_config(), None, None, None, _Invalid())
    assert block["evaluated"] is False and "registration is invalid" in block["reason"]
    assert all(block[k] == [] for k in ("moved", "removed", "added", "in_place"))
    off = with_overrides(build_config(), {"changes": {"enabled": False}})
    assert changes.detect(off, None, None, None, _Invalid())["reason"].startswith("change detection is off")


@pytest.mark.slow
def test_moved_objects_found_on_a_synthetic_pair(pair, registered):
    """Seed 7 moves two potted plants (gt.json ``moved``): both are reported, and every moved entry
    is one of them in both captures (nodes mapped to ground-truth objects through the masks)."""
    gt = json.loads((pair / "gt.json").read_text())
    block = registered["changes"]
    assert block["evaluated"] is True and block["reason"] is None
    parsed, _ = parsed_pair(pair)
    ref, src = (node_objects(parsed[r].graph, gt_object_points(parsed[r])) for r in ("reference", "source"))
    found = {ref[e["reference_node"]] for e in block["moved"]}
    assert found == set(gt["moved"]), block["moved"]
    for e in block["moved"]:
        assert src[e["source_node"]] == ref[e["reference_node"]]
        assert 0.5 < e["displacement_m"] < 6 and 0 < e["confidence"] <= 1
        assert len(e["translation"]) == 3 and e["reference_place"]["free"] >= 0.6
    ids = {r: {n["id"] for n in registered["scene_graphs"][r]["nodes"]} for r in ("reference", "source")}
    for role, key in (("reference", "removed"), ("source", "added")):
        assert {e[f"{role}_node"] for e in block[key]} <= ids[role]
        assert not {e[f"{role}_node"] for e in block[key]} & set(block["unobserved"][role])
