"""The Depth Anything 3 geometry backend (prose.models.da3) on CPU: a numpy double with DA3's output
keys and conventions through geometry.run (RGB-only, and aligned to given poses), and the real
DepthAnything3Net, randomly initialised, saved and loaded the way released weights are."""

import importlib.util
from dataclasses import replace

import numpy as np
import pytest

from prose.config import GeometryConfig
from prose.io.capture import load_capture
from prose.models import da3
from prose.models import geometry_math as gm
from prose.models.da3 import DA3, DA3Adapter
from prose.stages import geometry
from tests.helpers import grid_points
from tests.test_geometry_math import look_at, room_depth
from tests.test_geometry_models import model_conf, strip, synth_pair  # noqa: F401 (pytest fixture)


def da3_double(depths, K, c2w, images, grid, scales):
    """Numpy stand-in for DA3: the true depth and cameras of the frames it is shown, in the frame
    of the first of them, times a per-call scale; world-to-camera extrinsics (S, 3, 4) and model-
    pixel intrinsics, as DepthAnything3Net returns them. It recognises frames by their normalised
    pixels, so it also checks the adapter's input normalisation."""
    prepared = (gm.prepare_images(images, grid) - da3.IMAGENET_MEAN) / da3.IMAGENET_STD
    h, w = grid.model_hw
    K_model = gm.intrinsics_to_model(K, grid)
    cols = np.clip(((np.arange(w) + 0.5 - grid.offset_x) / grid.scale_x).astype(int), 0, images.shape[2] - 1)
    rows = np.clip(((np.arange(h) + 0.5 - grid.offset_y) / grid.scale_y).astype(int), 0, images.shape[1] - 1)
    calls = []

    def network(batch):
        idx = [int(np.argmin(np.abs(prepared - b[None]).reshape(len(prepared), -1).sum(1))) for b in batch]
        s = scales[len(calls) % len(scales)]
        calls.append(idx)
        rel = np.linalg.inv(c2w[idx[0]]) @ c2w[idx]
        rel[:, :3, 3] *= s
        d = depths[idx][:, rows][:, :, cols] * s
        return {
            "extrinsics": np.linalg.inv(rel)[None, :, :3, :].astype(np.float32),
            "intrinsics": K_model[idx][None].astype(np.float32),
            "depth": d[None].astype(np.float32),
            "depth_conf": np.where(d > 0, 3.0, 1.0)[None].astype(np.float32),
        }

    network.calls = calls
    return network


def test_adapter_recovers_the_rendered_room():
    K = np.array([[100.0, 0, 64.0], [0, 100.0, 48.0], [0, 0, 1]])
    cams = np.stack([look_at(np.array([1.0 + 0.3 * i, 1.5, 1.5]), np.array([3.0, 3.5, 0.8])) for i in range(3)])
    depths = np.stack([room_depth(c, K, (96, 128)) for c in cams])
    images = np.random.default_rng(0).integers(0, 255, (3, 96, 128, 3), np.uint8)
    grid = gm.plan_input_grid((96, 128), DA3.input_size, DA3.patch, "crop")
    pred = DA3Adapter(da3_double(depths, np.tile(K, (3, 1, 1)), cams, images, grid, [1.0])).predict(images)
    np.testing.assert_allclose(pred.intrinsics, np.tile(K, (3, 1, 1)), atol=1e-4)
    np.testing.assert_allclose(pred.cam_to_world, np.linalg.inv(cams[0]) @ cams, atol=1e-5)
    pix = np.flatnonzero(pred.valid[2].reshape(-1))
    est = gm.unproject(pred.depth[2], pred.intrinsics[2], pred.cam_to_world[2], pix, 128)
    true = gm.unproject(depths[2], K, np.linalg.inv(cams[0]) @ cams[2], pix, 128)
    assert np.median(np.linalg.norm(est - true, axis=1) / depths[2].reshape(-1)[pix]) < 2e-3


