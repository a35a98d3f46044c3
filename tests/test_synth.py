"""Synthetic pairs (prose.eval.synth): the ground truth must be exactly what the bundles show.

Bundles are read back here with the loader's conventions (docs/formats.md), independently of
the generator, so a wrong convention in either place fails a test. Renders are tiny (<= 320x240,
a few frames) to keep the file well under a minute.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from scipy.spatial import cKDTree

from prose.config import ConfigError
from prose.eval.synth import SynthConfig, main_synth, render_pair
from prose.eval.synth.layout import _Layout, _rects_overlap
from prose.eval.synth.room import _furnish_room
from prose.io.capture import load_capture

GL_TO_CV = np.diag([1.0, -1.0, -1.0, 1.0])
SMALL = dict(width=160, height=120, n_frames=6)


# ----------------------------------------------------------------------------- helpers


def load_bundle(path: Path) -> dict:
    """transforms.json + images read back with the documented conventions."""
    doc = json.loads((path / "transforms.json").read_text())
    K = np.array([[doc["fl_x"], 0, doc["cx"]], [0, doc["fl_y"], doc["cy"]], [0, 0, 1.0]])
    c2w = np.array([np.array(f["transform_matrix"]) @ GL_TO_CV for f in doc["frames"]])
    depth = np.array([np.array(Image.open(path / f["depth_file_path"])) for f in doc["frames"]])
    masks = np.array([np.array(Image.open(path / f["mask_path"])) for f in doc["frames"]])
    unit = doc.get("depth_unit_scale_factor", 0.001)
    instances = {int(k): v for k, v in json.loads((path / "instances.json").read_text()).items()}
    return {
        "doc": doc,
        "K": K,
        "c2w": c2w,
        "depth_raw": depth,
        "depth": depth * unit,
        "masks": masks,
        "instances": instances,
    }


def backproject(b: dict, frames=None) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) world points of every valid depth pixel and (N,) their mask ids."""
    frames = range(len(b["c2w"])) if frames is None else frames
    h, w = b["depth"].shape[1:]
    u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    rays = np.linalg.inv(b["K"]) @ np.stack([u.ravel(), v.ravel(), np.ones(u.size)])
    pts, ids = [], []
    for f in frames:
        d = b["depth"][f].ravel()
        ok = d > 0
        cam = rays[:, ok] * d[ok]
        pts.append((b["c2w"][f][:3, :3] @ cam + b["c2w"][f][:3, 3:]).T)
        ids.append(b["masks"][f].ravel()[ok])
    return np.concatenate(pts), np.concatenate(ids)


def transform(T: np.ndarray, p: np.ndarray) -> np.ndarray:
    return p @ T[:3, :3].T + T[:3, 3]


def static_ids(gt: dict) -> set[int]:
    return {o["id"] for o in gt["objects"] if o["in_source"] and not o["moved"]}


def all_files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


# ----------------------------------------------------------------------------- fixtures


@pytest.fixture(scope="module")
def clean_pair(tmp_path_factory):
    """Noise-free depth (dropout kept) at 320x240 so point spacing is well below 2 cm."""
    out = tmp_path_factory.mktemp("clean")
    conf = SynthConfig(width=320, height=240, n_frames=6, depth_noise=0.0, overlap=0.8)
    gt = render_pair(out, 3, conf)
    return gt, load_bundle(out / "reference"), load_bundle(out / "source")


@pytest.fixture(scope="module")
def default_small(tmp_path_factory):
    out = tmp_path_factory.mktemp("default")
    gt = render_pair(out, 11, SynthConfig(**SMALL))
    return out, gt


# ----------------------------------------------------------------------------- determinism


