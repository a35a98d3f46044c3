"""Conversion math of the geometry models, in numpy only (no torch), so it is tested on CPU.

Conventions (docs/formats.md): camera-to-world 4x4 with OpenCV camera axes; pixel (u, v) is the
ray through the continuous image point (u + 0.5, v + 0.5). A model sees the capture's frames
resized (and cropped or padded) to its input grid; :class:`InputGrid` records that map so that
depth, confidence and intrinsics come back to the ORIGINAL pixels and the 2D-3D index of the
geometry artifact stays aligned with the capture's RGB frames.

VGGT pose encoding (VGGT-1B and VGGT-Omega, 9 numbers per frame): ``[t (3), q (4), fov_h,
fov_w]`` where ``[R | t]`` is the world-to-camera extrinsic (OpenCV axes), ``q`` the quaternion
of ``R`` in scalar-last order ``(x, y, z, w)``, and the fields of view are in radians over the
model's input image: ``fy = (h / 2) / tan(fov_h / 2)``, ``fx = (w / 2) / tan(fov_w / 2)``, with
the principal point at the image centre ``(w / 2, h / 2)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

# --------------------------------------------------------------------------- pose encoding


def pose_encoding_to_cameras(encoding: np.ndarray, image_hw: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """VGGT pose encoding (S, 9) -> camera-to-world (S, 4, 4) float64 and K (S, 3, 3) float64.

    ``image_hw`` is the model input size (h, w); K is in that image's pixels.
    """
    enc = np.asarray(encoding, np.float64).reshape(-1, 9)
    h, w = image_hw
    quat = enc[:, 3:7]
    norms = np.linalg.norm(quat, axis=1)
    if not np.all(norms > 1e-8):
        raise ValueError("pose encoding has a zero quaternion")
    R = Rotation.from_quat(quat / norms[:, None]).as_matrix()  # scipy: scalar-last (x, y, z, w)
    c2w = np.tile(np.eye(4), (len(enc), 1, 1))
    c2w[:, :3, :3] = np.transpose(R, (0, 2, 1))
    c2w[:, :3, 3] = -np.einsum("nji,nj->ni", R, enc[:, :3])  # -R^T t
    K = np.zeros((len(enc), 3, 3))
    K[:, 0, 0] = (w / 2.0) / np.tan(enc[:, 8] / 2.0)
    K[:, 1, 1] = (h / 2.0) / np.tan(enc[:, 7] / 2.0)
    K[:, 0, 2], K[:, 1, 2], K[:, 2, 2] = w / 2.0, h / 2.0, 1.0
    return c2w, K


def cameras_to_pose_encoding(cam_to_world: np.ndarray, intrinsics: np.ndarray, image_hw: tuple[int, int]) -> np.ndarray:
    """Inverse of :func:`pose_encoding_to_cameras`: (S, 9) float64, quaternion with w >= 0.

    Only the focal lengths of ``intrinsics`` enter (the encoding has no principal point).
    """
    c2w = np.asarray(cam_to_world, np.float64).reshape(-1, 4, 4)
    K = np.asarray(intrinsics, np.float64).reshape(-1, 3, 3)
    h, w = image_hw
    R = np.transpose(c2w[:, :3, :3], (0, 2, 1))  # world-to-camera rotation
    t = -np.einsum("nij,nj->ni", R, c2w[:, :3, 3])
    quat = Rotation.from_matrix(R).as_quat()
    quat *= np.where(quat[:, 3:4] < 0, -1.0, 1.0)
    fov_h = 2 * np.arctan((h / 2.0) / K[:, 1, 1])
    fov_w = 2 * np.arctan((w / 2.0) / K[:, 0, 0])
    return np.concatenate([t, quat, fov_h[:, None], fov_w[:, None]], axis=1)


# --------------------------------------------------------------------------- input grid


@dataclass(frozen=True)
class InputGrid:
    """How an original (H, W) frame maps onto the model's (h, w) input image.

    A continuous original point (x, y) lands at ``(scale_x * x + offset_x, scale_y * y + offset_y)``
    in the model image: resize by ``scale`` then a crop (negative offset) or a pad (positive).
    """

    original_hw: tuple[int, int]
    model_hw: tuple[int, int]
    resized_hw: tuple[int, int]
    scale_x: float
    scale_y: float
    offset_x: float
    offset_y: float


def plan_input_grid(original_hw: tuple[int, int], size: int, patch: int, mode: str) -> InputGrid:
    """The model input grid of VGGT-style preprocessing.

    ``crop``: width resized to ``size``, height to the same aspect rounded to a multiple of
    ``patch``, then centre-cropped to ``size`` if taller. ``pad``: the long side resized to
    ``size``, the other side rounded to a multiple of ``patch``, then centred on a white
    ``size`` x ``size`` canvas. (VGGT-1B: size 518, patch 14; VGGT-Omega: 512, 16.)
    """
    H, W = original_hw
    if mode not in ("crop", "pad"):
        raise ValueError(f"resize mode must be 'crop' or 'pad', not {mode!r}")
    if mode == "pad" and W < H:
        h1 = size
        w1 = max(patch, int(round(W * size / H / patch)) * patch)
    else:
        w1 = size
        h1 = max(patch, int(round(H * size / W / patch)) * patch)
    off_x = off_y = 0.0
    h, w = h1, w1
    if mode == "crop" and h1 > size:
        off_y, h = -float((h1 - size) // 2), size
    if mode == "pad":
        off_x, off_y, h, w = float((size - w1) // 2), float((size - h1) // 2), size, size
    return InputGrid((H, W), (h, w), (h1, w1), w1 / W, h1 / H, off_x, off_y)


def intrinsics_to_original(K_model: np.ndarray, grid: InputGrid) -> np.ndarray:
    """(S, 3, 3) model-image intrinsics -> intrinsics of the original frames (same rays)."""
    K = np.array(K_model, np.float64, copy=True).reshape(-1, 3, 3)
    K[:, 0, 0] /= grid.scale_x
    K[:, 1, 1] /= grid.scale_y
    K[:, 0, 2] = (K[:, 0, 2] - grid.offset_x) / grid.scale_x
    K[:, 1, 2] = (K[:, 1, 2] - grid.offset_y) / grid.scale_y
    return K


def intrinsics_to_model(K_original: np.ndarray, grid: InputGrid) -> np.ndarray:
    """Inverse of :func:`intrinsics_to_original` (for backends that accept calibration)."""
    K = np.array(K_original, np.float64, copy=True).reshape(-1, 3, 3)
    K[:, 0, 2] = K[:, 0, 2] * grid.scale_x + grid.offset_x
    K[:, 1, 2] = K[:, 1, 2] * grid.scale_y + grid.offset_y
    K[:, 0, 0] *= grid.scale_x
    K[:, 1, 1] *= grid.scale_y
    return K


def resample_to_original(
    maps: np.ndarray, grid: InputGrid, edge_ratio: float | None = 1.05
) -> tuple[np.ndarray, np.ndarray]:
    """Sample (S, h, w) model-grid maps at every original pixel centre.

    Bilinear, except where the four neighbours of a depth map disagree by more than
    ``edge_ratio`` (max / min): there the nearest sample is taken, so no point is invented
    between a foreground edge and the background. ``edge_ratio=None`` is plain bilinear
    (confidence maps). Returns (S, H, W) float32 values and a (H, W) bool mask of original
    pixels that fall inside the model image (False where the crop cut them away).
    """
    maps = np.asarray(maps, np.float32)
    H, W = grid.original_hw
    h, w = grid.model_hw
    # Model pixel (i, j) samples continuous point (j + 0.5, i + 0.5): index = coordinate - 0.5.
    x = grid.scale_x * (np.arange(W) + 0.5) + grid.offset_x - 0.5
    y = grid.scale_y * (np.arange(H) + 0.5) + grid.offset_y - 0.5
    inside = ((y >= -0.5) & (y <= h - 0.5))[:, None] & ((x >= -0.5) & (x <= w - 0.5))[None, :]
    x0 = np.clip(np.floor(x).astype(int), 0, w - 2) if w > 1 else np.zeros(W, int)
    y0 = np.clip(np.floor(y).astype(int), 0, h - 2) if h > 1 else np.zeros(H, int)
    fx = np.clip(x - x0, 0.0, 1.0).astype(np.float32)[None, None, :]
    fy = np.clip(y - y0, 0.0, 1.0).astype(np.float32)[None, :, None]
    x1, y1 = np.minimum(x0 + 1, w - 1), np.minimum(y0 + 1, h - 1)
    a, b = maps[:, y0][:, :, x0], maps[:, y0][:, :, x1]
    c, d = maps[:, y1][:, :, x0], maps[:, y1][:, :, x1]
    out = (a * (1 - fx) + b * fx) * (1 - fy) + (c * (1 - fx) + d * fx) * fy
    if edge_ratio is not None:
        lo = np.minimum(np.minimum(a, b), np.minimum(c, d))
        hi = np.maximum(np.maximum(a, b), np.maximum(c, d))
        edge = ~(hi <= edge_ratio * lo) | (lo <= 0)
        nearest = np.where(fy < 0.5, np.where(fx < 0.5, a, b), np.where(fx < 0.5, c, d))
        out = np.where(edge, nearest, out)
    return out.astype(np.float32), inside


# --------------------------------------------------------------------------- windows


def plan_windows(n_frames: int, window: int, overlap: int) -> list[tuple[int, int]]:
    """Half-open (start, stop) frame spans covering 0..n_frames-1, each ``window`` frames long
    (or the whole capture when shorter), each starting ``window - overlap`` after the previous;
    the last span is moved back to end on the last frame, so consecutive spans share at least
    ``overlap`` frames (the last pair possibly more). The windows of the geometry models and of
    the SAM 3 segmentation (``prose.stages.tracking``)."""
    if not 1 <= overlap < window:
        raise ValueError(
            f"window overlap {overlap} must be in [1, {window - 1}] (overlap < window) for windows of {window} frames"
        )
    if n_frames <= window:
        return [(0, n_frames)]
    spans, start, step = [], 0, window - overlap
    while start + window < n_frames:
        spans.append((start, start + window))
        start += step
    spans.append((n_frames - window, n_frames))
    return spans


def frames_for_memory(budget_gb: float, table: tuple[tuple[int, float], ...]) -> int:
    """Most frames whose published peak memory (``table``: (frames, GB), increasing) fits
    ``budget_gb``: linear between the published points, extrapolated from the last two."""
    frames = np.array([f for f, _ in table], float)
    gb = np.array([m for _, m in table], float)
    if budget_gb < gb[0]:
        raise ValueError(f"{budget_gb} GB is below the model's published {gb[0]} GB for {int(frames[0])} frame(s)")
    if budget_gb >= gb[-1]:
        slope = (gb[-1] - gb[-2]) / (frames[-1] - frames[-2])
        return int(np.floor(frames[-1] + (budget_gb - gb[-1]) / slope))
    return int(np.floor(np.interp(budget_gb, gb, frames)))


# --------------------------------------------------------------------------- similarity fits


def umeyama(src: np.ndarray, dst: np.ndarray, with_scale: bool = True) -> tuple[float, np.ndarray, np.ndarray]:
    """Least-squares ``dst ≈ s R src + t`` (Umeyama 1991) for (N, 3) point pairs, N >= 3.

    Returns (s, R (3, 3), t (3,)); s = 1 without scale.
    """
    src, dst = np.asarray(src, np.float64), np.asarray(dst, np.float64)
    if len(src) < 3 or src.shape != dst.shape:
        raise ValueError(f"umeyama needs matching (N>=3, 3) arrays, got {src.shape} and {dst.shape}")
    mu_s, mu_d = src.mean(0), dst.mean(0)
    a, b = src - mu_s, dst - mu_d
    cov = b.T @ a / len(src)
    U, S, Vt = np.linalg.svd(cov)
    D = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        D[2, 2] = -1
    R = U @ D @ Vt
    var = (a**2).sum() / len(src)
    s = float(np.trace(np.diag(S) @ D) / var) if with_scale and var > 0 else 1.0
    return s, R, mu_d - s * R @ mu_s


def robust_umeyama(
    src: np.ndarray, dst: np.ndarray, rounds: int = 2, keep: float = 3.0
) -> tuple[float, np.ndarray, np.ndarray, np.ndarray]:
    """:func:`umeyama` refitted ``rounds`` times on the pairs whose residual is at most
    ``keep`` times the median residual (outliers: a depth edge, a wrong confident pixel).

    Returns (s, R, t, inlier mask (N,)).
    """
    inl = np.ones(len(src), bool)
    s, R, t = umeyama(src, dst)
    for _ in range(rounds):
        res = np.linalg.norm(dst - (s * src @ R.T + t), axis=1)
        new = res <= keep * max(np.median(res), 1e-12)
        if new.sum() < 3 or np.array_equal(new, inl):
            break
        inl = new
        s, R, t = umeyama(src[inl], dst[inl])
    return s, R, t, inl


def transform_cameras(cam_to_world: np.ndarray, s: float, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Camera-to-world poses (F, 4, 4) after the world moves by x -> s R x + t: rotations stay
    rigid (R R_c), centres move (s R c + t); depths along the rays scale by ``s``."""
    out = np.array(cam_to_world, np.float64, copy=True)
    out[:, :3, :3] = R @ out[:, :3, :3]
    out[:, :3, 3] = s * out[:, :3, 3] @ np.asarray(R).T + t
    return out


