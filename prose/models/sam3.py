"""SAM 3 video segmentation through Hugging Face transformers (``Sam3VideoModel``).

One call of :meth:`Sam3Video.segment` is one video session: the frames of a window are given to
the processor, every object name becomes a text prompt, the model propagates through the
window, and each frame's output is post-processed by the processor (masks at the frame's
resolution, one score per object, the prompt that found it) and converted to numpy
(:func:`frame_masks`). Windows, id linking and label maps are in ``prose.stages.tracking``.

torch, torchvision and transformers are imported only here, inside functions: the CPU install
never needs them. :func:`check` runs before any stage and :func:`load` before the first frame;
both fail with a :class:`~prose.config.ConfigError` naming the setting to change.
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterator, Sequence
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np

from prose.config import ConfigError, Sam3SegmentationConfig
from prose.stages.tracking import FrameMasks

SETTING = "segmentation.sam3"
_TRUE = {"1", "on", "yes", "true"}


def offline() -> bool:
    """Whether the Hugging Face hub must not be contacted (HF_HUB_OFFLINE / TRANSFORMERS_OFFLINE)."""
    return any(os.environ.get(k, "").strip().lower() in _TRUE for k in ("HF_HUB_OFFLINE", "TRANSFORMERS_OFFLINE"))


def _looks_like_path(model: str) -> bool:
    """A hub id is 'name' or 'owner/name'; anything else is meant as a directory."""
    return (
        model.startswith(("/", ".", "~")) or "\\" in model or model.count("/") > 1 or model.endswith("/") or model == ""
    )


def resolve_weights(conf: Sam3SegmentationConfig, cached_only: bool = False) -> str:
    """The checkpoint to load: a local directory with config.json and weights, or a hub id (which,
    offline or with ``cached_only``, must be in the local Hugging Face cache: what a service
    worker advertises). Raises ConfigError naming ``model``."""
    model = conf.model
    path = Path(model).expanduser()
    what = f"{SETTING}.model={model!r}"
    if path.is_dir():
        if not (path / "config.json").is_file():
            raise ConfigError(
                f"{what}: {path} has no config.json; point {SETTING}.model at a SAM 3 checkpoint "
                "directory (config.json, model.safetensors, processor files) or a hub id such as 'facebook/sam3'"
            )
        if not any(path.glob("*.safetensors")) and not any(path.glob("*.bin")):
            raise ConfigError(
                f"{what}: {path} holds no weights (*.safetensors); download the checkpoint into it "
                f"or set {SETTING}.model to a hub id such as 'facebook/sam3'"
            )
        return str(path)
    if _looks_like_path(model) or path.exists():
        raise ConfigError(
            f"{what}: no such checkpoint directory; set {SETTING}.model to a SAM 3 checkpoint "
            "directory or a hub id such as 'facebook/sam3'"
        )
    if cached_only or offline():
        from huggingface_hub import constants, try_to_load_from_cache

        cache = conf.cache_dir or constants.HF_HUB_CACHE
        found = try_to_load_from_cache(model, "config.json", cache_dir=cache)
        snapshot = Path(found).parent if isinstance(found, str) else None
        if snapshot is None or not any(snapshot.glob("*.safetensors")):
            why = " and HF_HUB_OFFLINE is set" if offline() else ""
            raise ConfigError(
                f"{what}: the hub checkpoint is not in the local Hugging Face cache ({cache}){why}; "
                f"download it first (`hf download {model}`, the repository is "
                f"gated: accept its licence and log in), set {SETTING}.cache_dir to the cache that "
                f"holds it, or set {SETTING}.model to a local checkpoint directory"
            )
    return model


def _import_torch():
    try:
        import torch
    except ImportError as exc:
        raise ConfigError(
            f"segmentation.backend='sam3' needs torch, torchvision and transformers with SAM 3 "
            f"(pip install 'prose[gpu]'): {exc}"
        ) from None
    return torch


def check_packages() -> None:
    """transformers with the SAM 3 video classes, and torchvision (the processor needs it)."""
    _import_torch()
    try:
        import transformers
        from transformers.utils import is_torchvision_available
    except ImportError as exc:
        raise ConfigError(f"segmentation.backend='sam3' needs transformers (pip install 'prose[gpu]'): {exc}") from None
    missing = [name for name in ("Sam3VideoModel", "Sam3VideoProcessor") if not hasattr(transformers, name)]
    if missing:
        raise ConfigError(
            f"segmentation.backend='sam3' needs transformers with SAM 3 video ({', '.join(missing)} "
            f"missing from transformers {transformers.__version__}): pip install 'prose[gpu]'"
        )
    if not is_torchvision_available():
        raise ConfigError(
            "segmentation.backend='sam3' needs torchvision (transformers' Sam3VideoProcessor "
            f"resizes frames with it; transformers {transformers.__version__} found it missing): "
            "pip install 'prose[gpu]' with the torchvision build that matches torch"
        )


def check_device(conf: Sam3SegmentationConfig) -> None:
    """A CUDA device that exists when one is asked for."""
    if not conf.device.startswith("cuda"):
        return
    torch = _import_torch()
    if not torch.cuda.is_available():
        raise ConfigError(
            f"{SETTING}.device={conf.device!r} but torch {torch.__version__} sees no CUDA GPU "
            f"(CUDA build: {torch.version.cuda}); run on a GPU worker, or set {SETTING}.device='cpu' "
            "(tests and debugging only: very slow)"
        )
    index = int(conf.device.partition(":")[2] or 0)
    if index >= torch.cuda.device_count():
        raise ConfigError(
            f"{SETTING}.device={conf.device!r} but only {torch.cuda.device_count()} CUDA device(s) "
            f"are visible; set {SETTING}.device to 'cuda:0'..'cuda:{torch.cuda.device_count() - 1}'"
        )


def check(conf: Sam3SegmentationConfig) -> None:
    """Everything the backend needs that can be checked without loading it: weights, GPU, packages."""
    resolve_weights(conf)
    check_device(conf)
    check_packages()


def mask_logit_offset(threshold: float) -> float:
    """The logit of a probability threshold: the processor keeps logit > 0, i.e. p > 0.5, so
    subtracting this from the mask logits makes it keep p > ``threshold``."""
    return math.log(threshold / (1.0 - threshold))


def _numpy(value: Any) -> np.ndarray:
    """A torch tensor (any device / dtype) or array-like as a numpy array."""
    if hasattr(value, "detach"):
        value = value.detach().cpu()
        if value.dtype.is_floating_point:
            value = value.float()
        return value.numpy()
    return np.asarray(value)


def frame_masks(processed: dict, height: int, width: int) -> FrameMasks:
    """One frame of ``Sam3VideoProcessor.postprocess_outputs`` as numpy: object_ids (K,), scores
    (K,), masks (K, H, W) at the frame's resolution, and prompt_to_obj_ids {prompt: [ids]}."""
    ids = _numpy(processed["object_ids"]).astype(np.int64).reshape(-1)
    if ids.size == 0:
        return FrameMasks.empty(height, width)
    masks = _numpy(processed["masks"]).astype(bool)
    if masks.shape != (ids.size, height, width):
        raise ValueError(
            f"SAM 3 returned masks of shape {masks.shape} for {ids.size} objects on a {height}x{width} frame"
        )
    prompt_of = {int(i): text for text, obj in processed["prompt_to_obj_ids"].items() for i in obj}
    missing = [int(i) for i in ids if int(i) not in prompt_of]
    if missing:
        raise ValueError(f"SAM 3 returned objects {missing} without a prompt")
    scores = _numpy(processed["scores"]).astype(np.float32).reshape(-1)
    return FrameMasks(ids, masks, scores, [prompt_of[int(i)] for i in ids])


