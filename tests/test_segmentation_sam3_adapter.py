"""Segmentation backend ``sam3``: the transformers adapter on a tiny randomly initialised SAM 3 video
model and on scripted outputs of the library's own types (torch + transformers, skipped without).
The numpy-only parts (windows, linking, label maps, start-up checks) are in test_segmentation_sam3.py."""

import importlib.util
import json
import types

import numpy as np
import pytest

from prose import cli
from prose.config import ConfigError, Sam3SegmentationConfig, SegmentationConfig, build_config
from prose.eval import tiny_models
from prose.io.capture import Capture
from prose.models import sam3 as sam3_model
from prose.stages import segmentation

# --------------------------------------------------------------------------- the transformers adapter


@pytest.fixture(scope="module")
def sam3_lib():
    mp = pytest.MonkeyPatch()
    lib = stand_in_processor(mp)
    threads = lib.torch.get_num_threads()
    lib.torch.set_num_threads(1)  # a few-MB model: thread hand-offs cost more than they win (20x on 2 busy cores)
    yield lib
    lib.torch.set_num_threads(threads)
    mp.undo()


def stand_in_processor(mp):
    """torch, transformers' SAM 3 video modules, and a processor built from stand-in pieces.

    transformers' Sam3VideoProcessor resizes frames with torchvision, and the CPU venv has none
    (PyPI's torchvision wheel is linked against CUDA torch). Its own methods run here unchanged
    (init_video_session, add_text_prompt, postprocess_outputs); only the torchvision-backed
    video resize, the CLIP tokenizer files (downloads) and torchvision's masks_to_boxes are stood in for.
    """
    torch = pytest.importorskip("torch")
    pytest.importorskip("transformers")
    import importlib

    import torch.nn.functional as F
    from transformers import BatchEncoding

    processing = importlib.import_module("transformers.models.sam3_video.processing_sam3_video")
    modeling = importlib.import_module("transformers.models.sam3_video.modeling_sam3_video")

    class Tokenizer:
        def __call__(self, text, return_tensors="pt", padding="max_length", max_length=32):
            ids = [1] + [2 + ord(c) % 90 for c in text][: max_length - 2] + [99]
            mask = [1] * len(ids) + [0] * (max_length - len(ids))
            return BatchEncoding(
                {
                    "input_ids": torch.tensor([ids + [0] * (max_length - len(ids))]),
                    "attention_mask": torch.tensor([mask]),
                }
            )

    class VideoResize:
        def __init__(self, size):
            self.size = size

        def __call__(self, videos, device="cpu", return_tensors="pt"):
            v = torch.as_tensor(np.stack(videos)).permute(0, 3, 1, 2).float()
            x = F.interpolate(v, size=(self.size, self.size), mode="bilinear", align_corners=False) / 127.5 - 1.0
            return types.SimpleNamespace(pixel_values_videos=x[None], original_sizes=[list(v.shape[-2:])])

    class Processor(processing.Sam3VideoProcessor):
        def __init__(self, size):  # no hub files: the pieces above instead of ProcessorMixin's loading
            self.tokenizer, self.video_processor, self.target_size = Tokenizer(), VideoResize(size), size

    def masks_to_boxes(masks):
        boxes = torch.zeros(len(masks), 4)
        for k, m in enumerate(masks):
            ys, xs = torch.nonzero(m, as_tuple=True)
            boxes[k] = torch.stack([xs.min(), ys.min(), xs.max(), ys.max()]).float()
        return boxes

    if not hasattr(processing, "masks_to_boxes"):
        mp.setattr(processing, "masks_to_boxes", masks_to_boxes, raising=False)
    mp.setattr(
        modeling, "cv_utils_kernel", False
    )  # the optional hub kernel (NMS, hole filling): never fetched in tests
    return types.SimpleNamespace(torch=torch, Processor=Processor, modeling=modeling)


def test_frame_masks_converts_processor_output():
    torch = pytest.importorskip("torch")
    masks = torch.zeros(2, 3, 4, dtype=torch.bool)
    masks[0, 0, 0] = masks[1, 2, 3] = True
    processed = {
        "object_ids": torch.tensor([4, 9]),
        "scores": torch.tensor([0.25, 0.75], dtype=torch.bfloat16),
        "masks": masks,
        "prompt_to_obj_ids": {"table": [9], "chair": [4]},
    }
    fm = sam3_model.frame_masks(processed, 3, 4)
    assert fm.ids.tolist() == [4, 9] and fm.names == ["chair", "table"] and fm.scores.tolist() == [0.25, 0.75]
    assert fm.masks.dtype == bool and fm.masks.sum() == 2 and fm.masks[1, 2, 3]
    with pytest.raises(ValueError, match=r"masks of shape \(2, 3, 4\) for 2 objects on a 6x4 frame"):
        sam3_model.frame_masks(processed, 6, 4)
    with pytest.raises(ValueError, match=r"objects \[9\] without a prompt"):
        sam3_model.frame_masks({**processed, "prompt_to_obj_ids": {"chair": [4]}}, 3, 4)
    empty = {
        "object_ids": torch.zeros(0, dtype=torch.int64),
        "scores": torch.zeros(0),
        "masks": torch.zeros(0, 3, 4, dtype=torch.bool),
        "prompt_to_obj_ids": {},
    }
    assert sam3_model.frame_masks(empty, 3, 4).masks.shape == (0, 3, 4)
    assert sam3_model.mask_logit_offset(0.5) == 0 and sam3_model.mask_logit_offset(0.8) == pytest.approx(np.log(4))


