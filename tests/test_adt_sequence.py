"""ADT import (prose.io.adt) end to end: bundles checked against the sequence's own ground truth.

This runs on the real tiny ADT sequence (shared/data/adt_test_sequence in the checkout or a
folder above it, or $PROSE_ADT_SEQUENCE) and needs projectaria-tools (skipped without either).
Its expectations come from the sequence's files, read here independently of the importer: frame
counts from the VRS timestamps, poses from aria_trajectory.csv, boxes from 3d_bounding_box.csv /
scene_objects.csv. Windows and pair.json are tested on a sequence double (tests/test_adt.py).
"""

from __future__ import annotations

import csv
import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from prose.cli import main
from prose.config import CaptureConfig, GeometryConfig, SegmentationConfig
from prose.io.adt import import_adt
from prose.io.adt_sequence import ADTError
from prose.io.capture import load_capture, sample_by_time
from prose.stages import geometry, segmentation
from tests.adt_bundles import project, read_bundle, world_points


def find_sequence() -> Path | None:
    """$PROSE_ADT_SEQUENCE, else shared/data/adt_test_sequence in the checkout or a folder above it."""
    if os.environ.get("PROSE_ADT_SEQUENCE"):
        return Path(os.environ["PROSE_ADT_SEQUENCE"])
    for parent in Path(__file__).resolve().parents[1:]:
        if (parent / "shared" / "data" / "adt_test_sequence").is_dir():
            return parent / "shared" / "data" / "adt_test_sequence"
    return None


SEQUENCE = find_sequence()
#: The tiny sequence's two depth frames are 33 ms apart: sample finer than that to keep both.
FINE = 0.02


# ----------------------------------------------------------------------------- the real tiny ADT sequence


def vrs_times(provider, stream) -> np.ndarray:
    from projectaria_tools.core.sensor_data import TimeDomain

    return np.asarray(provider.get_timestamps_ns(stream, TimeDomain.DEVICE_TIME), np.int64)


def expected_frame_times(seq: Path, interval_s: float, max_sync_ms: float = 5.0) -> np.ndarray:
    """Frame times the importer must keep, from the raw VRS files and aria_trajectory.csv.

    RGB frames of stream 214-1 whose depth and segmentation (the streams rendered for 214-1) and
    trajectory lie within max_sync_ms, sampled one every interval_s like the bundle loader.
    """
    from projectaria_tools.core.data_provider import create_vrs_data_provider
    from projectaria_tools.core.stream_id import StreamId

    rgb = vrs_times(create_vrs_data_provider(str(seq / "video.vrs")), StreamId("214-1"))
    ok = np.ones(rgb.size, bool)
    tol = max_sync_ms * 1e6
    for name in ("depth_images.vrs", "segmentations.vrs"):
        vrs = create_vrs_data_provider(str(seq / name))
        streams = [s for s in vrs.get_all_streams() if vrs.get_image_configuration(s).description == "214-1"]
        assert len(streams) == 1
        gt = vrs_times(vrs, streams[0])
        ok &= np.abs(rgb[:, None] - gt[None, :]).min(1) <= tol
    with open(seq / "aria_trajectory.csv") as fh:
        traj = np.array([int(r["tracking_timestamp_us"]) * 1000 for r in csv.DictReader(fh)])
    ok &= (rgb >= traj.min() - tol) & (rgb <= traj.max() + tol)
    usable = rgb[ok]
    return usable[sample_by_time(list(usable / 1e9), interval_s)]


def trajectory(seq: Path) -> tuple[np.ndarray, list[np.ndarray], np.ndarray]:
    """(N,) times ns, T_scene_device per row, (3,) gravity, from aria_trajectory.csv."""
    with open(seq / "aria_trajectory.csv") as fh:
        rows = list(csv.DictReader(fh))
    times = np.array([int(r["tracking_timestamp_us"]) * 1000 for r in rows])
    poses = []
    for r in rows:
        T = np.eye(4)
        T[:3, :3] = Rotation.from_quat([float(r[f"q{a}_world_device"]) for a in "xyzw"]).as_matrix()
        T[:3, 3] = [float(r[f"t{a}_world_device"]) for a in "xyz"]
        poses.append(T)
    gravity = np.array([float(rows[0][f"gravity_{a}_world"]) for a in "xyz"])
    return times, poses, gravity


