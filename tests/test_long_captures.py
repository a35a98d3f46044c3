"""Long captures in bounded memory (issue 15 item 2): frames on disk read a window at a time
(:mod:`prose.io.frames`), decode writing them frame by frame, fusion's passes in windows, and
the in-process runner dropping outputs once read. Each windowed path must give exactly what
the whole-array path gives."""

import os
from pathlib import Path

import numpy as np
import pytest

from prose import chain, runner
from prose.blas import cpu_threads
from prose.config import FusionConfig, PipelineConfig
from prose.io.capture import Capture, load_capture
from prose.io.capture.decode import in_order
from prose.io.frames import FrameStack, FrameWriter
from prose.stages import fusion, segmentation, voxels
from prose.stages.voxels import voxel_cells, voxel_keys
from tests.capture_bundles import write_bundle
from tests.helpers import box_surface, geometry_from_points


def _stack(tmp_path: Path, array: np.ndarray, name: str = "x.npy") -> FrameStack:
    writer = FrameWriter(tmp_path / name, array.shape, array.dtype)
    for frame in array:
        writer.add(frame)
    return writer.finish()


ARRAY = np.random.default_rng(0).integers(0, 255, (7, 5, 6, 3)).astype(np.uint8)
KEYS = [
    3,
    -1,
    np.int64(2),
    slice(1, 5),
    slice(None, None, 2),
    slice(5, 1, -2),
    slice(3, 3),
    (2, slice(0, None, 2), slice(1, None, 2)),
    (slice(None), slice(0, None, 2), slice(1, None, 2)),
    (slice(None), 1, 2, 0),
    np.array([4, 0, 6, -7]),
    np.array([True, False, True, False, False, False, True]),
    (np.array([1, 2]), 0),
    (slice(2, 4), Ellipsis, 1),
]


@pytest.mark.parametrize("key", KEYS, ids=repr)
def test_frame_stack_indexes_like_the_array(tmp_path, key):
    stack = _stack(tmp_path, ARRAY)
    got = stack[key]
    np.testing.assert_array_equal(got, ARRAY[key])
    assert got.dtype == ARRAY.dtype and got.shape == ARRAY[key].shape


def test_frame_stack_file_is_numpys_and_reads_after_its_folder_is_gone(tmp_path):
    folder = tmp_path / "run"
    stack = _stack(folder, ARRAY)
    np.testing.assert_array_equal(np.load(folder / "x.npy"), ARRAY)  # a plain .npy
    assert (stack.shape, stack.dtype, len(stack), stack.nbytes) == (ARRAY.shape, ARRAY.dtype, 7, ARRAY.nbytes)
    (folder / "x.npy").unlink()
    folder.rmdir()
    np.testing.assert_array_equal(np.asarray(stack), ARRAY)  # the open file still reads
    stack.copy_to(tmp_path / "copy.npy")  # no file to link: copied through the open file
    np.testing.assert_array_equal(np.load(tmp_path / "copy.npy"), ARRAY)
    np.testing.assert_array_equal(stack.read(5, 99), ARRAY[5:])  # a read stops at the last frame
    with pytest.raises(IndexError, match="frame 7 out of range for 7 frames"):
        stack[7]
    with pytest.raises(IndexError, match=r"boolean index of \(3,\) for 7 frames"):
        stack[np.array([True, False, True])]
    with pytest.raises(IndexError, match="frame 9 out of range"):
        stack[np.array([1, 9])]


def test_frame_stack_copy_links_on_the_same_file_system(tmp_path):
    stack = _stack(tmp_path, ARRAY)
    stack.copy_to(tmp_path / "linked.npy")
    assert os.path.samefile(tmp_path / "linked.npy", tmp_path / "x.npy")
    stack.copy_to(tmp_path / "x.npy")  # itself: nothing to do
    np.testing.assert_array_equal(np.load(tmp_path / "x.npy"), ARRAY)