def scripted_model(lib, logits, scores, prompt_of, suppressed=()):
    """A model double whose propagation yields the library's Sam3VideoSegmentationOutput for every
    frame, with the given low-resolution mask logits {obj id: (h, w)}."""
    torch = lib.torch

    def propagate_in_video_iterator(inference_session):
        inference_session.obj_id_to_prompt_id.update(prompt_of)
        for f in range(inference_session.num_frames):
            yield lib.modeling.Sam3VideoSegmentationOutput(
                object_ids=sorted(logits),
                frame_idx=f,
                obj_id_to_mask={i: torch.as_tensor(m, dtype=torch.float32)[None] for i, m in logits.items()},
                obj_id_to_score=dict(scores),
                obj_id_to_tracker_score=dict(scores),
                removed_obj_ids=set(),
                suppressed_obj_ids=set(suppressed),
            )

    return types.SimpleNamespace(propagate_in_video_iterator=propagate_in_video_iterator)


def test_adapter_mask_threshold_names_scores_on_library_outputs(sam3_lib):
    left = np.where(np.arange(4) < 2, 2.0, -2.0)[None, :].repeat(4, 0)  # low-res 4x4: +2 | -2
    logits = {0: left, 1: left.T.copy(), 2: left}  # 1: top half; 2: suppressed
    model = scripted_model(sam3_lib, logits, {0: 0.9, 1: 0.6, 2: 0.95}, {0: 0, 1: 1, 2: 0}, suppressed={2})
    frames = np.zeros((2, 8, 8, 3), np.uint8)
    torch = sam3_lib.torch
    loose = list(
        sam3_model.Sam3Video(model, sam3_lib.Processor(8), "cpu", torch.float32, 0.5).segment(
            frames, ["chair", "table"]
        )
    )
    strict = list(
        sam3_model.Sam3Video(model, sam3_lib.Processor(8), "cpu", torch.float32, 0.8).segment(
            frames, ["chair", "table"]
        )
    )
    assert len(loose) == 2
    fm = loose[1]
    assert fm.ids.tolist() == [0, 1] and fm.names == ["chair", "table"]  # 2 hidden by the library
    assert fm.scores.tolist() == pytest.approx([0.9, 0.6])
    # Bilinear x2: column 3 interpolates to +1 (p = 0.73), column 4 to -1.
    np.testing.assert_array_equal(fm.masks[0], np.arange(8)[None, :].repeat(8, 0) < 4)
    np.testing.assert_array_equal(fm.masks[1], np.arange(8)[:, None].repeat(8, 1) < 4)
    np.testing.assert_array_equal(strict[1].masks[0], np.arange(8)[None, :].repeat(8, 0) < 3)  # p > 0.8 only


def test_adapter_end_to_end_on_a_tiny_random_sam3(sam3_lib, monkeypatch, tmp_path):
    torch = sam3_lib.torch
    model, size = tiny_models.sam3_model(), tiny_models.TINY_SIZE
    adapter = sam3_model.Sam3Video(model, sam3_lib.Processor(size), "cpu", torch.float32)
    frames = np.random.default_rng(0).integers(0, 255, (3, 30, 40, 3), dtype=np.uint8)
    out = list(adapter.segment(frames, ["chair", "table"]))
    assert len(out) == 3
    for fm in out:
        assert fm.masks.shape == (len(fm.ids), 30, 40) and fm.masks.dtype == bool
        assert len(set(fm.ids.tolist())) == len(fm.ids) and set(fm.names) <= {"chair", "table"}
        assert ((fm.scores >= 0) & (fm.scores <= 1)).all()
    assert any(fm.masks.any() for fm in out)
    # The whole stage on that model: two windows of 2 frames sharing 1.
    monkeypatch.setattr(sam3_model, "load", lambda conf: adapter)
    cap = Capture(name="c", path="/x", kind="video", images=frames, frame_names=["0", "1", "2"])
    conf = SegmentationConfig(
        backend="sam3", sam3={"device": "cpu", "dtype": "float32", "window_frames": 2, "window_overlap": 1}
    )
    seg = segmentation.run(conf, cap, None, names=["chair", "table"])
    assert seg.label_maps.shape == (3, 30, 40) and seg.label_maps.dtype == np.int32
    present = {int(i) for i in np.unique(seg.label_maps) if i >= 0}
    assert present and present == set(seg.names) == set(seg.scores)
    assert set(seg.names.values()) <= {"chair", "table"}
    assert [w["frames"] for w in seg.info["windows"]] == [[0, 2], [1, 3]]
    assert seg.info["nms_kernel"] is False and seg.info["transformers"]  # the kernel is kept out of tests
    seg.save(tmp_path)
    assert json.loads((tmp_path / "segmentation.json").read_text())["backend"] == "sam3"


