"""Tiny randomly initialised stand-ins for the released foundation models, written to disk the way
the released checkpoints are laid out, so the GPU worker's real loading and inference code runs on
a CPU with no downloaded weights (tests, ``make deploy-test``, a first smoke run of a deployment).

- :func:`write_da3`: Depth Anything 3 (``DepthAnything3Net``, DA3-Small's architecture, random
  weights; ``config.json`` + ``model.safetensors`` as ``prose.models.da3.save_module`` writes
  them). About 100 MB.
- :func:`write_sam3`: SAM 3 video (``transformers.Sam3VideoModel`` with 1-2 layers per part and a
  56 px input, a few MB) plus a real ``Sam3VideoProcessor`` (image and video processors sized to
  56 px, a CLIP tokenizer over a 100-token vocabulary of single characters), saved with
  ``save_pretrained``; ``Sam3VideoProcessor.from_pretrained`` reads it back. Needs torchvision.

Their outputs are random: depth and masks of no meaning. What they show is that every stage of the
foundation chain loads, runs and writes its artifact on the real code paths.
``prose tiny-models DIR`` writes both and prints the options that point a deployment at them.

torch, transformers and depth_anything_3 are imported inside the functions: this module is on the
tooling side (``prose.eval``) and the CPU install has none of them.
"""

from __future__ import annotations

import string
from pathlib import Path
from typing import Any

from prose.models import da3

#: The SAM 3 stand-in's input size (pixels, square) and hidden widths.
TINY_SIZE, TINY_HIDDEN = 56, 128
TINY_SMALL: dict[str, Any] = {"num_attention_heads": 2, "intermediate_size": 64}
#: DA3 preset whose architecture the random network has, and the input size it is run at.
DA3_PRESET, DA3_INPUT = "da3-small", 70
#: CLIP's special tokens (its tokenizer's defaults).
_BOS, _EOS = "<|startoftext|>", "<|endoftext|>"


def sam3_vision_config() -> Any:
    from transformers.models.sam3.configuration_sam3 import Sam3VisionConfig, Sam3ViTConfig

    return Sam3VisionConfig(
        fpn_hidden_size=TINY_HIDDEN,
        backbone_config=Sam3ViTConfig(
            hidden_size=32,
            num_hidden_layers=2,
            image_size=TINY_SIZE,
            patch_size=14,
            window_size=2,
            global_attn_indexes=[1],
            pretrain_image_size=TINY_SIZE,
            **TINY_SMALL,
        ),
    )


def sam3_detector_config() -> Any:
    from transformers.models.sam3.configuration_sam3 import (
        Sam3Config,
        Sam3DETRDecoderConfig,
        Sam3DETREncoderConfig,
        Sam3GeometryEncoderConfig,
        Sam3MaskDecoderConfig,
    )

    hidden, small = TINY_HIDDEN, TINY_SMALL
    text: dict[str, Any]
    text = {
        "vocab_size": 100,
        "hidden_size": 32,
        "projection_dim": 32,
        "num_hidden_layers": 1,
        "max_position_embeddings": 32,
        "bos_token_id": 0,  # clip_tokenizer's ids
        "eos_token_id": 1,
        "pad_token_id": 1,
        **small,
    }
    return Sam3Config(
        vision_config=sam3_vision_config(),
        text_config=text,
        geometry_encoder_config=Sam3GeometryEncoderConfig(hidden_size=hidden, num_layers=1, **small),
        detr_encoder_config=Sam3DETREncoderConfig(hidden_size=hidden, num_layers=1, **small),
        detr_decoder_config=Sam3DETRDecoderConfig(hidden_size=hidden, num_layers=1, num_queries=2, **small),
        mask_decoder_config=Sam3MaskDecoderConfig(hidden_size=hidden, num_upsampling_stages=2, num_attention_heads=2),
    )


def sam3_tracker_config() -> Any:
    from transformers.models.sam3_tracker_video.configuration_sam3_tracker_video import (
        Sam3TrackerVideoConfig,
        Sam3TrackerVideoMaskDecoderConfig,
        Sam3TrackerVideoPromptEncoderConfig,
    )

    hidden = TINY_HIDDEN
    return Sam3TrackerVideoConfig(
        vision_config=sam3_vision_config(),
        prompt_encoder_config=Sam3TrackerVideoPromptEncoderConfig(hidden_size=hidden),
        mask_decoder_config=Sam3TrackerVideoMaskDecoderConfig(
            hidden_size=hidden, mlp_dim=64, num_attention_heads=2, iou_head_hidden_dim=32
        ),
        memory_attention_hidden_size=hidden,
        memory_attention_num_layers=1,
        memory_attention_feed_forward_hidden_size=64,
        memory_encoder_hidden_size=hidden,
        memory_encoder_output_channels=64,
        mask_downsampler_embed_dim=hidden,
        memory_fuser_embed_dim=hidden,
        memory_fuser_intermediate_dim=64,
        memory_fuser_num_layers=1,
    )


