"""What every geometry model adapter shares: its published facts (:class:`ModelSpec`), its
per-window output (:class:`Prediction`) and the torch device / precision set-up.

torch is imported inside the functions that need it, so this module imports on a CPU-only
install.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from prose.config import ConfigError


@dataclass(frozen=True)
class ModelSpec:
    """Published facts about one geometry model.

    memory_gb: (frames, peak GPU GB) points as published (see memory_source); the window size
    is chosen from them and ``geometry.model.gpu_memory_gb``.
    """

    backend: str
    default_weights: str
    licence: str
    package: str
    install: str
    input_size: int
    patch: int
    metric: bool
    accepts_calibration: bool
    accepts_poses: bool
    memory_gb: tuple[tuple[int, float], ...]
    memory_source: str


@dataclass
class Prediction:
    """Model output for a run of frames, at the capture's ORIGINAL resolution, in the frame
    the model chose (or was given).

    depth:        (F, H, W) float32 z-depth along the optical axis, model units.
    confidence:   (F, H, W) float32 (higher is better; scale is the model's own).
    valid:        (F, H, W) bool, pixels with a usable prediction (inside the model image,
                  positive finite depth, above the confidence threshold).
    cam_to_world: (F, 4, 4) float64, OpenCV axes.
    intrinsics:   (F, 3, 3) float64, original pixels.
    """

    depth: np.ndarray
    confidence: np.ndarray
    valid: np.ndarray
    cam_to_world: np.ndarray
    intrinsics: np.ndarray

    def take(self, frames: slice | np.ndarray) -> Prediction:
        return Prediction(
            self.depth[frames],
            self.confidence[frames],
            self.valid[frames],
            self.cam_to_world[frames],
            self.intrinsics[frames],
        )


def require_outputs(out: dict, shapes: dict[str, tuple], who: str) -> None:
    """Refuse a model output whose keys or shapes are not the documented ones."""
    for key, shape in shapes.items():
        if key not in out:
            raise RuntimeError(f"{who}: model output has no {key!r} (keys: {sorted(out)})")
        got = tuple(np.shape(out[key]))
        if len(got) != len(shape) or any(s is not None and s != g for s, g in zip(shape, got)):
            raise RuntimeError(f"{who}: model output {key!r} has shape {got}, expected {shape}")


def torch_device(device: str):
    """The torch device, refusing 'cuda' without a GPU (message names the setting)."""
    try:
        import torch
    except ImportError:
        raise ConfigError(
            "geometry model backends need torch, which is not installed: pip install 'prose[gpu]'"
        ) from None
    if device == "cuda" and not torch.cuda.is_available():
        raise ConfigError(
            "geometry.model.device = 'cuda' but torch sees no CUDA GPU; run on a GPU worker "
            "or set geometry.model.device = 'cpu' (very slow)"
        )
    return torch.device(device)


def autocast_dtype(precision: str, device) -> object | None:
    """torch dtype for autocast, or None for full fp32. 'auto': bf16 on Ampere and newer
    (compute capability >= 8), fp16 on older GPUs, fp32 on CPU."""
    import torch

    if precision == "fp32" or (precision == "auto" and device.type != "cuda"):
        return None
    if precision == "auto":
        return torch.bfloat16 if torch.cuda.get_device_capability(device)[0] >= 8 else torch.float16
    return {"bf16": torch.bfloat16, "fp16": torch.float16}[precision]
