"""Segmentation backend ``sam3``: windows, id linking, smallest-area label maps and start-up
checks (numpy only). The transformers adapter is tested in tests/test_segmentation_sam3_adapter.py."""

import sys
import types

import numpy as np
import pytest

from prose import chain
from prose.config import ConfigError, PipelineConfig, Sam3SegmentationConfig, SegmentationConfig, build_config
from prose.io.capture import Capture
from prose.models import sam3 as sam3_model
from prose.models.geometry_math import plan_windows
from prose.stages import segmentation
from prose.stages.segmentation import prompt_names
from prose.stages.tracking import FrameMasks, SegmentationError, label_map, link_instances, track_in_windows

# --------------------------------------------------------------------------- label maps


def box(shape, rows, cols):
    m = np.zeros(shape, bool)
    m[rows[0] : rows[1], cols[0] : cols[1]] = True
    return m


def test_label_map_smallest_mask_wins_then_lower_id():
    shape = (4, 5)
    masks = np.stack(
        [
            box(shape, (0, 4), (0, 5)),  # id 7: whole frame (20 px)
            box(shape, (0, 2), (0, 3)),  # id 3: 6 px
            box(shape, (1, 2), (1, 3)),  # id 9: 2 px inside id 3
            box(shape, (3, 4), (4, 5)),  # id 5: 1 px ...
            box(shape, (3, 4), (4, 5)),
        ]
    )  # id 2: ... the same pixel, same area: lower id wins
    ids = np.array([7, 3, 9, 5, 2])
    expected = np.array([[3, 3, 3, 7, 7], [3, 9, 9, 7, 7], [7, 7, 7, 7, 7], [7, 7, 7, 7, 2]], np.int32)
    np.testing.assert_array_equal(label_map(masks, ids), expected)
    order = [4, 2, 0, 3, 1]  # the input order does not matter
    np.testing.assert_array_equal(label_map(masks[order], ids[order]), expected)
    empty = label_map(np.zeros((0, *shape), bool), np.zeros(0, np.int64))
    assert empty.dtype == np.int32 and (empty == -1).all()


# --------------------------------------------------------------------------- windows


@pytest.mark.parametrize(
    "n, length, overlap, expected",
    [
        (3, 4, 1, [(0, 3)]),
        (4, 4, 1, [(0, 4)]),
        (5, 4, 1, [(0, 4), (1, 5)]),
        (10, 4, 1, [(0, 4), (3, 7), (6, 10)]),
        (11, 4, 1, [(0, 4), (3, 7), (6, 10), (7, 11)]),
        (10, 4, 2, [(0, 4), (2, 6), (4, 8), (6, 10)]),
        (267, 64, 8, [(0, 64), (56, 120), (112, 176), (168, 232), (203, 267)]),
    ],
)
def test_plan_windows_exact_ranges(n, length, overlap, expected):
    assert plan_windows(n, length, overlap) == expected


def test_plan_windows_cover_every_frame_with_the_overlap():
    for n in range(1, 60):
        for length, overlap in [(2, 1), (5, 1), (5, 4), (16, 3)]:
            w = plan_windows(n, length, overlap)
            assert w[0][0] == 0 and w[-1][1] == n
            assert all(e - s == min(length, n) for s, e in w)
            assert all(s1 > s0 and e0 - s1 >= overlap for (s0, e0), (s1, _) in zip(w, w[1:]))


def test_window_settings_are_validated():
    with pytest.raises(ValueError, match=r"window overlap 4 must be in \[1, 3\]"):
        plan_windows(10, 4, 4)
    with pytest.raises(
        ConfigError,
        match=r"segmentation.sam3: Value error, window_overlap \(8\) must be smaller than window_frames \(8\)",
    ):
        build_config({"segmentation": {"sam3": {"window_frames": 8}}})


# --------------------------------------------------------------------------- linking


def frame(shape, items):
    """FrameMasks from [(id, name, mask, score)]."""
    if not items:
        return FrameMasks.empty(*shape)
    return FrameMasks(
        np.array([i for i, *_ in items], np.int64),
        np.stack([m for _, _, m, _ in items]),
        np.array([s for *_, s in items], np.float32),
        [n for _, n, _, _ in items],
    )


