"""Geometry model backends through geometry.run on CPU: the adapters with numpy model doubles (the
real output keys and shapes; tests/test_geometry_math.py has the doubles and the conversion math),
and the start-up refusals."""

from dataclasses import replace

import numpy as np
import pytest

from prose import runner
from prose.config import ConfigError, GeometryConfig, build_config
from prose.eval.synth import SynthConfig, render_pair
from prose.io.capture import Capture, CaptureError, load_capture
from prose.models import geometry_math as gm
from prose.models.mapanything import MapAnythingAdapter
from prose.models.vggt import VGGT_1B, VGGTAdapter
from prose.stages import geometry
from tests.helpers import grid_points
from tests.test_geometry_math import H, W, vggt_double

# --------------------------------------------------------------------------- through geometry.run


@pytest.fixture(scope="module")
def synth_pair(tmp_path_factory):
    out = tmp_path_factory.mktemp("synth")
    conf = SynthConfig(width=128, height=96, n_frames=12, depth_noise=0.0, depth_dropout=0.0, edge_dropout=False)
    render_pair(out, 5, conf)
    return out


def strip(cap: Capture, keep_poses: bool) -> Capture:
    """The capture without depth (and without intrinsics / poses / gravity unless kept)."""
    if keep_poses:
        return replace(cap, depths=None)
    return Capture(cap.name, cap.path, "images", cap.images, cap.frame_names, metric=False)


def model_conf(backend="vggt", **model):
    return GeometryConfig(backend=backend, model={"window_frames": 6, "window_overlap": 3, "device": "cpu", **model})


@pytest.mark.parametrize("role", ["source", "reference"])
def test_vggt_double_through_geometry_run_rgb_only(synth_pair, role):
    """RGB-only capture: windows, stitching, scale prior, estimated gravity (< 3°) and the
    2D-3D index on the capture's own pixels. The model's frame is its first camera, so gravity
    is arbitrary in it (the source world is rotated arbitrarily too)."""
    full = load_capture(synth_pair / role, name=role)
    truth = geometry.run(GeometryConfig(), full)
    grid = gm.plan_input_grid(full.image_size, 518, 14, "crop")
    net = vggt_double(full.depths, full.intrinsics, full.cam_to_world, full.images, grid, scales=[0.37, 1.9, 0.8])
    geo = geometry.run(model_conf(), strip(full, keep_poses=False), network=net)
    assert net.calls == [list(range(0, 6)), list(range(3, 9)), list(range(6, 12))]
    assert geo.backend == "vggt" and geo.metric is False and geo.image_size == full.image_size
    assert [w["aligned_on"] for w in geo.info["windows"]] == ["first_window", "overlap_points", "overlap_points"]
    # Same pixels in both geometries: a similarity maps the model's points onto the truth.
    both = (geo.pixel_down >= 0) & (truth.pixel_down >= 0)
    assert both.mean() > 0.85
    est, ref = grid_points(geo)[both], grid_points(truth)[both]
    s, R, t = gm.umeyama(est.astype(float), ref.astype(float))
    res = np.linalg.norm(est @ (s * R).T + t - ref, axis=1)
    assert np.median(res) < 0.01 and np.percentile(res, 95) < 0.05
    # Scale prior: the median camera height above the floor is 1.5 model units after it.
    assert abs(1 / s - 1.5 / (np.median(full.cam_to_world[:, :3, 3] @ truth.up) - truth.floor_height)) < 0.05 / s
    up_true = R.T @ (-full.gravity)
    assert geo.up_source == "estimated"
    assert np.degrees(np.arccos(np.clip(geo.up @ up_true, -1, 1))) < 3.0


def test_vggt_double_aligned_to_capture_poses(synth_pair):
    full = load_capture(synth_pair / "reference", name="reference")
    truth = geometry.run(GeometryConfig(), full)
    grid = gm.plan_input_grid(full.image_size, 518, 14, "crop")
    net = vggt_double(full.depths, full.intrinsics, full.cam_to_world, full.images, grid, scales=[0.5, 2.0])
    geo = geometry.run(model_conf(), strip(full, keep_poses=True), network=net)
    assert geo.metric is True and geo.up_source == "bundle" and geo.info["capture_poses_used"]
    assert all(w["aligned_on"] == "capture_poses" and w["centre_rms"] < 1e-6 for w in geo.info["windows"])
    both = (geo.pixel_down >= 0) & (truth.pixel_down >= 0)
    err = np.linalg.norm(grid_points(geo)[both] - grid_points(truth)[both], axis=1)
    assert np.median(err) < 0.01