def test_load_reads_a_saved_checkpoint_and_applies_the_settings(sam3_lib, monkeypatch, tmp_path):
    """load(): the real from_pretrained path on a checkpoint written by save_pretrained; the
    processor (tokenizer files, torchvision) is the stand-in."""
    import transformers

    torch = sam3_lib.torch
    model, size = tiny_models.sam3_model(), tiny_models.TINY_SIZE
    model.save_pretrained(tmp_path / "ckpt")
    monkeypatch.setattr(sam3_model, "check_packages", lambda: None)  # torchvision is missing here (see sam3_lib)
    monkeypatch.setattr(
        transformers,
        "Sam3VideoProcessor",
        types.SimpleNamespace(from_pretrained=lambda source, **kw: sam3_lib.Processor(size)),
    )
    conf = Sam3SegmentationConfig(
        model=str(tmp_path / "ckpt"),
        device="cpu",
        dtype="float32",
        score_threshold=0.3,
        new_object_threshold=0.4,
        max_objects=2,
        mask_threshold=0.6,
    )
    sam3_model.load.cache_clear()
    loaded = sam3_model.load(conf)
    assert sam3_model.load(conf) is loaded  # both captures share one model
    m = loaded.model
    assert (m.score_threshold_detection, m.new_det_thresh, m.max_num_objects) == (0.3, 0.4, 2)
    assert next(m.parameters()).dtype == torch.float32 and loaded.offset == pytest.approx(np.log(1.5))
    state = model.state_dict()
    assert all(torch.equal(v, state[k]) for k, v in m.state_dict().items())  # the saved weights, not a fresh init
    frames = np.zeros((2, 12, 16, 3), np.uint8)
    assert len(list(loaded.segment(frames, ["chair"]))) == 2
    # A broken checkpoint fails in load, naming the setting.
    (tmp_path / "ckpt/model.safetensors").write_bytes(b"not a safetensors file")
    sam3_model.load.cache_clear()
    with pytest.raises(
        ConfigError,
        match=r"segmentation.sam3.model='.*ckpt' could not be loaded \(.*\); check the "
        r"checkpoint or set segmentation.sam3.model to another one",
    ):
        sam3_model.load(conf)
    sam3_model.load.cache_clear()


def test_adapter_streams_frames_without_leaking_inference_mode(sam3_lib):
    torch = sam3_lib.torch
    left = np.where(np.arange(4) < 2, 2.0, -2.0)[None, :].repeat(4, 0)
    model = scripted_model(sam3_lib, {0: left}, {0: 0.9}, {0: 0})
    frames = iter(
        sam3_model.Sam3Video(model, sam3_lib.Processor(8), "cpu", torch.float32).segment(
            np.zeros((3, 8, 8, 3), np.uint8), ["chair"]
        )
    )
    first = next(frames)
    assert not torch.is_inference_mode_enabled()  # between frames the caller runs normally
    assert first.names == ["chair"] and len(list(frames)) == 2


@pytest.mark.skipif(importlib.util.find_spec("torchvision") is None, reason="torchvision not installed (make test)")
@pytest.mark.skipif(importlib.util.find_spec("depth_anything_3") is None, reason="depth-anything-3 not installed")
def test_tiny_models_cli_writes_checkpoints_the_real_loaders_read(sam3_lib, tmp_path, capsys):
    """``prose tiny-models``: a SAM 3 checkpoint with the real Sam3VideoProcessor (tokenizer,
    image and video processors) that load() reads and runs, and options the foundation preset takes."""
    assert cli.main(["tiny-models", str(tmp_path / "m")]) == 0
    options = json.loads(capsys.readouterr().out)
    conf = build_config(options, preset="foundation")
    assert conf.segmentation.sam3.model == str((tmp_path / "m" / "sam3").resolve())
    assert conf.geometry.model.weights == str((tmp_path / "m" / "da3").resolve())
    sam3_model.load.cache_clear()
    loaded = sam3_model.load(conf.segmentation.sam3)
    assert type(loaded.processor).__name__ == "Sam3VideoProcessor"
    assert loaded.processor.tokenizer("chair")["input_ids"][:2] == [0, 2 + ord("c") - ord("a")]  # bos, "c"
    frames = np.random.default_rng(0).integers(0, 255, (2, 30, 40, 3), np.uint8)
    out = list(loaded.segment(frames, ["chair", "table"]))
    assert len(out) == 2 and out[0].masks.shape[1:] == (30, 40) and len(out[0].ids) > 0  # thresholds at 0
    sam3_model.load.cache_clear()