def test_link_instances_by_pooled_iou_same_name_one_to_one():
    shape = (8, 8)
    chair, table = box(shape, (0, 4), (0, 4)), box(shape, (4, 8), (4, 8))
    shifted = box(shape, (0, 4), (1, 5))  # 12 of 16 px shared with chair: IoU 12 / 20 = 0.6
    previous = [frame(shape, [(10, "chair", chair, 0.9), (11, "table", table, 0.8)])] * 2
    current = [
        frame(
            shape,
            [
                (0, "chair", shifted, 0.7),
                (1, "table", table, 0.8),
                (2, "lamp", chair, 0.9),
                (3, "chair", box(shape, (0, 4), (2, 6)), 0.9),
            ],
        )
    ] * 2  # IoU 8 / 24 with chair
    assert link_instances(previous, current, 0.6) == {0: 10, 1: 11}  # the lamp lies on the chair but is no chair
    assert link_instances(previous, current, 0.61) == {1: 11}
    assert link_instances(previous, current, 0.3) == {0: 10, 1: 11}  # chair 10 goes to its best match only


def test_link_instances_pools_frames_and_handles_empty_frames():
    shape = (4, 4)
    a = box(shape, (0, 2), (0, 2))
    # Frame 0: both see the object. Frame 1: only the previous window does -> pooled IoU 4 / 8.
    previous = [frame(shape, [(5, "cup", a, 0.5)]), frame(shape, [(5, "cup", a, 0.5)])]
    current = [frame(shape, [(0, "cup", a, 0.5)]), frame(shape, [])]
    assert link_instances(previous, current, 0.5) == {0: 5}
    assert link_instances(previous, current, 0.51) == {}
    assert link_instances([frame(shape, [])], [frame(shape, [(0, "cup", a, 0.5)])], 0.1) == {}


# --------------------------------------------------------------------------- windows merged into one labelling


def scripted_segmenter(shape, tracks, calls):
    """segment(start, end) for objects {name: (frames, mask, score per window index)}, numbering the
    objects of each window from 0 in reverse name order (ids are local to a window, as in SAM 3)."""

    def segment(start, end):
        k = len(calls)
        calls.append((start, end))
        out = []
        for f in range(start, end):
            items = []
            for local, name in enumerate(sorted(tracks, reverse=True)):
                frames, mask, scores = tracks[name]
                if f in frames:
                    items.append((local, name, mask, scores[k]))
            out.append(frame(shape, items))
        return out

    return segment


def test_track_in_windows_keeps_ids_across_windows():
    shape = (6, 6)
    sofa, lamp, cup = box(shape, (0, 6), (0, 6)), box(shape, (1, 3), (1, 3)), box(shape, (4, 5), (4, 5))
    tracks = {
        "sofa": (range(10), sofa, [0.6, 0.9, 0.7]),
        "lamp": (range(5, 10), lamp, [0.0, 0.8, 0.5]),  # appears in window 1, inside the sofa
        "cup": ({1, 8}, cup, [0.4, 0.0, 0.3]),
    }  # leaves view: no shared frame, new id
    calls = []
    maps, names, scores, info = track_in_windows(scripted_segmenter(shape, tracks, calls), 10, shape, 4, 1, 0.5)
    assert calls == [(0, 4), (3, 7), (6, 10)]
    assert names == {0: "sofa", 1: "cup", 2: "lamp", 3: "cup"}
    assert scores == pytest.approx({0: 0.9, 1: 0.4, 2: 0.8, 3: 0.3})  # the best score over the windows
    expected = np.zeros((10, *shape), np.int32)
    expected[5:, 1:3, 1:3] = 2  # the smaller lamp wins over the sofa
    expected[1, 4, 4] = 1
    expected[8, 4, 4] = 3
    np.testing.assert_array_equal(maps, expected)
    assert info["windows"] == [
        {"frames": [0, 4], "instances": 2, "linked": 0},
        {"frames": [3, 7], "instances": 2, "linked": 1},
        {"frames": [6, 10], "instances": 3, "linked": 2},
    ]


def test_track_in_windows_refuses_a_window_of_the_wrong_length():
    with pytest.raises(SegmentationError, match=r"returned 1 frames for window \[0, 3\)"):
        track_in_windows(lambda s, e: [FrameMasks.empty(2, 2)], 3, (2, 2), 4, 1, 0.5)
    with pytest.raises(SegmentationError, match=r"returned more than 3 frames for window \[0, 3\)"):
        track_in_windows(lambda s, e: iter([FrameMasks.empty(2, 2)] * 4), 3, (2, 2), 4, 1, 0.5)