def test_same_seed_same_bytes_and_different_seeds_differ(tmp_path):
    conf = SynthConfig(width=96, height=72, n_frames=4)
    gt_a = render_pair(tmp_path / "a", 5, conf)
    gt_b = render_pair(tmp_path / "b", 5, conf)
    gt_c = render_pair(tmp_path / "c", 6, conf)
    assert gt_a == gt_b
    files_a, files_b = all_files(tmp_path / "a"), all_files(tmp_path / "b")
    assert files_a.keys() == files_b.keys() and len(files_a) == 2 * (3 * 4 + 2) + 1
    assert all(files_a[k] == files_b[k] for k in files_a)
    assert gt_c["room_size"] != gt_a["room_size"]
    assert [o["category"] for o in gt_c["objects"]] != [o["category"] for o in gt_a["objects"]]


def test_finished_pair_is_reused_and_others_need_overwrite(tmp_path):
    conf = SynthConfig(width=64, height=48, n_frames=2)
    gt = render_pair(tmp_path, 1, conf)
    stamp = (tmp_path / "gt.json").stat().st_mtime_ns
    assert render_pair(tmp_path, 1, conf) == gt and (tmp_path / "gt.json").stat().st_mtime_ns == stamp
    with pytest.raises(FileExistsError, match="overwrite"):
        render_pair(tmp_path, 2, conf)
    assert render_pair(tmp_path, 2, conf, overwrite=True)["seed"] == 2


# ----------------------------------------------------------------------------- geometry


def test_source_points_land_on_reference_surfaces(clean_pair):
    """T_ref_src maps source depth onto reference depth of the same static objects (< 2 cm)."""
    gt, ref, src = clean_pair
    T = np.array(gt["T_ref_src"])
    p_ref, id_ref = backproject(ref)
    p_src, id_src = backproject(src)
    shared = sorted(static_ids(gt) & set(np.unique(id_ref)) & set(np.unique(id_src)) - {0})
    assert len(shared) >= 2, "the fixture pair must share static objects"
    for oid in shared:
        mapped = transform(T, p_src[id_src == oid])
        dist, _ = cKDTree(p_ref[id_ref == oid]).query(mapped)
        assert np.median(dist) < 0.02, f"object {oid}: median distance {np.median(dist):.3f} m"
    # Without T (identity) the clouds are far apart: the test can fail.
    dist, _ = cKDTree(p_ref[id_ref == shared[0]]).query(p_src[id_src == shared[0]])
    assert np.median(dist) > 0.3


def test_source_depth_reprojects_onto_reference_depth(clean_pair):
    """Project mapped source points into reference frames: z-depth and mask id agree.

    Sensitive to the depth convention: a ray-length depth would be off by metres at the borders.
    """
    gt, ref, src = clean_pair
    p_src, id_src = backproject(src)
    keep = np.isin(id_src, list(static_ids(gt) | {0}))
    p, ids = transform(np.array(gt["T_ref_src"]), p_src[keep]), id_src[keep]
    h, w = ref["depth"].shape[1:]
    errors, agree = [], []
    for f in range(len(ref["c2w"])):
        w2c = np.linalg.inv(ref["c2w"][f])
        cam = transform(w2c, p)
        uvw = cam @ ref["K"].T
        front = cam[:, 2] > 0.1
        u = np.floor(uvw[front, 0] / uvw[front, 2]).astype(int)
        v = np.floor(uvw[front, 1] / uvw[front, 2]).astype(int)
        inside = (u >= 0) & (u < w) & (v >= 0) & (v < h)
        z, lab = cam[front, 2][inside], ids[front][inside]
        d_ref, m_ref = ref["depth"][f][v[inside], u[inside]], ref["masks"][f][v[inside], u[inside]]
        seen = (d_ref > 0) & (np.abs(z - d_ref) < 0.1)  # not occluded in the reference view
        errors.append(np.abs(z - d_ref)[seen])
        agree.append(lab[seen] == m_ref[seen])
    errors, agree = np.concatenate(errors), np.concatenate(agree)
    assert len(errors) > 1000
    assert np.median(errors) < 0.01 and np.percentile(errors, 90) < 0.03
    assert agree.mean() > 0.95