def test_da3_double_through_geometry_run_aligned_to_capture_poses(synth_pair):  # noqa: F811
    """RGB frames with the device's poses: every window is fitted to them, so the geometry is in
    the capture's own (metric) frame and matches the depth-based geometry."""
    full = load_capture(synth_pair / "reference", name="reference")
    truth = geometry.run(GeometryConfig(), full)
    grid = gm.plan_input_grid(full.image_size, DA3.input_size, DA3.patch, "crop")
    net = da3_double(full.depths, full.intrinsics, full.cam_to_world, full.images, grid, scales=[0.5, 2.0])
    geo = geometry.run(model_conf("da3"), strip(full, keep_poses=True), network=net)
    assert geo.backend == "da3" and geo.metric is True and geo.info["frame"] == "capture"
    assert all(w["aligned_on"] == "capture_poses" for w in geo.info["windows"])
    both = (geo.pixel_down >= 0) & (truth.pixel_down >= 0)
    err = np.linalg.norm(grid_points(geo)[both] - grid_points(truth)[both], axis=1)
    assert both.mean() > 0.85 and np.median(err) < 0.01


def test_da3_double_rgb_only_is_in_the_model_frame(synth_pair):  # noqa: F811
    full = load_capture(synth_pair / "source", name="source")
    grid = gm.plan_input_grid(full.image_size, DA3.input_size, DA3.patch, "crop")
    net = da3_double(full.depths, full.intrinsics, full.cam_to_world, full.images, grid, scales=[0.37, 1.9, 0.8])
    geo = geometry.run(model_conf("da3"), strip(full, keep_poses=False), network=net)
    assert net.calls == [list(range(0, 6)), list(range(3, 9)), list(range(6, 12))]
    assert geo.metric is False and geo.info["frame"] == "model" and geo.up_source == "estimated"
    # The first camera defines the model frame (its rotation is the identity there).
    np.testing.assert_allclose(geo.cam_to_world[0, :3, :3], np.eye(3), atol=1e-5)


needs_da3 = pytest.mark.skipif(
    importlib.util.find_spec("depth_anything_3") is None or importlib.util.find_spec("torch") is None,
    reason="depth-anything-3 and torch are not installed (make test installs them)",
)


@needs_da3
def test_random_da3_network_saved_and_loaded_like_released_weights(tmp_path, synth_pair):  # noqa: F811
    """The real DepthAnything3Net (DA3-Small's architecture, randomly initialised) written as
    DepthAnything3.save_pretrained lays out a checkpoint, found by check_backend, loaded by the
    worker's loader and run through geometry.run on CPU: random depth, but a complete geometry
    on the capture's own pixels."""
    import torch

    torch.manual_seed(0)
    module = da3.build_module("da3-small").eval()
    folder = da3.save_module(module, "da3-small", tmp_path / "tiny-da3")
    conf = model_conf("da3", weights=str(folder), input_size=70, precision="fp32")
    full = strip(load_capture(synth_pair / "reference", name="reference"), keep_poses=False)
    capture = replace(full, images=full.images[:6], frame_names=full.frame_names[:6])  # one window
    geo = geometry.run(conf, capture)
    assert geo.backend == "da3" and geo.image_size == capture.image_size and geo.info["weights"] == str(folder)
    assert len(geo.down_points) > 0 and np.isfinite(grid_points(geo)[geo.pixel_down >= 0]).all()
    assert geo.pixel_down.shape == (capture.n_frames, *geo.grid_size)
    # The worker's loader gives back the network that was saved.
    loaded = da3.load_network(da3.WeightsRef(local=folder), "cpu", "fp32", False)
    batch = np.random.default_rng(1).normal(size=(2, 3, 70, 70)).astype(np.float32)
    direct = da3.torch_network(module, torch.device("cpu"), None)(batch)
    again = loaded(batch)
    for key in da3.OUTPUTS:
        np.testing.assert_allclose(again[key], direct[key], rtol=1e-5, atol=1e-5)