# --------------------------------------------------------------------------- the stage


def capture(n=5, h=6, w=8):
    images = np.zeros((n, h, w, 3), np.uint8)
    images[:, :3, :4] = (200, 30, 30)  # a red block in every frame
    return Capture(name="c", path="/data/cap", kind="video", images=images, frame_names=[str(i) for i in range(n)])


class ColourModel:
    """Scripted stand-in for prose.models.sam3.Sam3Video: prompt 'red box' finds the red pixels."""

    def __init__(self):
        self.windows = []

    def describe(self):
        return {"nms_kernel": True}

    def segment(self, frames, prompts):
        self.windows.append((len(frames), list(prompts)))
        out = []
        for f in frames:
            red = (f[..., 0] > 150) & (f[..., 1] < 80)
            items = [(3, "red box", red, 0.75)] if "red box" in prompts and red.any() else []
            out.append(frame(f.shape[:2], items))
        return out


def test_sam3_stage_writes_the_common_artifact(monkeypatch, tmp_path):
    model = ColourModel()
    monkeypatch.setattr(sam3_model, "load", lambda conf: model)
    conf = SegmentationConfig(backend="sam3", sam3={"window_frames": 3, "window_overlap": 1})
    seg = segmentation.run(conf, capture(), None, names=[" red box", "chair", "red box", ""])
    assert model.windows == [(3, ["red box", "chair"]), (3, ["red box", "chair"])]
    assert seg.backend == "sam3" and seg.names == {0: "red box"} and seg.scores == {0: 0.75}
    assert seg.label_maps.shape == (5, 6, 8) and seg.label_maps.dtype == np.int32
    assert (seg.label_maps[:, :3, :4] == 0).all() and (seg.label_maps[:, 3:] == -1).all()
    assert (
        seg.info["prompts"] == ["red box", "chair"] and seg.info["model"] == "facebook/sam3" and seg.info["nms_kernel"]
    )
    assert [w["frames"] for w in seg.info["windows"]] == [[0, 3], [2, 5]]
    seg.save(tmp_path)
    back = segmentation.Segmentation.load(tmp_path)
    np.testing.assert_array_equal(back.label_maps, seg.label_maps)
    assert back.names == seg.names and back.scores == seg.scores and back.backend == "sam3"


@pytest.mark.parametrize("names", [None, [], ["  ", ""]])
def test_sam3_without_names_fails_before_loading(monkeypatch, names):
    monkeypatch.setattr(sam3_model, "load", lambda conf: pytest.fail("the model must not load without prompts"))
    with pytest.raises(
        SegmentationError,
        match="segmentation.backend='sam3' prompts SAM 3 with the object names "
        "of the listing stage, and got none: run the listing stage first",
    ):
        segmentation.run(SegmentationConfig(backend="sam3"), capture(), None, names=names)


def test_prompt_names_strip_and_deduplicate():
    assert prompt_names(["chair ", "chair", " table", "Chair"]) == ["chair", "table", "Chair"]


# --------------------------------------------------------------------------- start-up failures


def test_missing_local_checkpoint_named(tmp_path):
    conf = Sam3SegmentationConfig(model=str(tmp_path / "nowhere"), device="cpu")
    with pytest.raises(
        ConfigError,
        match=r"segmentation.sam3.model='.*nowhere': no such checkpoint directory; "
        r"set segmentation.sam3.model to a SAM 3 checkpoint directory",
    ):
        sam3_model.check(conf)
    (tmp_path / "ckpt").mkdir()
    with pytest.raises(ConfigError, match=r"ckpt has no config.json; point segmentation.sam3.model at a SAM 3"):
        sam3_model.resolve_weights(Sam3SegmentationConfig(model=str(tmp_path / "ckpt")))
    (tmp_path / "ckpt/config.json").write_text("{}")
    with pytest.raises(ConfigError, match=r"ckpt holds no weights \(\*.safetensors\)"):
        sam3_model.resolve_weights(Sam3SegmentationConfig(model=str(tmp_path / "ckpt")))
    (tmp_path / "ckpt/model.safetensors").write_bytes(b"")
    assert sam3_model.resolve_weights(Sam3SegmentationConfig(model=str(tmp_path / "ckpt"))) == str(tmp_path / "ckpt")