@pytest.mark.parametrize("capture", ["reference", "source"])
def test_masks_agree_with_depth(clean_pair, capture):
    """Masked pixels back-project inside their object's box; unmasked ones onto floor/walls/ceiling."""
    gt, ref, src = clean_pair
    b = ref if capture == "reference" else src
    p, ids = backproject(b)
    key = "aabb_reference" if capture == "reference" else "aabb_source"
    boxes = {o["id"]: np.array(o[key]) for o in gt["objects"] if o[key] is not None}
    assert set(np.unique(ids)) - {0} <= set(b["instances"]) <= set(boxes)
    assert set(np.unique(b["masks"])) - {0} == set(b["instances"])
    for oid in set(np.unique(ids)) - {0}:
        lo, hi = boxes[oid]
        q = p[ids == oid]
        inside = ((q >= lo - 0.01) & (q <= hi + 0.01)).all(1)
        assert inside.mean() > 0.999, f"{capture} object {oid}: {1 - inside.mean():.2%} outside its box"
    structure = p[ids == 0]
    if capture == "source":  # back into the reference frame, where the room is axis-aligned
        structure = transform(np.array(gt["T_ref_src"]), structure)
    lx, ly, lz = gt["room_size"]
    near = lambda a, b: np.abs(a - b) < 0.01  # noqa: E731
    on_shell = (
        near(structure[:, 2], 0)
        | near(structure[:, 2], lz)
        | near(np.abs(structure[:, 0]), lx / 2)
        | near(np.abs(structure[:, 1]), ly / 2)
    )
    assert on_shell.mean() > 0.999


def test_centres_match_masks_and_moves(clean_pair):
    gt, ref, src = clean_pair
    T = np.array(gt["T_ref_src"])
    by_id = {o["id"]: o for o in gt["objects"]}
    for oid in static_ids(gt):
        o = by_id[oid]
        assert np.allclose(transform(T, np.array([o["center_source"]]))[0], o["center_reference"], atol=1e-6)
    assert len(gt["moved"]) == 2 and len(gt["removed"]) == 1
    for oid in gt["moved"]:
        o = by_id[oid]
        shift = np.linalg.norm(transform(T, np.array([o["center_source"]]))[0] - o["center_reference"])
        assert shift >= 0.5, f"moved object {oid} moved only {shift:.2f} m"
        if o["category"] in ("chair", "potted plant", "floor lamp"):  # still standing on the floor
            centre = transform(T, np.array([o["center_source"]]))[0]
            assert centre[2] == pytest.approx(o["center_reference"][2], abs=1e-6)
    for oid in gt["removed"]:
        o = by_id[oid]
        assert not o["in_source"] and o["center_source"] is None and o["removed"] and oid not in src["instances"]
        assert not (src["masks"] == oid).any()
    assert len(static_ids(gt)) >= 0.6 * len(gt["objects"])


# ----------------------------------------------------------------------------- frames


def test_source_frame_is_a_random_proper_rotation(clean_pair):
    gt, ref, src = clean_pair
    T = np.array(gt["T_ref_src"])
    R = T[:3, :3]
    assert np.allclose(R.T @ R, np.eye(3), atol=1e-9) and np.linalg.det(R) == pytest.approx(1.0)
    angle = np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1)))
    assert angle >= 20 or np.linalg.norm(T[:3, 3]) >= 1.0
    assert not np.allclose(T, np.eye(4), atol=0.1)
    # up_source is the reference up seen from the source: R^T (0, 0, 1); gravity is its opposite.
    assert np.allclose(gt["up_source"], R.T @ [0, 0, 1], atol=1e-9)
    assert np.allclose(src["doc"]["gravity"], -np.array(gt["up_source"]), atol=1e-9)
    assert ref["doc"]["gravity"] == [0.0, 0.0, -1.0] and gt["up_reference"] == [0.0, 0.0, 1.0]


def test_yaw_only_rotation_keeps_up(tmp_path):
    gt = render_pair(tmp_path, 4, SynthConfig(width=64, height=48, n_frames=2, rotation="yaw"))
    R = np.array(gt["T_ref_src"])[:3, :3]
    assert np.allclose(gt["up_source"], [0, 0, 1], atol=1e-9) and np.allclose(R[2], [0, 0, 1], atol=1e-9)
    assert np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))) >= 20


