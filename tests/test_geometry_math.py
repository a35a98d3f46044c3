"""Geometry model math (prose.models.geometry_math, reconstruction) on CPU: pose encoding, the
input grid, depth back to the original pixels, windows and Sim(3) alignment."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from prose.config import ConfigError, GeometryConfig
from prose.models import geometry_math as gm
from prose.models.base import Prediction
from prose.models.reconstruction import moved, stitch, window_size
from prose.models.vggt import VGGT_1B, VGGT_OMEGA, VGGTAdapter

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


@pytest.mark.parametrize(
    "hw, mode, resized, model, offset",
    [
        ((480, 640), "crop", (392, 518), (392, 518), (0, 0)),  # round(388.5 / 14) * 14 = 392
        ((640, 480), "crop", (686, 518), (518, 518), (0, -84)),  # taller than 518: centre crop
        ((640, 480), "pad", (518, 392), (518, 518), (63, 0)),  # long side 518, pad left 63
        ((480, 640), "pad", (392, 518), (518, 518), (0, 63)),
    ],
)
def test_input_grid_plans(hw, mode, resized, model, offset):
    g = gm.plan_input_grid(hw, 518, 14, mode)
    assert g.resized_hw == resized and g.model_hw == model
    assert (g.offset_x, g.offset_y) == offset
    assert g.scale_x == resized[1] / hw[1] and g.scale_y == resized[0] / hw[0]
    assert model[0] % 14 == 0 and model[1] % 14 == 0


def test_omega_grid_uses_its_patch():
    g = gm.plan_input_grid((480, 640), 512, 16, "crop")
    assert g.model_hw == (384, 512)  # round(384 / 16) * 16


@pytest.mark.parametrize(
    "hw, mode", [((480, 640), "crop"), ((640, 480), "crop"), ((640, 480), "pad"), ((300, 500), "pad")]
)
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
    assert (pad[0, :, :, :63] == 1).all() and (pad[0, :, :, 63 + 392 :] == 1).all()  # white pad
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
        t = np.stack(
            [np.where(rays[..., i] > 0, (size[i] - o[i]) / rays[..., i], -o[i] / rays[..., i]) for i in range(3)], -1
        )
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
        return {
            "pose_enc": gm.cameras_to_pose_encoding(rel, K_model[idx], (h, w))[None],
            "depth": d[None, ..., None].astype(np.float32),
            "depth_conf": conf[None].astype(np.float32),
        }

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
    cams = np.stack(
        [
            look_at(
                np.array([0.8 + 0.15 * i, 1.0 + 0.05 * i, 1.6]),
                np.array([2.5 + 2 * np.cos(0.25 * i), 2.0 + 1.5 * np.sin(0.25 * i), 0.7]),
            )
            for i in range(n)
        ]
    )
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
    cams = np.stack(
        [look_at(np.array([0.3 * i, 0, 1.5]), np.array([0.3 * i, 3, 1.0])) for i in range(6)]
    )  # collinear centres
    s, R, t = 0.4, Rotation.from_euler("xyz", [30, -50, 170], degrees=True).as_matrix(), np.array([3.0, 1, -2])
    pred = gm.transform_cameras(cams, s, R, t)
    s_est, R_est, t_est, rep = gm.align_cameras(pred, cams)
    assert abs(s_est - 1 / s) < 1e-9 and np.allclose(R_est, R.T, atol=1e-9)
    assert rep["rotation_residual_deg"] < 1e-4 and rep["centre_rms"] < 1e-9