def fake_hub_cache(root, repo="facebook/sam3", weights=True):
    """The layout huggingface_hub writes: models--owner--name/{refs/main, snapshots/<rev>/...}."""
    base = root / ("models--" + repo.replace("/", "--"))
    snap = base / "snapshots" / "0123abc"
    snap.mkdir(parents=True)
    (base / "refs").mkdir()
    (base / "refs/main").write_text("0123abc")
    (snap / "config.json").write_text("{}")
    if weights:
        (snap / "model.safetensors").write_bytes(b"")


def test_hub_id_offline_must_be_cached(tmp_path, monkeypatch):
    pytest.importorskip("huggingface_hub")
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    conf = Sam3SegmentationConfig(cache_dir=str(tmp_path), device="cpu")
    with pytest.raises(
        ConfigError,
        match=r"segmentation.sam3.model='facebook/sam3': the hub checkpoint is not in "
        r"the local Hugging Face cache \(.*\) and HF_HUB_OFFLINE is set; download "
        r"it first \(`hf download facebook/sam3`",
    ):
        sam3_model.resolve_weights(conf)
    fake_hub_cache(tmp_path, weights=False)
    with pytest.raises(ConfigError, match="is not in the local Hugging Face cache"):
        sam3_model.resolve_weights(conf)
    (tmp_path / "models--facebook--sam3/snapshots/0123abc/model.safetensors").write_bytes(b"")
    assert sam3_model.resolve_weights(conf) == "facebook/sam3"
    monkeypatch.delenv("HF_HUB_OFFLINE")
    assert (
        sam3_model.resolve_weights(Sam3SegmentationConfig(model="someone/else")) == "someone/else"
    )  # online: from_pretrained fetches it


def test_missing_gpu_named(tmp_path):
    torch = pytest.importorskip("torch")
    if torch.cuda.is_available():
        pytest.skip("a CUDA GPU is present")
    fake_hub_cache(tmp_path)
    conf = Sam3SegmentationConfig(cache_dir=str(tmp_path))  # device 'cuda' by default
    with pytest.raises(
        ConfigError,
        match=r"segmentation.sam3.device='cuda' but torch .* sees no CUDA GPU .*; run on a "
        r"GPU worker, or set segmentation.sam3.device='cpu'",
    ):
        sam3_model.check(conf)


def test_missing_packages_named(monkeypatch):
    monkeypatch.setitem(sys.modules, "torch", None)  # import torch -> ImportError
    with pytest.raises(
        ConfigError,
        match=r"segmentation.backend='sam3' needs torch, torchvision and transformers "
        r"with SAM 3 \(pip install 'prose\[gpu\]'\)",
    ):
        sam3_model.check_packages()


def test_missing_torchvision_named():
    pytest.importorskip("torch")
    transformers = pytest.importorskip("transformers")
    if transformers.utils.is_torchvision_available():
        pytest.skip("torchvision is installed")
    with pytest.raises(
        ConfigError,
        match=r"segmentation.backend='sam3' needs torchvision \(transformers' "
        r"Sam3VideoProcessor resizes frames with it",
    ):
        sam3_model.check_packages()


def test_pipeline_refuses_a_sam3_setup_before_any_stage(tmp_path, monkeypatch):
    conf = PipelineConfig(
        segmentation={"backend": "sam3", "sam3": {"model": str(tmp_path / "missing")}}, listing={"backend": "vlm"}
    )
    monkeypatch.setattr(
        chain, "probe_capture", lambda path, c: types.SimpleNamespace(kind="bundle", has_depth=True, has_masks=False)
    )
    with pytest.raises(ConfigError, match=r"segmentation.sam3.model='.*missing': no such checkpoint directory"):
        chain.check(conf, {"reference": tmp_path / "a", "source": tmp_path / "b"})


def test_load_fails_at_start_not_mid_way(tmp_path, monkeypatch):
    """A load failure is raised by the stage before the first window is segmented."""

    def failing(conf):
        raise ConfigError("segmentation.sam3.model='x' could not be loaded: boom")

    monkeypatch.setattr(sam3_model, "load", failing)
    monkeypatch.setattr(segmentation, "track_in_windows", lambda *a, **k: pytest.fail("no frame may be segmented"))
    with pytest.raises(ConfigError, match="could not be loaded: boom"):
        segmentation.run(SegmentationConfig(backend="sam3"), capture(), None, names=["chair"])
