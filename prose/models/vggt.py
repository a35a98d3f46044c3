"""VGGT-1B and VGGT-Omega geometry adapters (``geometry.backend = "vggt"`` / ``"vggt_omega"``).

The adapter resizes the capture's frames to the model grid, runs the network and brings its
camera, depth and confidence back to the original pixels (``prose.models.geometry_math``). The
network is any callable ``(S, 3, h, w) float32 in [0, 1] -> {"pose_enc": (1, S, 9), "depth":
(1, S, h, w, 1), "depth_conf": (1, S, h, w)}`` of numpy arrays: :func:`load_network` wraps the
released torch model that way (torch and the model package are imported there only); tests
pass a numpy double.

Packages (not on PyPI; the GPU image installs them from git): ``vggt`` from
github.com/facebookresearch/vggt, ``vggt_omega`` from github.com/facebookresearch/vggt-omega.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from prose.models.base import ModelSpec, Prediction, autocast_dtype, require_outputs, torch_device
from prose.models.geometry_math import (
    intrinsics_to_original,
    plan_input_grid,
    pose_encoding_to_cameras,
    prepare_images,
    resample_to_original,
)

# facebookresearch/vggt README, "Runtime and GPU Memory": aggregator only, one H100, Flash
# Attention 3 (the heads add to it, so keep gpu_memory_gb below the card's memory).
VGGT_1B = ModelSpec(
    backend="vggt",
    default_weights="facebook/VGGT-1B",
    licence="VGGT-1B: non-commercial research licence (facebook/VGGT-1B-Commercial is the commercial-use variant)",
    package="vggt",
    install="pip install git+https://github.com/facebookresearch/vggt",
    input_size=518,
    patch=14,
    metric=False,
    accepts_calibration=False,
    accepts_poses=False,
    memory_gb=(
        (1, 1.88),
        (2, 2.07),
        (4, 2.45),
        (8, 3.23),
        (10, 3.63),
        (20, 5.58),
        (50, 11.41),
        (100, 21.15),
        (200, 40.63),
    ),
    memory_source="facebookresearch/vggt README, Runtime and GPU Memory (H100, aggregator only)",
)

# facebookresearch/vggt-omega README, "Runtime and GPU Memory": end-to-end peak including the
# weights, one A100, 624x416 inputs.
VGGT_OMEGA = ModelSpec(
    backend="vggt_omega",
    default_weights="facebook/VGGT-Omega/vggt_omega_1b_512.pt",
    licence="VGGT-Omega: FAIR Noncommercial Research License (gated on the hub)",
    package="vggt_omega",
    install="pip install git+https://github.com/facebookresearch/vggt-omega",
    input_size=512,
    patch=16,
    metric=False,
    accepts_calibration=False,
    accepts_poses=False,
    memory_gb=(
        (1, 6.02),
        (10, 6.67),
        (25, 7.80),
        (50, 9.66),
        (100, 13.37),
        (200, 20.82),
        (300, 28.26),
        (400, 35.71),
        (500, 43.15),
    ),
    memory_source="facebookresearch/vggt-omega README, Runtime and GPU Memory (A100, end to end)",
)

Network = Callable[[np.ndarray], dict]


class VGGTAdapter:
    """Frames in, :class:`Prediction` out (VGGT world frame = first camera, arbitrary scale)."""

    def __init__(self, network: Network, spec: ModelSpec, resize_mode: str = "crop", input_size: int | None = None):
        self.network, self.spec, self.resize_mode = network, spec, resize_mode
        self.input_size = input_size or spec.input_size

    def predict(
        self,
        images: np.ndarray,
        intrinsics: np.ndarray | None = None,
        cam_to_world: np.ndarray | None = None,
        metric_inputs: bool = False,
    ) -> Prediction:
        """images: (S, H, W, 3) uint8. VGGT takes no calibration or poses: they are ignored here
        (the caller aligns the predicted cameras to given poses afterwards)."""
        grid = plan_input_grid(images.shape[1:3], self.input_size, self.spec.patch, self.resize_mode)
        s, (h, w) = len(images), grid.model_hw
        out = self.network(prepare_images(images, grid))
        require_outputs(
            out, {"pose_enc": (1, s, 9), "depth": (1, s, h, w, 1), "depth_conf": (1, s, h, w)}, self.spec.backend
        )
        c2w, K = pose_encoding_to_cameras(np.asarray(out["pose_enc"])[0], grid.model_hw)
        depth, inside = resample_to_original(np.asarray(out["depth"])[0, ..., 0], grid)
        conf, _ = resample_to_original(np.asarray(out["depth_conf"])[0], grid, edge_ratio=None)
        valid = inside[None] & np.isfinite(depth) & (depth > 0)
        return Prediction(
            np.where(valid, depth, 0).astype(np.float32), conf, valid, c2w, intrinsics_to_original(K, grid)
        )


def load_network(spec: ModelSpec, weights, device: str, precision: str, allow_download: bool) -> Network:
    """The released model as a numpy :data:`Network` (imports torch and the model package)."""
    dev = torch_device(device)
    return torch_network(
        _load_module(spec, weights, allow_download).to(dev).eval(), dev, autocast_dtype(precision, dev)
    )


def torch_network(model, device, dtype) -> Network:
    """Wrap a torch module ``model(images (S, 3, h, w)) -> dict of tensors`` as a numpy
    :data:`Network`: no gradients, autocast to ``dtype`` (None: fp32), float32 numpy out."""
    import torch

    def network(batch: np.ndarray) -> dict:
        x = torch.from_numpy(np.ascontiguousarray(batch, np.float32)).to(device)
        with (
            torch.inference_mode(),
            torch.autocast(device.type, dtype=dtype or torch.float32, enabled=dtype is not None),
        ):
            out = model(x)
        return {k: out[k].float().cpu().numpy() for k in ("pose_enc", "depth", "depth_conf")}

    return network


def _load_module(spec: ModelSpec, weights, allow_download: bool):
    import torch

    if spec.backend == "vggt":
        from vggt.models.vggt import VGGT as cls
    else:
        from vggt_omega.models import VGGTOmega as cls
    if weights.local is not None and weights.local.is_dir():
        return cls.from_pretrained(str(weights.local))
    if weights.local is None and weights.filename is None:
        return cls.from_pretrained(weights.repo, local_files_only=not allow_download)
    path = weights.local
    if path is None:
        from huggingface_hub import hf_hub_download

        path = hf_hub_download(weights.repo, weights.filename, local_files_only=not allow_download)
    model = cls()
    model.load_state_dict(torch.load(path, map_location="cpu", weights_only=True))
    return model