def align_cameras(pred_c2w: np.ndarray, given_c2w: np.ndarray) -> tuple[float, np.ndarray, np.ndarray, dict]:
    """Sim(3) that takes predicted cameras onto given ones (both (F, 4, 4) camera-to-world).

    The rotation is the chordal mean of ``R_given R_pred^T`` (well posed even for a straight
    walk, whose centres alone leave a roll about the line free); scale and translation then
    fit the centres. A capture whose cameras barely move keeps scale 1. Returns (s, R, t,
    report) with the residual rotation (degrees) and centre RMS (given units).
    """
    P, G = np.asarray(pred_c2w, np.float64), np.asarray(given_c2w, np.float64)
    M = np.einsum("nij,nkj->ik", G[:, :3, :3], P[:, :3, :3])  # sum of R_g R_p^T
    U, _, Vt = np.linalg.svd(M)
    R = U @ np.diag([1, 1, np.linalg.det(U @ Vt)]) @ Vt
    cp, cg = P[:, :3, 3], G[:, :3, 3]
    a, b = (cp - cp.mean(0)) @ R.T, cg - cg.mean(0)
    spread = float((a**2).sum())
    s = float((a * b).sum() / spread) if spread > 1e-12 and np.sqrt(spread / len(a)) > 1e-6 else 1.0
    t = cg.mean(0) - s * R @ cp.mean(0)
    moved = transform_cameras(P, s, R, t)
    rel = np.einsum("nji,njk->nik", moved[:, :3, :3], G[:, :3, :3])
    angles = np.degrees(np.arccos(np.clip((np.trace(rel, axis1=1, axis2=2) - 1) / 2, -1, 1)))
    rms = float(np.sqrt(((moved[:, :3, 3] - cg) ** 2).sum(1).mean()))
    return s, R, t, {"scale": s, "rotation_residual_deg": float(angles.mean()), "centre_rms": rms}