def mapanything_double(cap: Capture, grid, received: list):
    """Numpy stand-in for MapAnything.infer: metric truth on the model grid, keys and shapes
    as its predictions; records the views it received."""
    h, w = grid.model_hw
    cols = np.clip(((np.arange(w) + 0.5 - grid.offset_x) / grid.scale_x).astype(int), 0, cap.image_size[1] - 1)
    rows = np.clip(((np.arange(h) + 0.5 - grid.offset_y) / grid.scale_y).astype(int), 0, cap.image_size[0] - 1)
    K_model = gm.intrinsics_to_model(cap.intrinsics, grid)
    prepared = MapAnythingAdapter(None).views(cap.images, grid)

    def network(views):
        received.extend(views)
        idx = [int(np.argmin([np.abs(p["img"] - v["img"]).sum() for p in prepared])) for v in views]
        return [
            {
                "depth_z": cap.depths[i][rows][:, cols][None, ..., None],
                "intrinsics": K_model[i][None],
                "camera_poses": cap.cam_to_world[i][None],
                "conf": np.full((1, h, w), 3.0, np.float32),
                "mask": np.ones((1, h, w, 1), np.float32),
            }
            for i in idx
        ]

    return network


def test_mapanything_double_gets_calibration_and_poses(synth_pair):
    full = load_capture(synth_pair / "reference", name="reference")
    truth = geometry.run(GeometryConfig(), full)
    grid = gm.plan_input_grid(full.image_size, 518, 14, "crop")
    received = []
    geo = geometry.run(
        model_conf("mapanything"), strip(full, keep_poses=True), network=mapanything_double(full, grid, received)
    )
    assert geo.metric is True and geo.info["capture_poses_input"] and geo.info["capture_intrinsics_input"]
    np.testing.assert_allclose(
        received[0]["intrinsics"][0], gm.intrinsics_to_model(full.intrinsics[:1], grid)[0], rtol=1e-6
    )
    np.testing.assert_allclose(received[0]["camera_poses"][0], full.cam_to_world[0], atol=1e-6)
    assert received[0]["img"].shape == (1, 3, *grid.model_hw) and received[0]["is_metric_scale"].tolist() == [True]
    both = (geo.pixel_down >= 0) & (truth.pixel_down >= 0)
    err = np.linalg.norm(grid_points(geo)[both] - grid_points(truth)[both], axis=1)
    assert both.mean() > 0.85 and np.median(err) < 0.01


def test_model_output_with_wrong_shape_is_refused():
    images = np.zeros((2, H, W, 3), np.uint8)

    def bad(batch):
        return {
            "pose_enc": np.zeros((1, 2, 9)),
            "depth": np.ones((1, 2, 10, 10, 1)),
            "depth_conf": np.ones((1, 2, 10, 10)),
        }

    with pytest.raises(RuntimeError, match="'depth' has shape"):
        VGGTAdapter(bad, VGGT_1B).predict(images)


# --------------------------------------------------------------------------- start-up refusals


def test_missing_local_weights_refused_at_start():
    conf = GeometryConfig(backend="vggt", model={"weights": "/nonexistent/vggt.pt"})
    with pytest.raises(ConfigError, match=r"geometry.model.weights = '/nonexistent/vggt.pt': no such file"):
        geometry.check("video", False, conf)


def test_hub_weights_must_be_cached(tmp_path, monkeypatch):
    constants = pytest.importorskip("huggingface_hub.constants")
    monkeypatch.setattr(constants, "HF_HUB_CACHE", str(tmp_path))
    conf = GeometryConfig(backend="mapanything", model={"device": "cpu"})
    with pytest.raises(
        ConfigError, match=r"geometry.model.weights = 'facebook/map-anything-apache': not in the local hub cache"
    ):
        geometry.check("images", False, conf)
    snap = tmp_path / "models--facebook--map-anything-apache" / "snapshots" / "abc"
    snap.mkdir(parents=True)
    (snap / "model.safetensors").write_bytes(b"x")
    pytest.importorskip("torch")
    with pytest.raises(ConfigError, match="needs the 'mapanything' package"):  # weights pass, the package is next
        geometry.check("images", False, conf)


def test_cuda_without_gpu_refused_at_start(tmp_path):
    torch = pytest.importorskip("torch")
    if torch.cuda.is_available():
        pytest.skip("this machine has a GPU")
    (tmp_path / "vggt.pt").write_bytes(b"x")
    conf = GeometryConfig(backend="vggt", model={"weights": str(tmp_path / "vggt.pt")})
    with pytest.raises(ConfigError, match=r"geometry.model.device = 'cuda' but torch sees no CUDA GPU"):
        geometry.check("video", False, conf)