def object_boxes(seq: Path) -> tuple[dict[int, np.ndarray], dict[int, list[tuple[int, np.ndarray]]]]:
    """Local AABB [xmin, xmax, ymin, ymax, zmin, zmax] and (timestamp, T_scene_object) rows per object."""
    keys = [f"p_local_obj_{a}{m}[m]" for a in "xyz" for m in ("min", "max")]
    with open(seq / "3d_bounding_box.csv") as fh:
        boxes = {int(r["object_uid"]): np.array([float(r[k]) for k in keys]) for r in csv.DictReader(fh)}
    poses: dict[int, list] = {}
    with open(seq / "scene_objects.csv") as fh:
        for r in csv.DictReader(fh):
            T = np.eye(4)
            T[:3, :3] = Rotation.from_quat([float(r[f"q_wo_{a}"]) for a in "xyzw"]).as_matrix()
            T[:3, 3] = [float(r[f"t_wo_{a}[m]"]) for a in "xyz"]
            poses.setdefault(int(r["object_uid"]), []).append((int(r["timestamp[ns]"]), T))
    return boxes, poses


def object_pose(rows: list[tuple[int, np.ndarray]], t_ns: int) -> np.ndarray:
    """T_scene_object at t_ns: the static row (timestamp -1) or the nearest timed one."""
    return min(rows, key=lambda r: 0 if r[0] < 0 else abs(r[0] - t_ns))[1]


@pytest.fixture(scope="module")
def adt(tmp_path_factory):
    pytest.importorskip("projectaria_tools")
    if SEQUENCE is None or not SEQUENCE.is_dir():
        pytest.skip("ADT test sequence not found: set PROSE_ADT_SEQUENCE to its folder")
    root = tmp_path_factory.mktemp("adt")
    seq = root / "sequence"
    shutil.copytree(SEQUENCE, seq, ignore=shutil.ignore_patterns("mps", "LICENSE", "README.md", "eyegaze.csv"))
    out = root / "bundle"
    assert main(["import-adt", str(seq), str(out), "--options", json.dumps({"interval_s": FINE})]) == 0
    return seq, out, read_bundle(out)


def test_frame_count_follows_the_vrs_timestamps(adt, tmp_path):
    seq, _, b = adt
    expected = expected_frame_times(seq, FINE)
    assert expected.size >= 2
    assert [f["timestamp_ns"] for f in b["doc"]["frames"]] == expected.tolist()
    assert [f["timestamp"] for f in b["doc"]["frames"]] == (expected / 1e9).tolist()
    # At the default 0.5 s this 0.07 s sequence keeps fewer than 2 frames: refused, with the count.
    n = expected_frame_times(seq, 0.5).size
    assert n < 2
    with pytest.raises(ADTError, match=rf"{n} frame\(s\) after sampling one every 0.5 s .* lower interval_s$"):
        import_adt(seq, tmp_path / "default")
    assert main(["import-adt", str(seq), str(tmp_path / "cli")]) == 2


def test_images_are_rectified_pinhole_512(adt):
    _, out, b = adt
    doc = b["doc"]
    assert b["rgb"].shape[1:] == (512, 512, 3)
    assert (doc["w"], doc["h"], doc["fl_x"], doc["fl_y"], doc["cx"], doc["cy"]) == (
        512,
        512,
        256.0,
        256.0,
        256.0,
        256.0,
    )
    assert doc["camera_model"] == "PINHOLE" and doc["metric"] is True
    # A 90 degree pinhole stays inside the fisheye's image circle: no black border anywhere.
    assert (b["rgb"].max(-1) > 0).mean() > 0.999


def test_poses_are_rigid_and_match_the_trajectory(adt):
    from projectaria_tools.core import calibration
    from projectaria_tools.core.data_provider import create_vrs_data_provider

    seq, _, b = adt
    R = b["c2w"][:, :3, :3]
    assert np.allclose(R.transpose(0, 2, 1) @ R, np.eye(3), atol=1e-9)
    assert np.allclose(np.linalg.det(R), 1.0, atol=1e-9)
    assert np.array_equal(b["c2w"][:, 3], np.tile([0, 0, 0, 1.0], (len(R), 1)))
    # Oracle: trajectory row x the library's own upright linear camera (rotate_camera_calib_cw90deg).
    fisheye = create_vrs_data_provider(str(seq / "video.vrs")).get_device_calibration().get_camera_calib("camera-rgb")
    linear = calibration.get_linear_camera_calibration(
        512, 512, 256.0, "camera-rgb", fisheye.get_transform_device_camera()
    )
    T_device_upright = calibration.rotate_camera_calib_cw90deg(linear).get_transform_device_camera().to_matrix()
    times, poses, _ = trajectory(seq)
    for f, frame in enumerate(b["doc"]["frames"]):
        row = int(np.argmin(np.abs(times - frame["timestamp_ns"])))
        assert np.allclose(b["c2w"][f], poses[row] @ T_device_upright, atol=1e-6)


