"""Depth Anything 3 geometry adapter (``geometry.backend = "da3"``).

DA3 (``depth-anything-3`` on PyPI, Apache-2.0 code; DA3-Small and DA3-Base weights Apache-2.0)
predicts per-frame depth, a confidence map and every camera (world = the first frame's camera,
arbitrary scale) from a set of RGB frames, like VGGT. The adapter resizes the frames to the model
grid (patch 14, 504 px long side as the DA3 API processes them), normalises them with the ImageNet
statistics the DA3 input processor uses, runs the network with the first frame as the reference
view, and brings the cameras, depth and confidence back to the capture's pixels
(``prose.models.geometry_math``). Given poses are not fed to the network: as for VGGT, the
prediction is aligned to them afterwards (``prose.models.reconstruction``).

The network is any callable ``(S, 3, h, w) float32 (normalised) -> {"extrinsics": (1, S, 3, 4)
world-to-camera, "intrinsics": (1, S, 3, 3) model pixels, "depth": (1, S, h, w), "depth_conf":
(1, S, h, w)}`` of numpy arrays: :func:`load_network` wraps the torch ``DepthAnything3Net`` that
way (torch and the package are imported there only); tests pass a double or a randomly
initialised network.

Weights: a folder as ``DepthAnything3.save_pretrained`` writes it (``config.json`` naming the
model preset, ``model.safetensors`` with the network under ``model.``), or its hub id. Only the
network modules of the package are imported (not its API module, which pulls in export and video
libraries the worker does not need).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from prose.config import ConfigError
from prose.models.base import ModelSpec, Prediction, autocast_dtype, require_outputs, torch_device
from prose.models.geometry_math import intrinsics_to_original, plan_input_grid, prepare_images, resample_to_original
from prose.models.vggt import VGGT_1B, Network
from prose.models.weights import WeightsRef

DA3 = ModelSpec(
    backend="da3",
    default_weights="depth-anything/DA3-BASE",
    licence="DA3-Small / DA3-Base: Apache-2.0 (DA3-Large / DA3-Giant: CC BY-NC 4.0)",
    package="depth_anything_3",
    install="pip install --no-deps depth-anything-3 addict omegaconf einops (the GPU worker image has it)",
    input_size=504,
    patch=14,
    metric=False,
    accepts_calibration=False,
    accepts_poses=False,
    # Not published for DA3. Its backbone attends over every frame's tokens as VGGT's aggregator
    # does, with a smaller network, so VGGT-1B's published peaks are used as an upper bound.
    memory_gb=VGGT_1B.memory_gb,
    memory_source="not published for DA3; VGGT-1B's figures (H100, aggregator only) used as an upper bound",
)

#: The input normalisation of the DA3 input processor (ImageNet statistics).
IMAGENET_MEAN = np.array([0.485, 0.456, 0.406], np.float32).reshape(1, 3, 1, 1)
IMAGENET_STD = np.array([0.229, 0.224, 0.225], np.float32).reshape(1, 3, 1, 1)
#: The network's outputs the adapter reads.
OUTPUTS = ("extrinsics", "intrinsics", "depth", "depth_conf")


def world_to_camera_to_c2w(extrinsics: np.ndarray) -> np.ndarray:
    """(S, 3, 4) world-to-camera -> (S, 4, 4) camera-to-world (OpenCV axes, as DA3 uses)."""
    w2c = np.tile(np.eye(4), (len(extrinsics), 1, 1))
    w2c[:, :3, :] = extrinsics
    return np.linalg.inv(w2c)


class DA3Adapter:
    """Frames in, :class:`Prediction` out (world = the first frame's camera, arbitrary scale)."""

    def __init__(self, network: Network, resize_mode: str = "crop", input_size: int | None = None):
        self.network, self.resize_mode = network, resize_mode
        self.input_size = input_size or DA3.input_size

    def predict(
        self,
        images: np.ndarray,
        intrinsics: np.ndarray | None = None,
        cam_to_world: np.ndarray | None = None,
        metric_inputs: bool = False,
    ) -> Prediction:
        """images: (S, H, W, 3) uint8. Calibration and poses are not passed to the network (the
        caller aligns the predicted cameras to given poses afterwards)."""
        grid = plan_input_grid(images.shape[1:3], self.input_size, DA3.patch, self.resize_mode)
        s, (h, w) = len(images), grid.model_hw
        batch = (prepare_images(images, grid) - IMAGENET_MEAN) / IMAGENET_STD
        out = self.network(batch.astype(np.float32))
        shapes = {
            "extrinsics": (1, s, 3, 4),
            "intrinsics": (1, s, 3, 3),
            "depth": (1, s, h, w),
            "depth_conf": (1, s, h, w),
        }
        require_outputs(out, shapes, DA3.backend)
        c2w = world_to_camera_to_c2w(np.asarray(out["extrinsics"], np.float64)[0])
        K = np.asarray(out["intrinsics"], np.float64)[0]
        depth, inside = resample_to_original(np.asarray(out["depth"])[0], grid)
        conf, _ = resample_to_original(np.asarray(out["depth_conf"])[0], grid, edge_ratio=None)
        valid = inside[None] & np.isfinite(depth) & (depth > 0)
        return Prediction(
            np.where(valid, depth, 0).astype(np.float32), conf, valid, c2w, intrinsics_to_original(K, grid)
        )


def weights_folder(weights: WeightsRef, allow_download: bool) -> Path:
    """The local folder of ``weights`` (a hub id resolved through the local cache)."""
    if weights.local is not None:
        if not weights.local.is_dir():
            raise ConfigError(
                f"geometry.model.weights = {str(weights.local)!r}: DA3 weights are a folder with config.json "
                "and model.safetensors (as DepthAnything3.save_pretrained writes it)"
            )
        return weights.local
    from huggingface_hub import snapshot_download

    return Path(snapshot_download(str(weights.repo), local_files_only=not allow_download))


def build_module(preset: str) -> Any:
    """A randomly initialised ``DepthAnything3Net`` of a DA3 preset (``da3-small``, ``da3-base``...)."""
    from depth_anything_3.cfg import create_object, load_config
    from depth_anything_3.registry import MODEL_REGISTRY

    if preset not in MODEL_REGISTRY:
        raise ConfigError(f"DA3 preset {preset!r} is not one of {', '.join(sorted(MODEL_REGISTRY))}")
    return create_object(load_config(MODEL_REGISTRY[preset]))


def _holder(module: Any) -> Any:
    """``module`` under the attribute ``model``, as the DA3 API class holds its network: the
    checkpoint's key prefix. safetensors' save_model / load_model keep the network's shared
    (tied) tensors once on disk."""
    import torch

    holder = torch.nn.Module()
    holder.model = module
    return holder


def load_module(weights: WeightsRef, allow_download: bool) -> Any:
    """The network of a saved DA3 model (config.json + model.safetensors)."""
    from safetensors.torch import load_model

    folder = weights_folder(weights, allow_download)
    preset = json.loads((folder / "config.json").read_text()).get("model_name")
    module = build_module(str(preset))
    load_model(_holder(module), str(folder / "model.safetensors"))
    return module


def save_module(module: Any, preset: str, folder: str | Path) -> Path:
    """Write ``module`` as DA3's own ``save_pretrained`` lays it out (for random test networks)."""
    from safetensors.torch import save_model

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    save_model(_holder(module), str(folder / "model.safetensors"))
    (folder / "config.json").write_text(json.dumps({"model_name": preset}) + "\n")
    return folder


def torch_network(module: Any, device: Any, dtype: Any) -> Network:
    """Wrap a ``DepthAnything3Net`` as a numpy :data:`Network` (first frame as the reference view)."""
    import torch

    def network(batch: np.ndarray) -> dict:
        x = torch.from_numpy(np.ascontiguousarray(batch, np.float32)).to(device)[None]
        with (
            torch.inference_mode(),
            torch.autocast(device.type, dtype=dtype or torch.float32, enabled=dtype is not None),
        ):
            out = module(x, None, None, [], False, False, "first")
        return {k: out[k].float().cpu().numpy() for k in OUTPUTS}

    return network


def load_network(weights: WeightsRef, device: str, precision: str, allow_download: bool) -> Network:
    """The released (or a saved) DA3 model as a numpy :data:`Network`."""
    dev = torch_device(device)
    return torch_network(load_module(weights, allow_download).to(dev).eval(), dev, autocast_dtype(precision, dev))