def test_rgb_only_upload_fails_before_any_stage(tmp_path, monkeypatch):
    from PIL import Image

    for i in range(3):
        Image.fromarray(np.zeros((8, 8, 3), np.uint8)).save(tmp_path / f"{i}.png")
    monkeypatch.setattr(geometry, "run", lambda *a, **k: pytest.fail("a stage ran"))
    conf = build_config({"geometry": {"backend": "vggt", "model": {"weights": "/nonexistent/vggt.pt"}}})
    with pytest.raises(ConfigError, match="geometry.model.weights"):
        runner.register_pair(conf, tmp_path, tmp_path)


def test_rgbd_capture_skips_the_model_without_weights(synth_pair):
    conf = GeometryConfig(backend="vggt", model={"weights": "/nonexistent/vggt.pt"})
    geometry.check("bundle", True, conf)  # no weights needed: the capture has depth
    geo = geometry.run(conf, load_capture(synth_pair / "reference"))
    assert geo.backend == "rgbd"


def test_torch_wrapper_runs_a_module_under_autocast():
    torch = pytest.importorskip("torch")
    from prose.models.vggt import torch_network

    class Double(torch.nn.Module):
        def forward(self, x):
            s, _, h, w = x.shape
            y = torch.nn.functional.linear(x.mean(dim=(2, 3)), torch.ones(3, 3))  # autocast-eligible op
            self.dtype_seen = y.dtype
            return {
                "pose_enc": torch.zeros(1, s, 9),
                "depth": x[None, :, :1].permute(0, 1, 3, 4, 2),
                "depth_conf": torch.ones(1, s, h, w, dtype=torch.bfloat16),
            }

    model = Double()
    out = torch_network(model, torch.device("cpu"), torch.bfloat16)(np.full((2, 3, 4, 5), 0.5, np.float32))
    assert model.dtype_seen == torch.bfloat16
    assert (
        out["depth"].shape == (1, 2, 4, 5, 1)
        and out["depth"].dtype == np.float32
        and out["depth_conf"].dtype == np.float32
    )
    torch_network(model, torch.device("cpu"), None)(np.zeros((1, 3, 4, 5), np.float32))
    assert model.dtype_seen == torch.float32


def test_window_and_input_size_settings_refused_at_start():
    with pytest.raises(ConfigError, match="geometry.model.input_size = 500 must be a multiple of vggt's patch size 14"):
        geometry.check("video", False, GeometryConfig(backend="vggt", model={"input_size": 500}))
    with pytest.raises(ConfigError, match=r"geometry.model.gpu_memory_gb = 1.0: .*below"):
        geometry.check("video", False, GeometryConfig(backend="vggt", model={"gpu_memory_gb": 1.0}))


def test_bundle_gravity_needs_the_capture_frame(synth_pair):
    full = load_capture(synth_pair / "reference", name="reference")
    grid = gm.plan_input_grid(full.image_size, 518, 14, "crop")
    net = vggt_double(full.depths, full.intrinsics, full.cam_to_world, full.images, grid, scales=[1.0])
    conf = model_conf(use_capture_poses=False).model_copy(update={"gravity": "bundle"})
    with pytest.raises(CaptureError, match="geometry.gravity='bundle' needs the prediction in the capture's own frame"):
        geometry.run(conf, strip(full, keep_poses=True), network=net)


def test_weights_setting_forms(tmp_path, monkeypatch):
    from prose.models.weights import check_weights, resolve_weights

    ref = resolve_weights("facebook/VGGT-Omega/vggt_omega_1b_512.pt")
    assert (ref.repo, ref.filename, ref.local) == ("facebook/VGGT-Omega", "vggt_omega_1b_512.pt", None)
    assert resolve_weights("facebook/VGGT-1B").filename is None
    (tmp_path / "ckpt").mkdir()
    assert resolve_weights(str(tmp_path / "ckpt")).local == tmp_path / "ckpt"
    constants = pytest.importorskip("huggingface_hub.constants")
    monkeypatch.setattr(constants, "HF_HUB_CACHE", str(tmp_path))
    snap = tmp_path / "models--facebook--VGGT-Omega" / "snapshots" / "abc"
    snap.mkdir(parents=True)
    (snap / "other.pt").write_bytes(b"x")
    with pytest.raises(ConfigError, match="not in the local hub cache"):  # the repo is cached, the file is not
        check_weights("facebook/VGGT-Omega/vggt_omega_1b_512.pt", allow_download=False)
    (snap / "vggt_omega_1b_512.pt").write_bytes(b"x")
    assert (
        check_weights("facebook/VGGT-Omega/vggt_omega_1b_512.pt", allow_download=False).filename
        == "vggt_omega_1b_512.pt"
    )
    assert check_weights("facebook/not-cached", allow_download=True).repo == "facebook/not-cached"