def test_gravity_and_upright_images(adt):
    seq, _, b = adt
    _, _, g = trajectory(seq)
    assert np.allclose(b["doc"]["gravity"], g / np.linalg.norm(g))  # ADT: y up, gravity [0, -1, 0]
    down = np.asarray(b["doc"]["gravity"])
    # Upright: gravity, seen in the image plane, points down the image (camera +y), not sideways.
    g_cam = np.einsum("fji,j->fi", b["c2w"][:, :3, :3], down)
    roll_deg = np.degrees(np.arctan2(g_cam[:, 0], g_cam[:, 1]))
    assert (np.abs(roll_deg) < 15).all() and (g_cam[:, 1] > 0.5).all()


def test_depth_is_metric_and_plausible(adt):
    _, _, b = adt
    valid = b["depth"][b["depth"] > 0]
    assert valid.size > 0.95 * b["depth"].size
    assert valid.min() >= 0.1 and valid.max() <= 15.0


def raw_gt_image(seq: Path, name: str, t_ns: int) -> np.ndarray:
    """The fisheye ground-truth image rendered for the RGB camera nearest t_ns in depth_images.vrs /
    segmentations.vrs."""
    from projectaria_tools.core.data_provider import create_vrs_data_provider
    from projectaria_tools.core.sensor_data import TimeDomain, TimeQueryOptions

    vrs = create_vrs_data_provider(str(seq / name))
    (stream,) = [s for s in vrs.get_all_streams() if vrs.get_image_configuration(s).description == "214-1"]
    return vrs.get_image_data_by_time_ns(stream, t_ns, TimeDomain.DEVICE_TIME, TimeQueryOptions.CLOSEST)[
        0
    ].to_numpy_array()


def test_depth_and_masks_are_nearest_samples_of_the_fisheye_frames(adt):
    """Each written pixel holds the raw depth / id at the fisheye point its ray hits: no blending."""
    from projectaria_tools.core import calibration
    from projectaria_tools.core.data_provider import create_vrs_data_provider

    seq, _, b = adt
    fisheye = create_vrs_data_provider(str(seq / "video.vrs")).get_device_calibration().get_camera_calib("camera-rgb")
    linear = calibration.get_linear_camera_calibration(
        512, 512, 256.0, "camera-rgb", fisheye.get_transform_device_camera()
    )
    to_bundle = {info["adt_id"]: int(bid) for bid, info in b["adt"]["instances"].items()}
    rng = np.random.default_rng(0)
    for f, frame in enumerate(b["doc"]["frames"]):
        depth_mm = raw_gt_image(seq, "depth_images.vrs", frame["timestamp_ns"])
        ids = raw_gt_image(seq, "segmentations.vrs", frame["timestamp_ns"])
        same_depth = same_id = 0
        pixels = rng.integers(0, 512, (1000, 2))
        for col, row in pixels:
            # Upright pixel (col, row) shows linear pixel (row, 511 - col); Aria pixel centres are integers.
            x, y = np.rint(fisheye.project(linear.unproject(np.array([row, 511 - col], float)))).astype(int).ravel()
            same_depth += depth_mm[y, x] == round(b["depth"][f][row, col] * 1000)
            same_id += to_bundle.get(int(ids[y, x]), 0) == b["masks"][f][row, col]
        assert same_depth >= 0.99 * len(pixels) and same_id >= 0.99 * len(pixels)