class Sam3Video:
    """A loaded SAM 3 video model and its processor (see :func:`load`)."""

    def __init__(self, model: Any, processor: Any, device: str, dtype: Any, mask_threshold: float = 0.5):
        self.model, self.processor = model, processor
        self.device, self.dtype = device, dtype
        self.offset = mask_logit_offset(mask_threshold)

    def describe(self) -> dict:
        """What the run used, for the artifact: the library version, and whether transformers' optional
        cv-utils kernel (detection NMS, mask hole filling) was available; without it the library
        keeps every detection above the score threshold, duplicates included."""
        import importlib

        import transformers

        modeling = importlib.import_module("transformers.models.sam3_video.modeling_sam3_video")
        return {
            "transformers": transformers.__version__,
            "nms_kernel": bool(getattr(modeling, "cv_utils_kernel", None)),
        }

    def segment(self, frames: np.ndarray, prompts: Sequence[str]) -> Iterator[FrameMasks]:
        """frames: (T, H, W, 3) uint8 RGB, one window. Yields one FrameMasks per frame, in frame
        order, as the propagation produces them (the masks of a whole window are never held)."""
        import torch

        # torch's decorator (unlike a `with` around the yields) enters inference mode only while the
        # generator runs, so the caller's code between frames is not affected.
        return torch.inference_mode()(self._propagate)(frames, list(prompts))

    def _propagate(self, frames: np.ndarray, prompts: list[str]) -> Iterator[FrameMasks]:
        n, height, width = frames.shape[:3]
        session = self.processor.init_video_session(
            video=frames,
            inference_device=self.device,
            processing_device=self.device,
            video_storage_device=self.device,
            dtype=self.dtype,
        )
        self.processor.add_text_prompt(session, prompts)
        expected = 0
        for output in self.model.propagate_in_video_iterator(inference_session=session):
            if int(output.frame_idx) != expected:
                raise RuntimeError(
                    f"SAM 3 returned frame {output.frame_idx} where frame {expected} of a {n}-frame window was due"
                )
            if self.offset:
                output.obj_id_to_mask = {k: v - self.offset for k, v in output.obj_id_to_mask.items()}
            yield frame_masks(self.processor.postprocess_outputs(session, output), height, width)
            expected += 1