def sam3_model(seed: int = 0) -> Any:
    """A randomly initialised ``Sam3VideoModel`` a few MB in size.

    Sizes the library needs: tracker hidden size a multiple of (and larger than) the memory
    channels, which are 64 (the memory attention's key width is fixed at 64). Random weights
    score every query near 0.25, so the thresholds are 0: objects are found and tracked."""
    import torch
    from transformers import Sam3VideoConfig, Sam3VideoModel

    config = Sam3VideoConfig(
        detector_config=sam3_detector_config(),
        tracker_config=sam3_tracker_config(),
        low_res_mask_size=16,
        hotstart_delay=0,
        score_threshold_detection=0.0,
        new_det_thresh=0.0,
        max_num_objects=3,
    )
    config.image_size = TINY_SIZE
    torch.manual_seed(seed)
    return Sam3VideoModel(config).eval()


def clip_tokenizer() -> Any:
    """A CLIP tokenizer over 100 tokens: the specials, then lowercase letters and digits on their
    own and word-final (CLIP's ``</w>``); no merges, so every word is spelled out letter by letter
    and anything else is the unknown token (CLIP's: end of text)."""
    from transformers import CLIPTokenizer

    symbols = string.ascii_lowercase + string.digits
    tokens = [_BOS, _EOS, *symbols, *(c + "</w>" for c in symbols)]
    tokens += [f"<unused{i}>" for i in range(100 - len(tokens))]
    return CLIPTokenizer(
        vocab={t: i for i, t in enumerate(tokens)},
        merges=[],
        unk_token=_EOS,
        bos_token=_BOS,
        eos_token=_EOS,
        pad_token=_EOS,
        model_max_length=32,
    )


def sam3_processor() -> Any:
    """The real ``Sam3VideoProcessor`` at the stand-in's input size (needs torchvision)."""
    from transformers import Sam3VideoProcessor
    from transformers.models.sam2_video.video_processing_sam2_video import Sam2VideoVideoProcessor
    from transformers.models.sam3.image_processing_sam3 import Sam3ImageProcessor

    size = {"height": TINY_SIZE, "width": TINY_SIZE}
    return Sam3VideoProcessor(
        image_processor=Sam3ImageProcessor(size=size),
        video_processor=Sam2VideoVideoProcessor(size=size),
        tokenizer=clip_tokenizer(),
        target_size=TINY_SIZE,
    )


def write_sam3(folder: str | Path, seed: int = 0) -> Path:
    """Model and processor into ``folder`` (``save_pretrained``): a ``segmentation.sam3.model``."""
    folder = Path(folder)
    sam3_model(seed).save_pretrained(folder)
    sam3_processor().save_pretrained(folder)
    return folder


def write_da3(folder: str | Path, seed: int = 0) -> Path:
    """A random ``DepthAnything3Net`` into ``folder``: a ``geometry.model.weights``."""
    import torch

    torch.manual_seed(seed)
    return da3.save_module(da3.build_module(DA3_PRESET).eval(), DA3_PRESET, folder)


def options(folder: str | Path, device: str = "cpu") -> dict:
    """The pipeline options that point the foundation preset at the stand-ins under ``folder``
    (as :func:`write_all` lays them out), on ``device``."""
    folder = Path(folder).resolve()
    return {
        "geometry": {
            "backend": "da3",
            "model": {"weights": str(folder / "da3"), "device": device, "input_size": DA3_INPUT, "precision": "fp32"},
        },
        # Random weights score every query near 0.25 (see sam3_model): thresholds at 0.
        "segmentation": {
            "sam3": {
                "model": str(folder / "sam3"),
                "device": device,
                "dtype": "float32",
                "score_threshold": 0.0,
                "new_object_threshold": 0.0,
                "max_objects": 3,
            }
        },
    }


def write_all(folder: str | Path, seed: int = 0) -> dict:
    """Both stand-ins under ``folder`` (``da3/``, ``sam3/``); returns :func:`options`."""
    folder = Path(folder)
    write_da3(folder / "da3", seed)
    write_sam3(folder / "sam3", seed)
    return options(folder)
