"""Geometry model backends (prose.models) on CPU: conversion math, windows, adapters with
numpy model doubles (the real output keys and shapes), start-up refusals."""

from dataclasses import replace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from prose.stages import geometry

from prose import chain
from prose.io.capture import Capture, CaptureError, load_capture
from prose.config import ConfigError, GeometryConfig, build_config
from prose.models import geometry_math as gm
from prose.models.base import Prediction
from prose.models.mapanything import MapAnythingAdapter
from prose.models.reconstruction import moved, stitch, window_size
from prose.models.vggt import VGGT_1B, VGGT_OMEGA, VGGTAdapter
from prose.eval.synth import SynthConfig, render_pair


# --------------------------------------------------------------------------- pose encoding


def test_pose_encoding_hand_checked_cases():
    hw = (392, 518)
    fov_w, fov_h = 2 * np.arctan(259 / 300.0), 2 * np.arctan(196 / 250.0)
    c2w, K = gm.pose_encoding_to_cameras(np.array([[0, 0, 0, 0, 0, 0, 1, fov_h, fov_w]]), hw)
    np.testing.assert_allclose(c2w[0], np.eye(4), atol=1e-12)
    np.testing.assert_allclose(K[0], [[300, 0, 259], [0, 250, 196], [0, 0, 1]], atol=1e-9)
    # World-to-camera R = 90° about z, quaternion scalar-last (x, y, z, w); t = (1, 0, 0).
    q = [0, 0, np.sin(np.pi / 4), np.cos(np.pi / 4)]
    c2w, _ = gm.pose_encoding_to_cameras(np.array([[1, 0, 0, *q, fov_h, fov_w]]), hw)
    np.testing.assert_allclose(c2w[0, :3, :3], [[0, 1, 0], [-1, 0, 0], [0, 0, 1]], atol=1e-12)  # R^T
    np.testing.assert_allclose(c2w[0, :3, 3], [0, 1, 0], atol=1e-12)  # centre -R^T t
    # A non-unit quaternion is the same rotation.
    c2w2, _ = gm.pose_encoding_to_cameras(np.array([[1, 0, 0, *(3 * np.array(q)), fov_h, fov_w]]), hw)
    np.testing.assert_allclose(c2w2, c2w, atol=1e-12)


def test_pose_encoding_round_trip():
    rng = np.random.default_rng(0)
    c2w = np.tile(np.eye(4), (20, 1, 1))
    c2w[:, :3, :3] = Rotation.random(20, random_state=1).as_matrix()
    c2w[:, :3, 3] = rng.normal(size=(20, 3))
    K = np.zeros((20, 3, 3))
    K[:, 0, 0], K[:, 1, 1], K[:, 2, 2] = rng.uniform(200, 600, 20), rng.uniform(200, 600, 20), 1
    K[:, 0, 2], K[:, 1, 2] = 259, 196
    enc = gm.cameras_to_pose_encoding(c2w, K, (392, 518))
    assert (enc[:, 6] >= 0).all()
    c2w_back, K_back = gm.pose_encoding_to_cameras(enc, (392, 518))
    np.testing.assert_allclose(c2w_back, c2w, atol=1e-9)
    np.testing.assert_allclose(K_back, K, atol=1e-9)


# --------------------------------------------------------------------------- input grid


@pytest.mark.parametrize("hw, mode, resized, model, offset", [
    ((480, 640), "crop", (392, 518), (392, 518), (0, 0)),      # round(388.5 / 14) * 14 = 392
    ((640, 480), "crop", (686, 518), (518, 518), (0, -84)),    # taller than 518: centre crop
    ((640, 480), "pad", (518, 392), (518, 518), (63, 0)),      # long side 518, pad left 63
    ((480, 640), "pad", (392, 518), (518, 518), (0, 63)),
])
def test_input_grid_plans(hw, mode, resized, model, offset):
    g = gm.plan_input_grid(hw, 518, 14, mode)
    assert g.resized_hw == resized and g.model_hw == model
    assert (g.offset_x, g.offset_y) == offset
    assert g.scale_x == resized[1] / hw[1] and g.scale_y == resized[0] / hw[0]
    assert model[0] % 14 == 0 and model[1] % 14 == 0


