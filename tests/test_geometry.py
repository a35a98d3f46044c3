"""Geometry stage (rgbd backend): back-projection, the 2D-3D index, downsampling, gravity."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from prose.config import GeometryConfig
from prose.gravity import camera_down, estimate_up
from prose.io.capture import Capture, CaptureError
from prose.stages import geometry
from prose.stages.geometry import backproject
from prose.stages.voxels import voxel_downsample
from tests.helpers import box_surface

H, W = 24, 32
K = np.array([[30.0, 0, W / 2], [0, 30.0, H / 2], [0, 0, 1]])


def look_at(eye, target, up=(0, 0, 1.0)) -> np.ndarray:
    """Camera-to-world, OpenCV axes (x right, y down, z forward)."""
    z = np.asarray(target, float) - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, y, z], 1)
    T[:3, 3] = eye
    return T


def plane_depth(c2w: np.ndarray, normal: np.ndarray, offset: float) -> np.ndarray:
    """z-depth of the plane n·x = offset seen through the ray of every pixel centre (u+0.5, v+0.5)."""
    u, v = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    rays_cam = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
    rays = rays_cam @ c2w[:3, :3].T
    lam = (offset - normal @ c2w[:3, 3]) / (rays @ normal)
    return np.where(lam > 0, lam, 0.0)  # ray = o + lam * d with d's z component 1 in camera: depth = lam


def capture_of(depths, poses, gravity=None) -> Capture:
    f = len(depths)
    return Capture(
        name="t",
        path="mem://t",
        kind="bundle",
        images=np.full((f, H, W, 3), 100, np.uint8),
        frame_names=[str(i) for i in range(f)],
        depths=np.asarray(depths, np.float32),
        intrinsics=np.tile(K, (f, 1, 1)),
        cam_to_world=np.asarray(poses),
        gravity=gravity,
    )


def test_backprojection_uses_pixel_centres_and_poses():
    # A strongly tilted plane: a half-pixel error in the ray moves points off it by millimetres.
    c2w = look_at(np.array([0.3, -2.0, 1.2]), np.array([0.0, 0.0, 0.6]))
    normal = np.array([0.6, 0.0, 0.8])
    depth = plane_depth(c2w, normal, 0.5)
    v, u = np.nonzero(depth > 0)
    pts = backproject(depth[v, u], u, v, np.zeros(u.size, int), K[None], c2w[None])
    assert np.abs(pts @ normal - 0.5).max() < 1e-4
    shifted = backproject(depth[v, u], u - 0.5, v - 0.5, np.zeros(u.size, int), K[None], c2w[None])
    assert np.abs(shifted @ normal - 0.5).max() > 1e-3  # the convention matters, and is the one used


def test_index_round_trip_and_invalid_pixels():
    poses = [
        look_at(np.array([0, -2.0, 1.0]), np.array([0, 0, 0.0])),
        look_at(np.array([1.0, -2, 1]), np.array([0, 0, 0.0])),
    ]
    depths = np.stack([plane_depth(p, np.array([0, 0, 1.0]), 0.0) for p in poses]).astype(np.float32)
    depths[0, :3, :] = 0.0  # dropouts
    depths[1, 5, 7] = np.nan  # non-finite
    geo = geometry.run(GeometryConfig(), capture_of(depths, poses, gravity=np.array([0, 0, -1.0])))
    assert geo.pixel_to_point.shape == (2 * H * W,)
    valid = geo.pixel_to_point >= 0
    conf = GeometryConfig()
    with np.errstate(invalid="ignore"):
        usable = np.isfinite(depths) & (depths > conf.min_depth_m) & (depths <= conf.max_depth_m)
    assert 0 < usable.sum() < depths.size  # the far part of the floor lies beyond max_depth_m
    np.testing.assert_array_equal(valid, usable.reshape(-1))
    assert valid.sum() == len(geo.points)
    assert not valid.reshape(2, H, W)[0, :3].any() and not valid.reshape(2, H, W)[1, 5, 7]
    flat = np.flatnonzero(valid)
    idx = geo.pixel_to_point[flat]
    np.testing.assert_array_equal(geo.point_frame[idx], flat // (H * W))
    np.testing.assert_array_equal(geo.point_pixel[idx], flat % (H * W))
    assert np.abs(geo.points[:, 2]).max() < 1e-4  # everything on the floor z = 0
    # Downsampled points stay within their voxel's reach of the points they summarise.
    gap = np.linalg.norm(geo.points - geo.down_points[geo.point_to_down], axis=1)
    assert gap.max() <= geo.down_voxel * np.sqrt(3) + 1e-6
    assert geo.down_counts.sum() == len(geo.points)
    pix_down = geo.pixel_to_down()
    np.testing.assert_array_equal(pix_down[flat], geo.point_to_down[idx])
    assert (pix_down[~valid] == -1).all()
    np.testing.assert_allclose(geo.up, [0, 0, 1])
    assert geo.up_source == "bundle"


def test_voxel_downsample_means_and_counts():
    pts = np.array([[0.001, 0.001, 0.001], [0.009, 0.009, 0.009], [0.5, 0.5, 0.5]], np.float32)
    cols = np.array([[0, 0, 0], [100, 200, 50], [10, 10, 10]], np.uint8)
    idx, down, dcol, cnt = voxel_downsample(pts, cols, 0.02)
    assert idx[0] == idx[1] != idx[2]
    np.testing.assert_allclose(down[idx[0]], [0.005] * 3, atol=1e-6)
    np.testing.assert_array_equal(dcol[idx[0]], [50, 100, 25])
    assert sorted(cnt.tolist()) == [1, 2]


def test_rgb_only_capture_refused_by_rgbd():
    with pytest.raises(CaptureError, match="RGB-only.*'rgbd' needs"):
        geometry.check("video", False, GeometryConfig())


def test_bundle_gravity_required_when_asked():
    poses = [look_at(np.array([0, -2.0, 1.0]), np.zeros(3))] * 2
    depths = np.stack([plane_depth(p, np.array([0, 0, 1.0]), 0.0) for p in poses])
    with pytest.raises(CaptureError, match="no gravity vector"):
        geometry.run(GeometryConfig(gravity="bundle"), capture_of(depths, poses))


def room_points(rng) -> np.ndarray:
    """Floor, two walls, a table top and a few boxes: up is +z."""
    floor = np.c_[rng.uniform(0, 5, 6000), rng.uniform(0, 4, 6000), np.zeros(6000)]
    wall1 = np.c_[rng.uniform(0, 5, 3000), np.zeros(3000), rng.uniform(0, 2.6, 3000)]
    wall2 = np.c_[np.zeros(3000), rng.uniform(0, 4, 3000), rng.uniform(0, 2.6, 3000)]
    table = np.c_[rng.uniform(2, 3.2, 1500), rng.uniform(1.5, 2.3, 1500), np.full(1500, 0.75)]
    boxes = [box_surface((1 + i, 3, 0.3), (0.4, 0.5, 0.6), 0.03) for i in range(3)]
    pts = np.concatenate([floor, wall1, wall2, table, *boxes])
    return pts + rng.normal(0, 0.005, pts.shape)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_gravity_estimate_in_an_arbitrary_frame(seed):
    rng = np.random.default_rng(seed)
    R = Rotation.random(random_state=seed).as_matrix()
    pts = room_points(rng) @ R.T
    # Head-mounted walk: cameras pitched 10-30° down, looking in many directions.
    poses = []
    for yaw in np.linspace(0, 2 * np.pi, 12, endpoint=False):
        pitch = rng.uniform(np.radians(10), np.radians(30))
        fwd = np.array([np.cos(yaw) * np.cos(pitch), np.sin(yaw) * np.cos(pitch), -np.sin(pitch)])
        T = look_at(np.array([2.5, 2.0, 1.6]), np.array([2.5, 2.0, 1.6]) + fwd)
        T[:3, :] = R @ T[:3, :]
        poses.append(T)
    up, source = estimate_up(pts.astype(np.float32), np.array(poses))
    err = np.degrees(np.arccos(np.clip(up @ (R @ [0, 0, 1.0]), -1, 1)))
    assert source == "estimated"
    assert err < 3.0


def test_gravity_estimate_survives_one_sided_pitch():
    """All frames looking the same way pitched 30° down: the camera prior alone is 30° off;
    the support-surface normals pull the estimate back."""
    rng = np.random.default_rng(5)
    pts = room_points(rng)
    fwd = np.array([np.cos(np.radians(30)), 0, -np.sin(np.radians(30))])
    poses = np.array(
        [look_at(np.array([0.5 + 0.1 * i, 2.0, 1.6]), np.array([0.5 + 0.1 * i, 2.0, 1.6]) + fwd) for i in range(8)]
    )
    prior = -camera_down(poses)
    assert np.degrees(np.arccos(prior @ [0, 0, 1])) > 20
    up, _ = estimate_up(pts.astype(np.float32), poses)
    assert np.degrees(np.arccos(np.clip(up @ [0, 0, 1], -1, 1))) < 3.0