def test_source_scale_makes_a_similarity(tmp_path):
    conf = SynthConfig(width=160, height=120, n_frames=4, depth_noise=0.0, source_scale=2.0, overlap=0.8)
    gt = render_pair(tmp_path, 3, conf)
    ref, src = load_bundle(tmp_path / "reference"), load_bundle(tmp_path / "source")
    T = np.array(gt["T_ref_src"])
    assert np.allclose(np.linalg.svd(T[:3, :3])[1], 0.5) and gt["scale_ref_src"] == 0.5
    assert src["doc"]["metric"] is False and ref["doc"]["metric"] is True
    for c2w in src["c2w"]:  # camera poses stay rigid; the scale lives in translations and depth
        assert np.allclose(c2w[:3, :3].T @ c2w[:3, :3], np.eye(3), atol=1e-9)
    p_ref, id_ref = backproject(ref)
    p_src, id_src = backproject(src)
    keep = np.isin(id_src, list(static_ids(gt) & set(np.unique(id_ref)) - {0}))
    assert keep.sum() > 100
    dist, _ = cKDTree(p_ref).query(transform(T, p_src[keep]))
    assert np.median(dist) < 0.02


def test_transforms_json(default_small):
    out, gt = default_small
    for name in ("reference", "source"):
        b = load_bundle(out / name)
        doc = b["doc"]
        assert {"fl_x", "fl_y", "cx", "cy", "w", "h", "frames"} <= doc.keys()
        assert (doc["w"], doc["h"], doc["cx"], doc["cy"]) == (160, 120, 80.0, 60.0)
        assert doc["fl_x"] == pytest.approx(80 / np.tan(np.radians(35)))
        assert len(doc["frames"]) == 6 and [f["timestamp"] for f in doc["frames"]] == [0.5 * i for i in range(6)]
        for f in doc["frames"]:
            img = Image.open(out / name / f["file_path"])
            assert img.size == (160, 120) and img.mode == "RGB"
            m = np.array(f["transform_matrix"])
            assert np.allclose(m[:3, :3].T @ m[:3, :3], np.eye(3), atol=1e-9) and np.allclose(m[3], [0, 0, 0, 1])
            assert np.linalg.det(m[:3, :3]) == pytest.approx(1.0)
        assert b["depth_raw"].dtype == np.uint16 and b["masks"].dtype == np.uint16
        assert b["depth_raw"].shape == (6, 120, 160) and doc["depth_unit_scale_factor"] == 0.001
        assert 0.01 < (b["depth_raw"] == 0).mean() < 0.2  # random + edge dropout, not a blank map
        assert "gravity" in doc


def test_walk_is_egocentric_and_sees_the_room(default_small):
    out, gt = default_small
    ref = load_bundle(out / "reference")
    heights = ref["c2w"][:, 2, 3]
    assert ((heights > 1.35) & (heights < 1.75)).all()
    pitch = np.degrees(np.arcsin(ref["c2w"][:, 2, 2]))  # optical axis elevation
    assert ((pitch < -9.9) & (pitch > -25.1)).all()
    for d in ref["depth"]:
        valid = d[d > 0]
        assert valid.size > 0.7 * d.size and (valid < 0.5).mean() < 0.2 and np.median(valid) > 0.8


def test_no_gravity_and_png_options(tmp_path):
    conf = SynthConfig(
        width=64, height=48, n_frames=2, gravity=False, image_format="png", depth_dropout=0.0, edge_dropout=False
    )
    render_pair(tmp_path, 2, conf)
    for name in ("reference", "source"):
        b = load_bundle(tmp_path / name)
        assert "gravity" not in b["doc"] and b["doc"]["frames"][0]["file_path"].endswith(".png")
        assert (b["depth_raw"] == 0).mean() < 0.01  # only beyond max_depth


