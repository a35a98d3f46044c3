"""Geometry stage (rgbd backend): back-projection, the 2D-3D index, downsampling, gravity."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from prose.config import GeometryConfig
from prose.gravity import camera_down, estimate_up
from prose.io.capture import Capture, CaptureError
from prose.stages import geometry
from prose.stages.geometry import backproject
from prose.stages.voxels import VoxelAccumulator, cell_means, voxel_index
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


@pytest.mark.parametrize("stride", [1, 2, 3])
def test_index_round_trip_and_invalid_pixels(stride):
    poses = [
        look_at(np.array([0, -2.0, 1.0]), np.array([0, 0, 0.0])),
        look_at(np.array([1.0, -2, 1]), np.array([0, 0, 0.0])),
    ]
    depths = np.stack([plane_depth(p, np.array([0, 0, 1.0]), 0.0) for p in poses]).astype(np.float32)
    depths[0, :3, :] = 0.0  # dropouts
    depths[1, 5, 7] = np.nan  # non-finite (a sampled pixel at strides 1 and 2: row 5 = 2 * 2 + 1)
    conf = GeometryConfig(pixel_stride=stride)
    geo = geometry.run(conf, capture_of(depths, poses, gravity=np.array([0, 0, -1.0])))
    o = stride // 2
    rows, cols = np.arange(o, H, stride), np.arange(o, W, stride)
    assert geo.grid_size == (len(rows), len(cols)) and geo.pixel_down.shape == (2, len(rows), len(cols))
    with np.errstate(invalid="ignore"):
        usable = np.isfinite(depths) & (depths > conf.min_depth_m) & (depths <= conf.max_depth_m)
    assert 0 < usable.sum() < depths.size  # the far part of the floor lies beyond max_depth_m
    sampled = usable[:, rows][:, :, cols]
    valid = geo.pixel_down >= 0
    np.testing.assert_array_equal(valid, sampled)
    assert geo.n_points == valid.sum() == geo.down_counts.sum()
    assert not valid[0, : (3 - o + stride - 1) // stride].any()
    np.testing.assert_array_equal(geo.pixel_depth, np.where(sampled, depths[:, rows][:, :, cols], 0))
    for f in range(2):
        pts = geo.pixel_points(f)
        assert np.isnan(pts[~valid[f]]).all() and np.abs(pts[valid[f]][:, 2]).max() < 1e-4  # the floor z = 0
        # Downsampled points stay within their voxel's reach of the pixels they summarise.
        gap = np.linalg.norm(pts[valid[f]] - geo.down_points[geo.pixel_down[f][valid[f]]], axis=1)
        assert gap.max() <= geo.down_voxel * np.sqrt(3) + 1e-6
    assert (geo.pixel_to_down()[~valid.reshape(-1)] == -1).all()
    np.testing.assert_allclose(geo.up, [0, 0, 1])
    assert geo.up_source == "bundle"


@pytest.mark.parametrize(("height", "width", "stride"), [(24, 32, 2), (7, 5, 2), (7, 5, 3), (6, 9, 1)])
def test_pixel_grid_maps_and_cells(height, width, stride):
    size = geometry.grid_size((height, width), stride)
    o = stride // 2
    assert size == (len(range(o, height, stride)), len(range(o, width, stride)))
    maps = np.arange(2 * height * width).reshape(2, height, width)
    grid = geometry.to_grid(maps, stride)
    assert grid.shape == (2, *size)
    row, col = np.meshgrid(np.arange(height), np.arange(width), indexing="ij")
    geo = empty_geometry(height, width, stride)
    i, j = geo.cell_of_pixel(row, col)
    # Every image pixel falls in a cell of its block, and each sampled pixel in its own cell.
    assert (i < size[0]).all() and (j < size[1]).all()
    assert (np.abs(i * stride + o - row) < stride).all() and (np.abs(j * stride + o - col) < stride).all()
    np.testing.assert_array_equal(grid, maps[:, o::stride, o::stride])
    back = geo.from_grid(grid)
    assert back.shape == maps.shape
    np.testing.assert_array_equal(back, grid[:, i, j])
    np.testing.assert_array_equal(back[:, o::stride, o::stride], grid)


def empty_geometry(height: int, width: int, stride: int) -> geometry.Geometry:
    """A geometry of two empty frames of the given size and stride (for the grid helpers)."""
    hg, wg = geometry.grid_size((height, width), stride)
    return geometry.Geometry(
        pixel_down=np.full((2, hg, wg), -1, np.int32),
        pixel_depth=np.zeros((2, hg, wg), np.float32),
        down_points=np.zeros((0, 3), np.float32),
        down_colors=np.zeros((0, 3), np.uint8),
        down_counts=np.zeros(0, np.int32),
        intrinsics=np.tile(np.eye(3), (2, 1, 1)),
        cam_to_world=np.tile(np.eye(4), (2, 1, 1)),
        up=np.array([0, 0, 1.0]),
        floor_height=0.0,
        image_size=(height, width),
        n_frames=2,
        down_voxel=0.02,
        pixel_stride=stride,
        n_points=0,
        up_source="bundle",
        metric=True,
        backend="rgbd",
    )


@pytest.mark.parametrize("seed", [0, 1])
def test_voxel_accumulator_is_the_one_shot_downsample(seed):
    """Chunks of any size give the voxels of the whole cloud: same order, counts, means, colours."""
    rng = np.random.default_rng(seed)
    pts = rng.uniform(-0.3, 0.3, (5000, 3)).astype(np.float32)
    cols = rng.integers(0, 256, (5000, 3)).astype(np.uint8)
    idx, cnt = voxel_index(pts, 0.05)  # the one-shot index, and the means from it
    down, dcol = cell_means(pts, idx, cnt), np.clip(np.round(cell_means(cols, idx, cnt)), 0, 255)
    acc = VoxelAccumulator(0.05)
    cuts = np.sort(rng.choice(np.arange(1, 5000), 6, replace=False))
    ids = np.concatenate([acc.add(p, c) for p, c in zip(np.split(pts, cuts), np.split(cols, cuts))])
    table, down2, dcol2, cnt2 = acc.finish()
    np.testing.assert_array_equal(table[ids], idx)
    np.testing.assert_array_equal(cnt2, cnt)
    np.testing.assert_allclose(down2, down, atol=1e-6)
    assert np.abs(dcol2.astype(int) - dcol).max() <= 1  # float sums in another order may round the other way


def test_voxel_means_and_counts():
    pts = np.array([[0.001, 0.001, 0.001], [0.009, 0.009, 0.009], [0.5, 0.5, 0.5]], np.float32)
    cols = np.array([[0, 0, 0], [100, 200, 50], [10, 10, 10]], np.uint8)
    acc = VoxelAccumulator(0.02)
    ids = acc.add(pts, cols)
    table, down, dcol, cnt = acc.finish()
    idx = table[ids]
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