def test_frame_writer_refuses_missing_extra_and_misshapen_frames(tmp_path):
    writer = FrameWriter(tmp_path / "a.npy", (2, 3), np.float32)
    writer.add(np.zeros(3))
    with pytest.raises(ValueError, match="a.npy: 1 of 2 frames written"):
        writer.finish()
    writer = FrameWriter(tmp_path / "b.npy", (1, 3), np.float32)
    with pytest.raises(ValueError, match=r"b.npy: frame \(4,\), the stack's are \(3,\)"):
        writer.add(np.zeros(4))
    writer.add(np.zeros(3))
    with pytest.raises(ValueError, match="more than 1 frames"):
        writer.add(np.zeros(3))
    writer.abort()
    assert not (tmp_path / "b.npy").exists()
    np.save(tmp_path / "short.npy", np.zeros((4, 3), np.float32))
    with open(tmp_path / "short.npy", "r+b") as fh:
        fh.truncate(os.path.getsize(tmp_path / "short.npy") - 4)
    with pytest.raises(ValueError, match=r"short.npy: shorter than its header's \(4, 3\) float32"):
        FrameStack(tmp_path / "short.npy")


def test_decoding_into_a_folder_gives_the_in_memory_capture(tmp_path):
    write_bundle(tmp_path / "room", n=4, masks=True)
    whole = load_capture(tmp_path / "room")
    into = tmp_path / "decode"
    into.mkdir()
    streamed = load_capture(tmp_path / "room", into=into)
    for key in ("images", "depths", "masks"):
        frames = getattr(streamed, key)
        assert isinstance(frames, FrameStack) and frames.path == into / f"{key}.npy"
        np.testing.assert_array_equal(np.asarray(frames), getattr(whole, key))
    assert (np.asarray(streamed.masks) == -1).any()  # 0 in the PNGs became -1 frame by frame
    inode = os.stat(into / "images.npy").st_ino
    streamed.save(into)  # the frames are where they belong: kept, not rewritten
    assert os.stat(into / "images.npy").st_ino == inode
    loaded = Capture.load(into)
    assert isinstance(loaded.images, FrameStack) and isinstance(loaded.depths, FrameStack)
    np.testing.assert_array_equal(loaded.depths[2], whole.depths[2])
    np.testing.assert_array_equal(loaded.intrinsics, whole.intrinsics)
    whole.save(tmp_path / "saved")  # an in-memory capture saves as before
    np.testing.assert_array_equal(np.load(tmp_path / "saved/masks.npy"), whole.masks)


def test_a_failed_decode_leaves_no_partial_frames(tmp_path):
    write_bundle(tmp_path / "room", n=3)
    (tmp_path / "room/images/0002.png").write_bytes(b"not a png")
    into = tmp_path / "decode"
    into.mkdir()
    with pytest.raises(Exception, match="0002.png"):
        load_capture(tmp_path / "room", into=into)
    assert list(into.iterdir()) == []


def _scene(n_frames: int, big_ids: bool):
    """A geometry of three boxes seen in ``n_frames`` frames and raw label maps on its grid (ids
    shuffled per frame; 64-bit ids like ADT's when ``big_ids``)."""
    rng = np.random.default_rng(4)
    boxes = [box_surface((x, 0.0, 0.5), (0.4, 0.4, 0.4), rng=rng) for x in (0.0, 1.0, 2.0)]
    rows = []
    ids = np.array([5, 9, 2]) + (1 << 40 if big_ids else 0)
    for f in range(n_frames):
        labels = np.concatenate([np.full(len(b), ids[i]) for i, b in enumerate(boxes)])
        labels[rng.random(len(labels)) < 0.05] = -1
        if f % 3 == 1:  # a frame that sees box 2 as part of box 1 (absorbed by the vote)
            labels[labels == ids[2]] = ids[1]
        rows.append(labels)
    geo = geometry_from_points(np.concatenate(boxes), n_frames=n_frames)
    maps = np.stack(rows).reshape(geo.pixel_down.shape)
    return geo, segmentation.Segmentation(maps, {int(i): "box" for i in ids}, {int(i): 1.0 for i in ids}, "provided")