@lru_cache(maxsize=1)
def load(conf: Sam3SegmentationConfig) -> Sam3Video:
    """Check and load the model once per process and configuration (both captures reuse it)."""
    check(conf)
    import torch
    from transformers import Sam3VideoConfig, Sam3VideoModel, Sam3VideoProcessor

    source = resolve_weights(conf)
    cache_dir, local_only = conf.cache_dir, offline()
    dtype = getattr(torch, conf.dtype)
    try:
        config = Sam3VideoConfig.from_pretrained(source, cache_dir=cache_dir, local_files_only=local_only)
        config.score_threshold_detection = conf.score_threshold
        config.new_det_thresh = conf.new_object_threshold
        if conf.max_objects is not None:
            config.max_num_objects = conf.max_objects
        model = Sam3VideoModel.from_pretrained(
            source, config=config, dtype=dtype, cache_dir=cache_dir, local_files_only=local_only
        )
        # transformers types .to by functools.wraps(torch.nn.Module.to) (module first); unused without transformers
        model = model.to(conf.device).eval()  # type: ignore[arg-type, unused-ignore]
        processor = Sam3VideoProcessor.from_pretrained(source, cache_dir=cache_dir, local_files_only=local_only)
    except Exception as exc:  # any failure to load is a set-up problem, reported before the first frame
        raise ConfigError(
            f"{SETTING}.model={conf.model!r} could not be loaded ({type(exc).__name__}: {exc}); "
            f"check the checkpoint or set {SETTING}.model to another one"
        ) from exc
    return Sam3Video(model, processor, conf.device, dtype, conf.mask_threshold)