def test_omega_grid_uses_its_patch():
    g = gm.plan_input_grid((480, 640), 512, 16, "crop")
    assert g.model_hw == (384, 512)  # round(384 / 16) * 16


@pytest.mark.parametrize("hw, mode", [((480, 640), "crop"), ((640, 480), "crop"), ((640, 480), "pad"), ((300, 500), "pad")])
def test_rescaled_intrinsics_keep_every_ray(hw, mode):
    g = gm.plan_input_grid(hw, 518, 14, mode)
    h, w = g.model_hw
    K_model = np.array([[[410.0, 0, w / 2 + 3.0], [0, 395.0, h / 2 - 2.0], [0, 0, 1]]])
    K_orig = gm.intrinsics_to_original(K_model, g)
    rng = np.random.default_rng(1)
    p = np.c_[rng.uniform(0, hw[1], 50), rng.uniform(0, hw[0], 50), np.ones(50)]  # original continuous points
    q = np.c_[g.scale_x * p[:, 0] + g.offset_x, g.scale_y * p[:, 1] + g.offset_y, np.ones(50)]
    ray_orig = p @ np.linalg.inv(K_orig[0]).T
    ray_model = q @ np.linalg.inv(K_model[0]).T
    np.testing.assert_allclose(ray_orig, ray_model, atol=1e-12)
    np.testing.assert_allclose(gm.intrinsics_to_model(K_orig, g), K_model, atol=1e-9)


def test_prepare_images_crops_and_pads_as_planned():
    img = np.zeros((1, 640, 480, 3), np.uint8)
    img[0, :, :, 0] = (np.arange(640) // 3)[:, None]  # red = row / 3
    pad = gm.prepare_images(img, gm.plan_input_grid((640, 480), 518, 14, "pad"))
    assert pad.shape == (1, 3, 518, 518)
    assert (pad[0, :, :, :63] == 1).all() and (pad[0, :, :, 63 + 392:] == 1).all()  # white pad
    crop_grid = gm.plan_input_grid((640, 480), 518, 14, "crop")
    crop = gm.prepare_images(img, crop_grid)
    assert crop.shape == (1, 3, 518, 518)
    # Model row i shows original row (i + 0.5 - offset_y) / scale_y - 0.5.
    i = 259
    v = (i + 0.5 - crop_grid.offset_y) / crop_grid.scale_y - 0.5
    assert abs(crop[0, 0, i, 100] * 255 - v / 3) < 1.5


# --------------------------------------------------------------------------- depth back to original pixels


H, W = 96, 128
K0 = np.array([[100.0, 0, W / 2], [0, 100.0, H / 2], [0, 0, 1]])  # principal point at the centre


def look_at(eye, target, up=(0, 0, 1.0)):
    z = np.asarray(target, float) - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, np.cross(z, x), z], 1)
    T[:3, 3] = eye
    return T