def test_overlap_parameter_changes_shared_view(tmp_path):
    """Measured independently: share of object voxels (10 cm, reference frame) seen by both."""

    def shared(overlap: float, seed: int) -> float:
        out = tmp_path / f"{overlap}-{seed}"
        gt = render_pair(out, seed, SynthConfig(width=64, height=48, n_frames=12, overlap=overlap))
        ref, src = load_bundle(out / "reference"), load_bundle(out / "source")
        (p_ref, i_ref), (p_src, i_src) = backproject(ref), backproject(src)
        a = np.unique(np.floor(p_ref[i_ref > 0] / 0.1).astype(int), axis=0)
        b = np.unique(np.floor(transform(np.array(gt["T_ref_src"]), p_src[i_src > 0]) / 0.1).astype(int), axis=0)
        both = len({tuple(x) for x in a} & {tuple(x) for x in b})
        return 0.5 * (both / len(a) + both / len(b))

    for seed in (0, 1):
        assert shared(0.8, seed) > shared(0.3, seed) + 0.2


# ----------------------------------------------------------------------------- room and config


def test_rooms_are_furnished_without_interpenetration():
    for seed in range(4):
        room = _furnish_room(np.random.default_rng(seed))
        assert 12 <= len(room.objects) <= 25
        assert sorted(o.id for o in room.objects) == list(range(1, len(room.objects) + 1))
        rects = _Layout(room.size, None, room.objects).floor_rects()
        for k in range(len(rects)):
            assert not _rects_overlap(rects[k], np.delete(rects, k, 0), 0.0).any()
        chairs = [o for o in room.objects if o.category == "chair"]
        assert len(chairs) >= 2 and all(c.parts is chairs[0].parts for c in chairs)  # identical chairs
        colours = np.array([o.parts[0].material.albedo for o in room.objects if o.category != "chair"])
        gaps = np.linalg.norm(colours[:, None] - colours[None], axis=-1)[np.triu_indices(len(colours), 1)]
        assert (gaps < 0.05).mean() < 0.05  # distinct objects mostly get distinct colours
        for o in room.objects:  # surface items stand on a table or cabinet
            if o.placement == "surface":
                support = next(s for s in room.objects if s.id == o.on)
                assert support.surface is not None and o.pose[2] == pytest.approx(support.surface[0])


def test_rect_overlap_helper():
    a = np.array([0.0, 0.0, 0.0, 1.0, 0.5])
    others = np.array([[1.9, 0.0, 0.0, 1.0, 0.5], [2.1, 0.0, 0.0, 1.0, 0.5], [1.6, 1.0, np.pi / 4, 0.3, 0.3]])
    assert _rects_overlap(a, others, 0.0).tolist() == [True, False, False]
    assert _rects_overlap(a, others, 0.15).tolist() == [True, True, False]


def test_config_is_validated(tmp_path):
    with pytest.raises(ValueError):
        SynthConfig(overlap=0.9)
    with pytest.raises(ValueError):
        SynthConfig(colour=True)
    with pytest.raises(ValueError):
        SynthConfig(translation_m=(3.0, 1.0))
    with pytest.raises(ConfigError, match="overlap"):
        main_synth(str(tmp_path), 0, overlap=0.1)
    gt = main_synth(str(tmp_path), 0, width=64, height=48, n_frames=2)
    assert gt["config"]["width"] == 64 and (tmp_path / "gt.json").is_file()


def test_bundles_load_with_the_capture_loader(default_small):
    """The project's own loader reads the bundles as this file's reader does."""
    out, gt = default_small
    for name in ("reference", "source"):
        ours, cap = load_bundle(out / name), load_capture(out / name)
        assert cap.has_depth and cap.n_frames == 6 and cap.metric
        assert np.allclose(cap.cam_to_world, ours["c2w"]) and np.allclose(cap.intrinsics, ours["K"])
        assert np.allclose(cap.depths, ours["depth"], atol=1e-6)
        assert np.array_equal(cap.masks, np.where(ours["masks"] == 0, -1, ours["masks"].astype(np.int32)))
        assert cap.instance_names == ours["instances"]
        up = gt["up_reference"] if name == "reference" else gt["up_source"]
        assert np.allclose(cap.gravity, -np.array(up))