def test_depth_and_masks_land_in_the_ground_truth_boxes(adt):
    """Every object's masked depth pixels, back-projected with the written pose, lie in its GT box;
    the box centres project into the objects' masks."""
    seq, _, b = adt
    boxes, rows = object_boxes(seq)
    for f, frame in enumerate(b["doc"]["frames"]):
        pts, mask = world_points(b, f).reshape(-1, 3), b["masks"][f].ravel()
        valid = b["depth"][f].ravel() > 0
        inside = total = centres = hits = 0
        for bid, info in b["adt"]["instances"].items():
            sel = valid & (mask == int(bid))
            T_so = object_pose(rows[info["adt_id"]], frame["timestamp_ns"])
            box = boxes[info["adt_id"]]
            local = (pts[sel] - T_so[:3, 3]) @ T_so[:3, :3]
            inside += np.all((local >= box[0::2] - 0.02) & (local <= box[1::2] + 0.02), axis=1).sum()
            total += sel.sum()
            if sel.sum() >= 300:  # centre of a well-visible object (some are hollow or occluded)
                centre = T_so[:3, :3] @ ((box[0::2] + box[1::2]) / 2) + T_so[:3, 3]
                pix, z = project(b, f, centre[None])
                (x, y), z = pix[0], z[0]
                if z > 0.1 and 0 <= x < 512 and 0 <= y < 512:
                    centres += 1
                    hits += b["masks"][f][y, x] == int(bid)
        assert total > 100_000 and inside / total > 0.99
        assert centres >= 20 and hits / centres > 0.8


def test_mask_boundaries_follow_rgb_edges(adt):
    """Mask boundaries sit on strong RGB gradients; a mask turned or shifted against the image does not."""
    _, _, b = adt

    def on_edges(image: np.ndarray, mask: np.ndarray) -> float:
        gy, gx = np.gradient(image.mean(-1))
        strong = np.hypot(gx, gy) > np.quantile(np.hypot(gx, gy), 0.8)
        edge = np.zeros(mask.shape, bool)
        edge[:, 1:] |= mask[:, 1:] != mask[:, :-1]
        edge[1:] |= mask[1:] != mask[:-1]
        return float(strong[edge].mean())

    for rgb, mask in zip(b["rgb"].astype(float), b["masks"]):
        aligned = on_edges(rgb, mask)
        assert aligned > 0.35
        for wrong in (np.rot90(mask), np.rot90(mask, -1), mask[::-1], mask[:, ::-1]):
            assert aligned > on_edges(rgb, wrong) + 0.15
        assert aligned > on_edges(rgb, np.roll(mask, 4, axis=1)) + 0.03


def test_depth_reprojects_into_the_same_objects_mask_in_another_frame(adt):
    _, _, b = adt
    pts, ids = world_points(b, 0).reshape(-1, 3), b["masks"][0].ravel()
    sel = (b["depth"][0].ravel() > 0) & (ids > 0)
    pix, z = project(b, 1, pts[sel])
    inside = (z > 0) & (pix >= 0).all(1) & (pix < 512).all(1)
    assert inside.mean() > 0.9
    landed = b["masks"][1][pix[inside, 1], pix[inside, 0]]
    assert (landed == ids[sel][inside]).mean() > 0.95


def test_bundle_loads_and_provided_segmentation_reads_the_masks(adt):
    seq, out, b = adt
    cap = load_capture(out, CaptureConfig(sample_interval_s=FINE))
    assert cap.n_frames == len(b["doc"]["frames"]) and cap.image_size == (512, 512)
    assert np.allclose(cap.gravity, [0.0, -1.0, 0.0])
    geo = geometry.run(GeometryConfig(), cap)
    seg = segmentation.run(SegmentationConfig(backend="provided"), cap, geo)
    # Read onto the geometry's pixel grid, where fusion uses them (a frame at a time).
    assert np.array_equal(seg.label_maps, geo.to_grid(np.where(b["masks"] > 0, b["masks"], -1)))
    on_grid = set(np.unique(seg.label_maps).tolist()) - {-1}  # an instance seen only between grid pixels is not
    assert seg.names == {i: n for i, n in b["instances"].items() if i in on_grid} and len(seg.names) > 30
    # Names are the ADT categories; the room shell and the person are structure, not instances.
    adt_doc = json.loads((seq / "instances.json").read_text())
    for bid, info in b["adt"]["instances"].items():
        if int(bid) in on_grid:
            assert seg.names[int(bid)] == adt_doc[str(info["adt_id"])]["category"]
    assert "shelter" not in seg.names.values() and "person" not in seg.names.values()
