"""MapAnything geometry adapter (``geometry.backend = "mapanything"``): metric output, and it
takes the capture's calibration and poses as inputs when the capture has them.

The frames are put on the model grid here (518 px wide, multiples of 14, like the VGGT crop)
and handed over in the view layout of ``mapanything.utils.image.load_images`` (DINOv2-normalised
``img`` (1, 3, h, w), ``true_shape``, ``data_norm_type``), plus ``intrinsics`` (1, 3, 3) rescaled
to the grid, ``camera_poses`` (1, 4, 4) OpenCV camera-to-world and ``is_metric_scale`` when
given. Doing the resize here (not in MapAnything's ``preprocess_inputs``) keeps the exact pixel
map needed to bring depth back to the original frames.

The network is a callable ``list[view] -> list[prediction]`` on numpy arrays; each prediction
has ``depth_z`` (1, h, w, 1), ``intrinsics`` (1, 3, 3), ``camera_poses`` (1, 4, 4), ``conf``
(1, h, w) and ``mask`` (1, h, w, 1), the keys ``MapAnything.infer`` returns.
:func:`load_network` wraps the released model; tests pass a numpy double.

Checkpoints: ``facebook/map-anything-apache`` (Apache 2.0, the default: usable commercially)
and ``facebook/map-anything`` (CC BY-NC 4.0). Package: ``pip install
git+https://github.com/facebookresearch/map-anything`` (not on PyPI).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from prose.models.base import ModelSpec, Prediction, autocast_dtype, require_outputs, torch_device
from prose.models.geometry_math import (
    intrinsics_to_model,
    intrinsics_to_original,
    plan_input_grid,
    prepare_images,
    resample_to_original,
)

# facebookresearch/map-anything README: "up to 2000 views on 140 GB" with memory-efficient
# inference (always on here), i.e. about 0.07 GB per view; no smaller published points.
MAPANYTHING = ModelSpec(
    backend="mapanything",
    default_weights="facebook/map-anything-apache",
    licence="facebook/map-anything-apache: Apache 2.0 (facebook/map-anything: CC BY-NC 4.0)",
    package="mapanything",
    install="pip install git+https://github.com/facebookresearch/map-anything",
    input_size=518,
    patch=14,
    metric=True,
    accepts_calibration=True,
    accepts_poses=True,
    memory_gb=((1, 0.07), (2000, 140.0)),
    memory_source="facebookresearch/map-anything README (2000 views on 140 GB, memory-efficient inference)",
)

_DINOV2_MEAN = np.array([0.485, 0.456, 0.406], np.float32)[:, None, None]
_DINOV2_STD = np.array([0.229, 0.224, 0.225], np.float32)[:, None, None]

Network = Callable[[list], list]


class MapAnythingAdapter:
    """Frames (+ calibration, poses) in, metric :class:`Prediction` out."""

    spec = MAPANYTHING

    def __init__(self, network: Network, resize_mode: str = "crop", input_size: int | None = None):
        self.network, self.resize_mode = network, resize_mode
        self.input_size = input_size or MAPANYTHING.input_size

    def views(self, images: np.ndarray, grid, intrinsics=None, cam_to_world=None, metric_inputs=True) -> list[dict]:
        """The model's input views for (S, H, W, 3) uint8 frames (see module docstring)."""
        imgs = (prepare_images(images, grid) - _DINOV2_MEAN) / _DINOV2_STD
        K = None if intrinsics is None else intrinsics_to_model(intrinsics, grid).astype(np.float32)
        views = []
        for i, img in enumerate(imgs):
            view = {
                "img": img[None],
                "true_shape": np.array([grid.model_hw], np.int32),
                "idx": i,
                "instance": str(i),
                "data_norm_type": ["dinov2"],
            }
            if K is not None:
                view["intrinsics"] = K[i][None]
            if cam_to_world is not None:
                view["camera_poses"] = np.asarray(cam_to_world[i], np.float32)[None]
                view["is_metric_scale"] = np.array([bool(metric_inputs)])
            views.append(view)
        return views

    def predict(
        self,
        images: np.ndarray,
        intrinsics: np.ndarray | None = None,
        cam_to_world: np.ndarray | None = None,
        metric_inputs: bool = True,
    ) -> Prediction:
        grid = plan_input_grid(images.shape[1:3], self.input_size, MAPANYTHING.patch, self.resize_mode)
        h, w = grid.model_hw
        preds = self.network(self.views(images, grid, intrinsics, cam_to_world, metric_inputs))
        if len(preds) != len(images):
            raise RuntimeError(f"mapanything: {len(preds)} predictions for {len(images)} views")
        shapes = {
            "depth_z": (1, h, w, 1),
            "intrinsics": (1, 3, 3),
            "camera_poses": (1, 4, 4),
            "conf": (1, h, w),
            "mask": (1, h, w, 1),
        }
        for p in preds:
            require_outputs(p, shapes, "mapanything")
        mask = np.stack([np.asarray(p["mask"])[0, ..., 0] for p in preds]).astype(np.float32)
        depth_model = np.stack([np.asarray(p["depth_z"])[0, ..., 0] for p in preds]) * (mask > 0.5)
        depth, inside = resample_to_original(depth_model, grid)
        conf, _ = resample_to_original(np.stack([np.asarray(p["conf"])[0] for p in preds]), grid, edge_ratio=None)
        valid = inside[None] & np.isfinite(depth) & (depth > 0)
        K = intrinsics_to_original(np.stack([np.asarray(p["intrinsics"])[0] for p in preds]), grid)
        c2w = np.stack([np.asarray(p["camera_poses"], np.float64)[0] for p in preds])
        return Prediction(np.where(valid, depth, 0).astype(np.float32), conf, valid, c2w, K)


def load_network(weights, device: str, precision: str, allow_download: bool) -> Network:
    """The released model as a numpy :data:`Network` (imports torch and mapanything)."""
    import torch
    from mapanything.models import MapAnything

    dev = torch_device(device)
    source = str(weights.local) if weights.local is not None else weights.repo
    model = MapAnything.from_pretrained(source, local_files_only=not allow_download).to(dev).eval()
    dtype = autocast_dtype(precision, dev)

    def to_torch(view: dict) -> dict:
        return {
            k: torch.from_numpy(v).to(dev) if isinstance(v, np.ndarray) and k != "true_shape" else v
            for k, v in view.items()
        }

    def network(views: list) -> list:
        preds = model.infer(
            [to_torch(v) for v in views],
            memory_efficient_inference=True,
            use_amp=dtype is not None,
            amp_dtype="bf16" if dtype == torch.bfloat16 else "fp16",
            apply_mask=True,
            mask_edges=True,
            apply_confidence_mask=False,
        )
        keys = ("depth_z", "intrinsics", "camera_poses", "conf", "mask")
        return [{k: p[k].float().cpu().numpy() for k in keys} for p in preds]

    return network
