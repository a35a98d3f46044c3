"""ADT import (prose.io.adt): pure helpers, and windows and pair.json on a small sequence double
written through the same writer as a real import (the real tiny ADT sequence has only two frames
with depth; its end-to-end tests are tests/test_adt_sequence.py).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from prose.cli import main
from prose.io.adt import import_adt, object_ids, remap_ids, split_windows, write_sequence
from prose.io.adt_sequence import ADTError, ADTImportConfig, Instance, RectifiedFrame, nearest_gap
from prose.io.capture import load_capture
from tests.adt_bundles import read_bundle, world_points

# ----------------------------------------------------------------------------- pure helpers


def test_nearest_gap_uses_the_closest_time_on_either_side():
    gaps = nearest_gap(np.array([0, 10, 26, 100]), np.array([25, 12, 90]))
    assert gaps.tolist() == [12, 2, 1, 10]
    assert nearest_gap(np.array([5]), np.array([], np.int64))[0] == np.iinfo(np.int64).max


def test_split_windows_cuts_equal_time_spans():
    times = np.array([0.0, 0.5, 1.0, 1.5, 2.0, 2.5, 3.0])
    parts = split_windows(times, 3)  # spans [0, 1), [1, 2), [2, 3]
    assert [p.tolist() for p in parts] == [[0, 1], [2, 3], [4, 5, 6]]
    assert [p.tolist() for p in split_windows(times, 1)] == [list(range(7))]


def test_object_ids_leave_out_structure_and_people_and_remap_exactly():
    inst = {
        9_000_000_000_000_001: Instance(9_000_000_000_000_001, "Mug_1", "Mug", "cup", "object", "dynamic"),
        5_000_000_000_000_000: Instance(5_000_000_000_000_000, "ApartmentEnv", "Env", "shelter", "object", "static"),
        7_000_000_000_000_003: Instance(7_000_000_000_000_003, "Skeleton_T", "Skeleton", "person", "human", "dynamic"),
        4_000_000_000_000_002: Instance(4_000_000_000_000_002, "Sofa", "Sofa", "couch", "object", "static"),
    }
    id_map = object_ids(inst, ("shelter",))
    assert id_map == {4_000_000_000_000_002: 1, 9_000_000_000_000_001: 2}
    ids = np.array(
        [
            [0, 9_000_000_000_000_001, 5_000_000_000_000_000],
            [7_000_000_000_000_003, 4_000_000_000_000_002, 9_000_000_000_000_002],
        ],
        np.uint64,
    )
    out = remap_ids(ids, id_map)
    assert out.dtype == np.uint16
    assert out.tolist() == [[0, 2, 0], [0, 1, 0]]  # 9_000_000_000_000_002 is no known instance


def test_missing_projectaria_names_the_aria_extra(tmp_path, monkeypatch):
    for name in (
        "video.vrs",
        "depth_images.vrs",
        "segmentations.vrs",
        "aria_trajectory.csv",
        "instances.json",
        "metadata.json",
    ):
        (tmp_path / name).write_text("")
    monkeypatch.setitem(sys.modules, "projectaria_tools", None)  # makes every import of it fail
    with pytest.raises(
        ADTError, match=r"needs projectaria-tools, which is not installed .*pip install 'prose\[aria\]'"
    ):
        import_adt(tmp_path, tmp_path / "out")


def test_incomplete_sequence_folder_names_the_missing_files(tmp_path):
    (tmp_path / "video.vrs").write_text("")
    (tmp_path / "instances.json").write_text("{}")
    with pytest.raises(ADTError) as err:
        import_adt(tmp_path, tmp_path / "out")
    assert str(err.value) == (
        f"{tmp_path}: not a complete ADT sequence, missing depth_images.vrs, segmentations.vrs, "
        "aria_trajectory.csv, metadata.json"
    )
    assert main(["import-adt", str(tmp_path / "nowhere"), str(tmp_path / "out")]) == 2


# ----------------------------------------------------------------------------- windows on a sequence double


class FakeSequence:
    """A sequence double: 8 frames 0.25 s apart, 24x24 linear images, a camera moving along x.

    Instances: 1001 (cup, left half, first 4 frames only), 2002 (table, right half), 3003 (the
    room shell, top rows), 4004 (a person, a patch). Depth is a tilted plane, so any wrong
    pixel or axis mapping moves points.
    """

    S, F = 24, 12.0

    def __init__(self, path: Path) -> None:
        self.path, self.scene = path, "Fake"
        self.gravity = np.array([0.0, -1.0, 0.0])
        kinds = {
            1001: ("cup", "object"),
            2002: ("table", "object"),
            3003: ("shelter", "object"),
            4004: ("person", "human"),
        }
        self.instances = {i: Instance(i, f"thing{i}", f"proto{i}", c, k, "static") for i, (c, k) in kinds.items()}

    def frame_times_ns(self) -> np.ndarray:
        return 10_000_000_000 + np.arange(8, dtype=np.int64) * 250_000_000

    def frame(self, t_ns: int) -> RectifiedFrame:
        k = (t_ns - 10_000_000_000) // 250_000_000
        v, u = np.mgrid[0 : self.S, 0 : self.S]
        ids = np.where(u < self.S // 2, 1001 if k < 4 else 0, 2002).astype(np.uint64)
        ids[:3] = 3003
        ids[10:13, 2:5] = 4004
        rgb = np.stack([u * 10, v * 10, np.full_like(u, k * 20)], -1).astype(np.uint8)
        T = np.eye(4)
        T[:3, :3] = Rotation.from_euler("y", 10 * k, degrees=True).as_matrix()
        T[:3, 3] = [0.3 * k, 1.5, 0.0]
        return RectifiedFrame(int(t_ns), rgb, (1500 + 37 * u + 11 * v).astype(np.uint16), ids, T)

    def linear_points(self, t_ns: int) -> np.ndarray:
        """(S, S, 3) world points of the linear (not upright) frame, fx = fy = F, c = S / 2."""
        fr = self.frame(t_ns)
        v, u = np.mgrid[0 : self.S, 0 : self.S] + 0.5
        cam = np.stack([(u - self.S / 2) / self.F, (v - self.S / 2) / self.F, np.ones_like(u)], -1) * (
            fr.depth_mm[..., None] / 1000.0
        )
        return cam @ fr.T_scene_camera[:3, :3].T + fr.T_scene_camera[:3, 3]


WINDOW_CONF = ADTImportConfig(size_px=FakeSequence.S, focal_px=FakeSequence.F, windows=2)


def test_windows_write_one_bundle_each_and_pair_json(tmp_path):
    seq = FakeSequence(tmp_path / "seq")
    summary = write_sequence(seq, tmp_path / "out", WINDOW_CONF)
    pair = json.loads((tmp_path / "out" / "pair.json").read_text())
    # 0.5 s sampling keeps frames 0, 2, 4, 6 (t = 0, 0.5, 1.0, 1.5 s); two equal spans split them 2 + 2.
    assert [(w["name"], w["n_frames"]) for w in pair["windows"]] == [("window_00", 2), ("window_01", 2)]
    assert [b["n_frames"] for b in summary["bundles"]] == [2, 2]
    assert pair["windows"][0]["start_s"] == 10.0 and pair["windows"][1]["end_s"] == 11.5
    assert len(pair["pairs"]) == 1
    p = pair["pairs"][0]
    assert (p["reference"], p["source"]) == ("window_00", "window_01")
    assert np.array_equal(p["T_ref_src"], np.eye(4))
    # Bundle ids rank the objects by ADT id: cup 1001 -> 1, table 2002 -> 2; the cup leaves after frame 3.
    assert pair["windows"][0]["instances"] == [1, 2] and pair["windows"][1]["instances"] == [2]
    assert p["shared_instances"] == [2]
    w0, w1 = (read_bundle(tmp_path / "out" / n) for n in ("window_00", "window_01"))
    assert w0["instances"] == {1: "cup", 2: "table"} and w1["instances"] == {2: "table"}
    assert w1["adt"]["instances"]["2"]["adt_id"] == 2002 and w1["adt"]["window"]["index"] == 1
    assert [f["timestamp_ns"] for f in w1["doc"]["frames"]] == [11_000_000_000, 11_500_000_000]
    assert set(np.unique(w0["masks"])) == {0, 1, 2}  # room shell and person are 0
    cap = load_capture(tmp_path / "out" / "window_01")  # default 0.5 s sampling keeps both frames
    assert cap.n_frames == 2 and cap.masks.min() == -1


def test_upright_turn_keeps_pose_and_pixels_consistent(tmp_path):
    seq = FakeSequence(tmp_path / "seq")
    write_sequence(seq, tmp_path / "out", WINDOW_CONF)
    b = read_bundle(tmp_path / "out" / "window_00")
    S = FakeSequence.S
    for f, t_ns in enumerate(seq.frame_times_ns()[[0, 2]]):
        upright = world_points(b, f)
        linear = seq.linear_points(int(t_ns))
        # Upright pixel (u', v') shows linear pixel (v', S-1-u'): same world point, same id.
        v2, u2 = np.mgrid[0:S, 0:S]
        assert np.allclose(upright[v2, u2], linear[S - 1 - u2, v2], atol=1e-3)
        raw = seq.frame(int(t_ns))
        assert np.array_equal(b["masks"][f][v2, u2] > 0, remap_like(raw.ids)[S - 1 - u2, v2] > 0)
        # The turn is about the optical axis: z is unchanged, image down (y') is the linear x.
        assert np.allclose(b["c2w"][f][:3, 2], raw.T_scene_camera[:3, 2])
        assert np.allclose(b["c2w"][f][:3, 1], raw.T_scene_camera[:3, 0])


def remap_like(ids: np.ndarray) -> np.ndarray:
    """The double's objects (1001, 2002) as non-zero, structure and person as 0."""
    return np.isin(ids, [1001, 2002]).astype(np.int64)