# --------------------------------------------------------------------------- unprojection


def unproject(depth: np.ndarray, K: np.ndarray, cam_to_world: np.ndarray, pixels: np.ndarray, width: int) -> np.ndarray:
    """World points (N, 3) float64 of flat pixels ``pixels`` (N,) = v * width + u of one frame
    with z-depth map ``depth`` (H, W), through pixel centres (u + 0.5, v + 0.5)."""
    u, v = pixels % width, pixels // width
    d = depth.reshape(-1)[pixels].astype(np.float64)
    cam = np.stack([(u + 0.5 - K[0, 2]) / K[0, 0] * d, (v + 0.5 - K[1, 2]) / K[1, 1] * d, d], axis=1)
    return cam @ cam_to_world[:3, :3].T + cam_to_world[:3, 3]


# --------------------------------------------------------------------------- images


def prepare_images(images: np.ndarray, grid: InputGrid) -> np.ndarray:
    """(S, H, W, 3) uint8 RGB -> (S, 3, h, w) float32 in [0, 1] on the model grid.

    Bicubic resize (PIL, as the VGGT loaders do), then the crop, or a white pad.
    """
    from PIL import Image

    h1, w1 = grid.resized_hw
    h, w = grid.model_hw
    out = np.ones((len(images), 3, h, w), np.float32)
    ox, oy = int(grid.offset_x), int(grid.offset_y)
    for i, frame in enumerate(np.asarray(images, np.uint8)):
        resized = np.asarray(Image.fromarray(frame).resize((w1, h1), Image.Resampling.BICUBIC), np.float32) / 255.0
        if oy <= 0 and ox <= 0:  # crop (or nothing)
            out[i] = resized[-oy : -oy + h, -ox : -ox + w].transpose(2, 0, 1)
        else:  # pad
            out[i, :, oy : oy + h1, ox : ox + w1] = resized.transpose(2, 0, 1)
    return out