@pytest.mark.parametrize("big_ids", [False, True])
def test_fusion_in_windows_is_fusion_in_one_pass(monkeypatch, big_ids):
    geo, seg = _scene(9, big_ids)
    monkeypatch.setattr(fusion, "WINDOW_FRAMES", 1000)
    whole = fusion.run(FusionConfig(), geo, seg)
    monkeypatch.setattr(fusion, "WINDOW_FRAMES", 2)
    windowed = fusion.run(FusionConfig(), geo, seg)
    assert len(whole.graph.nodes) >= 2
    np.testing.assert_array_equal(windowed.label_maps, whole.label_maps)
    assert windowed.label_maps.dtype == np.int16
    assert windowed.graph.to_json() == whole.graph.to_json()
    assert windowed.provenance == whole.provenance and windowed.stats == whole.stats
    np.testing.assert_array_equal(
        fusion.frame_areas(windowed.label_maps, len(whole.graph.nodes)),
        [[(m == n.id).sum() for n in whole.graph.nodes] for m in whole.label_maps],
    )


def test_label_maps_widen_only_when_ids_do_not_fit():
    assert segmentation.label_dtype(32766) == np.int16
    assert segmentation.label_dtype(32767) == np.int32


@pytest.mark.parametrize("dense", [1 << 23, 0], ids=["dense-table", "sort"])
@pytest.mark.parametrize(
    ("offset", "voxel", "dtype"), [(0.0, 0.1, np.float32), (100.0, 0.013, np.float32), (-77.7, 0.0131, np.float64)]
)
def test_voxel_cells_are_numpys_unique_with_keys(monkeypatch, dense, offset, voxel, dtype):
    monkeypatch.setattr(voxels, "_DENSE_CELLS", dense)
    points = (np.random.default_rng(1).uniform(-1, 1, size=(20000, 3)) + offset).astype(dtype)
    inverse, counts, keys = voxel_cells(points, voxel)
    ukeys, uinv, ucounts = np.unique(voxel_keys(points, voxel), return_inverse=True, return_counts=True)
    np.testing.assert_array_equal(keys, ukeys)
    np.testing.assert_array_equal(inverse, uinv.ravel())
    np.testing.assert_array_equal(counts, ucounts)


def test_frames_decode_in_order_on_threads_and_the_first_error_wins():
    assert list(in_order(lambda x: x * x, range(50), 3)) == [x * x for x in range(50)]

    def fail_from_7(x):
        if x >= 7:
            raise ValueError(f"frame {x}")
        return x

    with pytest.raises(ValueError, match="frame 7"):
        list(in_order(fail_from_7, range(20), 4))


def test_decode_threads_follow_the_workers_setting(monkeypatch):
    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    assert cpu_threads() == 1
    monkeypatch.setenv("OMP_NUM_THREADS", "3")
    assert cpu_threads() == 3
    monkeypatch.delenv("OMP_NUM_THREADS")
    assert 1 <= cpu_threads() <= 4


def test_runner_drops_outputs_once_their_last_reader_ran():
    plan = chain.steps(PipelineConfig(), "registration")
    last = runner._last_uses(plan, runner.RESULT_STAGES)
    assert last[("segmentation", "reference")] == ("fusion", "reference")
    assert last[("segmentation", "source")] == ("fusion", "source")
    assert not any(stage in runner.RESULT_STAGES for stage, _ in last)


@pytest.mark.slow
def test_register_pair_decodes_to_disk_and_keeps_what_the_result_needs(pair, monkeypatch):
    kept = {}
    real = runner.LocalRun.run

    def spy(self, stage, role, kind="registration"):
        out = real(self, stage, role, kind)
        kept[(stage.name, role)] = set(self.outputs)
        return out

    monkeypatch.setattr(runner.LocalRun, "run", spy)
    # one process: what it keeps is what this test reads (side by side, the reference's are the child's)
    result = runner.register_pair(PipelineConfig(), pair / "reference", pair / "source", parallel=False)
    assert result.document["valid"]
    assert isinstance(result.reference.capture.images, FrameStack)
    assert ("segmentation", "reference") in kept[("segmentation", "source")]
    assert ("segmentation", "reference") not in kept[("fusion", "reference")]
    assert ("fusion", "reference") in kept[("finalize", None)]
    assert np.asarray(result.source.capture.images[0]).shape[-1] == 3  # readable after the run's folder went


def test_frame_stack_reads_without_preadv(tmp_path, monkeypatch):
    """macOS has pread but not preadv: the copy path reads the same frames."""
    stack = _stack(tmp_path, ARRAY)
    monkeypatch.delattr(os, "preadv", raising=False)
    np.testing.assert_array_equal(stack[1:6:2], ARRAY[1:6:2])