def room_depth(c2w, K, hw, size=(5.0, 4.0, 3.0)):
    """z-depth of the inside of the box [0, size] seen from c2w through every pixel centre."""
    h, w = hw
    u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1) @ c2w[:3, :3].T
    o = c2w[:3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.stack([np.where(rays[..., i] > 0, (size[i] - o[i]) / rays[..., i], -o[i] / rays[..., i]) for i in range(3)], -1)
    return np.min(np.where(t > 0, t, np.inf), -1)  # camera z of rays_cam is 1, so lambda is depth


def vggt_double(depths, K, c2w, images, grid, scales):
    """Numpy stand-in for VGGT: the true depth and cameras of the frames it is shown, in the
    frame of the first of them, times a per-call scale; output keys and shapes as VGGT's."""
    prepared = gm.prepare_images(images, grid)
    h, w = grid.model_hw
    K_model = gm.intrinsics_to_model(K, grid)
    # Nearest original pixel of each model pixel centre.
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
        conf = np.where(d > 0, 5.0, 1.0)
        return {"pose_enc": gm.cameras_to_pose_encoding(rel, K_model[idx], (h, w))[None],
                "depth": d[None, ..., None].astype(np.float32), "depth_conf": conf[None].astype(np.float32)}

    network.calls = calls
    return network


@pytest.mark.parametrize("hw, mode", [((H, W), "crop"), ((W, H), "crop"), ((W, H), "pad"), ((H, W), "pad")])
def test_unprojection_matches_the_rendered_scene(hw, mode):
    """Landscape and portrait frames, crop and pad: the model-grid depth comes back onto the
    original pixels and unprojects onto the rendered room."""
    h0, w0 = hw
    K = np.array([[100.0, 0, w0 / 2], [0, 100.0, h0 / 2], [0, 0, 1]])
    cams = np.stack([look_at(np.array([1.0 + 0.3 * i, 1.5, 1.5]), np.array([3.0, 3.5, 0.8])) for i in range(3)])
    depths = np.stack([room_depth(c, K, hw) for c in cams])
    images = np.random.default_rng(0).integers(0, 255, (3, h0, w0, 3), np.uint8)
    grid = gm.plan_input_grid(hw, 518, 14, mode)
    net = vggt_double(depths, np.tile(K, (3, 1, 1)), cams, images, grid, scales=[1.0])
    pred = VGGTAdapter(net, VGGT_1B, resize_mode=mode).predict(images)
    np.testing.assert_allclose(pred.intrinsics, np.tile(K, (3, 1, 1)), atol=1e-6)
    err = []
    for f in range(3):
        pix = np.flatnonzero(pred.valid[f].reshape(-1))
        est = gm.unproject(pred.depth[f], pred.intrinsics[f], pred.cam_to_world[f], pix, w0)
        true = gm.unproject(depths[f], K, np.linalg.inv(cams[0]) @ cams[f], pix, w0)
        err.append(np.linalg.norm(est - true, axis=1) / depths[f].reshape(-1)[pix])
    err = np.concatenate(err)
    # Only a portrait crop loses pixels: the rows above and below the model's square.
    kept_rows = round(518 / grid.scale_y)
    expected = kept_rows / h0 if grid.offset_y < 0 else 1.0
    assert abs(pred.valid.mean() - expected) < 0.03
    if grid.offset_y < 0:
        assert not pred.valid[:, 0].any() and not pred.valid[:, -1].any() and pred.valid[:, h0 // 2].all()
    # Upsampling 518 -> 128 px from a nearest-sampled model map: points within 1 % of their
    # depth except at the room's corners (edge guard takes the nearest sample there).
    assert np.median(err) < 2e-3 and np.percentile(err, 98) < 0.01


def test_resampling_keeps_edges_and_marks_cropped_pixels():
    grid = gm.plan_input_grid((200, 100), 56, 14, "crop")  # portrait: crop the height
    h, w = grid.model_hw
    maps = np.where(np.arange(w)[None, None, :] < w // 2, 1.0, 3.0) * np.ones((1, h, w))
    out, inside = gm.resample_to_original(maps, grid)
    vals = out[0][inside]
    assert (np.isclose(vals, 1.0, atol=1e-5) | np.isclose(vals, 3.0, atol=1e-5)).all()  # nothing invented at the step
    assert not inside.all() and inside[100].all() and not inside[0].any()


# --------------------------------------------------------------------------- windows and Sim(3)


def test_plan_windows_edges():
    assert gm.plan_windows(5, 8, 3) == [(0, 5)]
    assert gm.plan_windows(20, 8, 3) == [(0, 8), (5, 13), (10, 18), (12, 20)]
    spans = gm.plan_windows(101, 30, 8)
    assert spans[0][0] == 0 and spans[-1][1] == 101
    assert all(b[0] <= a[1] - 8 for a, b in zip(spans, spans[1:]))
    with pytest.raises(ValueError, match="overlap < window"):
        gm.plan_windows(20, 8, 8)


def test_frames_for_memory_uses_the_published_points():
    assert gm.frames_for_memory(21.15, VGGT_1B.memory_gb) == 100
    assert gm.frames_for_memory(16.0, VGGT_1B.memory_gb) == 73  # 50 + (16 - 11.41) / (21.15 - 11.41) * 50
    assert gm.frames_for_memory(43.15, VGGT_OMEGA.memory_gb) == 500
    with pytest.raises(ValueError, match="below"):
        gm.frames_for_memory(1.0, VGGT_1B.memory_gb)
    with pytest.raises(ConfigError, match="window_overlap"):
        window_size(VGGT_1B, GeometryConfig().model.model_copy(update={"window_frames": 8, "window_overlap": 8}))


def test_umeyama_recovers_similarity_with_outliers():
    rng = np.random.default_rng(3)
    src = rng.normal(size=(500, 3))
    R = Rotation.random(random_state=4).as_matrix()
    dst = 2.7 * src @ R.T + [1, -2, 0.5]
    dst[:40] += rng.normal(0, 2, (40, 3))  # wrong pairs
    s, R_est, t, inl = gm.robust_umeyama(src, dst)
    assert abs(s - 2.7) < 1e-6 and np.allclose(R_est, R, atol=1e-6) and np.allclose(t, [1, -2, 0.5], atol=1e-6)
    assert not inl[:40].any()


def walk_prediction(n=20):
    cams = np.stack([look_at(np.array([0.8 + 0.15 * i, 1.0 + 0.05 * i, 1.6]),
                             np.array([2.5 + 2 * np.cos(0.25 * i), 2.0 + 1.5 * np.sin(0.25 * i), 0.7])) for i in range(n)])
    depths = np.stack([room_depth(c, K0, (H, W)) for c in cams]).astype(np.float32)
    valid = np.isfinite(depths) & (depths > 0)
    return Prediction(depths, np.ones_like(depths), valid, cams, np.tile(K0, (n, 1, 1)))


def random_sim3(rng):
    return rng.uniform(0.5, 2.0), Rotation.random(random_state=rng.integers(1 << 30)).as_matrix(), rng.normal(0, 2, 3)


def test_chunks_are_aligned_including_scale():
    truth = walk_prediction(20)
    spans = gm.plan_windows(20, 8, 3)
    rng = np.random.default_rng(7)
    sims = [random_sim3(rng) for _ in spans]
    windows = [moved(truth.take(slice(a, b)), *sim) for (a, b), sim in zip(spans, sims)]
    merged, reports = stitch(windows, spans)
    s0, R0, t0 = sims[0]  # the result is in the first window's frame
    expect = moved(truth, s0, R0, t0)
    np.testing.assert_allclose(merged.cam_to_world, expect.cam_to_world, atol=1e-6)
    np.testing.assert_allclose(merged.depth, expect.depth, rtol=1e-5)
    for (s, _, _), rep in zip(sims[1:], reports[1:]):
        assert rep["aligned_on"] == "overlap_points" and rep["n_pairs"] > 1000
        assert abs(rep["scale"] - s0 / s) < 1e-6 * s0 / s


def test_chunks_aligned_to_given_poses():
    truth = walk_prediction(20)
    spans = gm.plan_windows(20, 8, 3)
    rng = np.random.default_rng(8)
    windows = [moved(truth.take(slice(a, b)), *random_sim3(rng)) for a, b in spans]
    merged, reports = stitch(windows, spans, given_c2w=truth.cam_to_world)
    np.testing.assert_allclose(merged.cam_to_world, truth.cam_to_world, atol=1e-6)
    np.testing.assert_allclose(merged.depth, truth.depth, rtol=1e-5)
    assert all(r["aligned_on"] == "capture_poses" and r["centre_rms"] < 1e-6 for r in reports)


def test_align_cameras_straight_walk_recovers_roll():
    cams = np.stack([look_at(np.array([0.3 * i, 0, 1.5]), np.array([0.3 * i, 3, 1.0])) for i in range(6)])  # collinear centres
    s, R, t = 0.4, Rotation.from_euler("xyz", [30, -50, 170], degrees=True).as_matrix(), np.array([3.0, 1, -2])
    pred = gm.transform_cameras(cams, s, R, t)
    s_est, R_est, t_est, rep = gm.align_cameras(pred, cams)
    assert abs(s_est - 1 / s) < 1e-9 and np.allclose(R_est, R.T, atol=1e-9)
    assert rep["rotation_residual_deg"] < 1e-4 and rep["centre_rms"] < 1e-9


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
    both = (geo.pixel_to_point >= 0) & (truth.pixel_to_point >= 0)
    assert both.mean() > 0.85
    est, ref = geo.points[geo.pixel_to_point[both]], truth.points[truth.pixel_to_point[both]]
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
    both = (geo.pixel_to_point >= 0) & (truth.pixel_to_point >= 0)
    err = np.linalg.norm(geo.points[geo.pixel_to_point[both]] - truth.points[truth.pixel_to_point[both]], axis=1)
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
        return [{"depth_z": cap.depths[i][rows][:, cols][None, ..., None], "intrinsics": K_model[i][None],
                 "camera_poses": cap.cam_to_world[i][None], "conf": np.full((1, h, w), 3.0, np.float32),
                 "mask": np.ones((1, h, w, 1), np.float32)} for i in idx]

    return network


def test_mapanything_double_gets_calibration_and_poses(synth_pair):
    full = load_capture(synth_pair / "reference", name="reference")
    truth = geometry.run(GeometryConfig(), full)
    grid = gm.plan_input_grid(full.image_size, 518, 14, "crop")
    received = []
    geo = geometry.run(model_conf("mapanything"), strip(full, keep_poses=True), network=mapanything_double(full, grid, received))
    assert geo.metric is True and geo.info["capture_poses_input"] and geo.info["capture_intrinsics_input"]
    np.testing.assert_allclose(received[0]["intrinsics"][0], gm.intrinsics_to_model(full.intrinsics[:1], grid)[0], rtol=1e-6)
    np.testing.assert_allclose(received[0]["camera_poses"][0], full.cam_to_world[0], atol=1e-6)
    assert received[0]["img"].shape == (1, 3, *grid.model_hw) and received[0]["is_metric_scale"].tolist() == [True]
    both = (geo.pixel_to_point >= 0) & (truth.pixel_to_point >= 0)
    err = np.linalg.norm(geo.points[geo.pixel_to_point[both]] - truth.points[truth.pixel_to_point[both]], axis=1)
    assert both.mean() > 0.85 and np.median(err) < 0.01


def test_model_output_with_wrong_shape_is_refused():
    images = np.zeros((2, H, W, 3), np.uint8)
    bad = lambda batch: {"pose_enc": np.zeros((1, 2, 9)), "depth": np.ones((1, 2, 10, 10, 1)), "depth_conf": np.ones((1, 2, 10, 10))}  # noqa: E731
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
    with pytest.raises(ConfigError, match=r"geometry.model.weights = 'facebook/map-anything-apache': not in the local hub cache"):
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
        chain.register_pair(conf, tmp_path, tmp_path)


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
            return {"pose_enc": torch.zeros(1, s, 9), "depth": x[None, :, :1].permute(0, 1, 3, 4, 2),
                    "depth_conf": torch.ones(1, s, h, w, dtype=torch.bfloat16)}

    model = Double()
    out = torch_network(model, torch.device("cpu"), torch.bfloat16)(np.full((2, 3, 4, 5), 0.5, np.float32))
    assert model.dtype_seen == torch.bfloat16
    assert out["depth"].shape == (1, 2, 4, 5, 1) and out["depth"].dtype == np.float32 and out["depth_conf"].dtype == np.float32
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
    assert check_weights("facebook/VGGT-Omega/vggt_omega_1b_512.pt", allow_download=False).filename == "vggt_omega_1b_512.pt"
    assert check_weights("facebook/not-cached", allow_download=True).repo == "facebook/not-cached"