def test_earlier_output_is_kept_unless_overwrite(tmp_path):
    seq = FakeSequence(tmp_path / "seq")
    out = tmp_path / "out"
    write_sequence(seq, out, WINDOW_CONF)
    (out / "notes.txt").write_text("mine")
    with pytest.raises(FileExistsError, match="already holds an import"):
        write_sequence(seq, out, WINDOW_CONF)
    write_sequence(seq, out, WINDOW_CONF.model_copy(update={"windows": 1}), overwrite=True)
    assert sorted(p.name for p in out.iterdir()) == [
        "adt.json",
        "depth",
        "images",
        "instances.json",
        "masks",
        "notes.txt",
        "transforms.json",
    ]
    assert len(read_bundle(out)["doc"]["frames"]) == 4


def test_too_few_frames_per_window_is_refused_with_the_counts(tmp_path):
    seq = FakeSequence(tmp_path / "seq")
    with pytest.raises(ADTError) as err:
        write_sequence(seq, tmp_path / "out", WINDOW_CONF.model_copy(update={"windows": 3}))
    assert str(err.value) == (
        f"{seq.path}: 3 windows of [1, 1, 2] frames after sampling one every 0.5 s (8 RGB frames have "
        "depth, segmentation and pose, over 1.750 s); a capture needs at least 2 frames: lower "
        "interval_s or use fewer windows"
    )
    assert not (tmp_path / "out").exists()
