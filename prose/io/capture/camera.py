"""The camera of a bundle frame: its pinhole intrinsics and lens distortion read from
``transforms.json`` (bounded, then checked against the image size), the map that undistorts a
frame to a pinhole image with the same K, and the EXIF orientation of a frame with what it does
to K and to the pose.

Everything downstream of the loader is pinhole (method.md §1: rectified pinhole frames), so a
distorted frame is resampled here: for every pixel of the output (pinhole, same K) the distortion
model gives the point of the input image it sees (:func:`_source_grid`); the RGB is interpolated
there, depth, confidence and masks take the nearest input pixel. Depth is the z of the 3D point,
which resampling along the same ray leaves unchanged.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from typing import Any

import numpy as np

from prose.io.capture.model import CaptureError
from prose.io.capture.values import _number, _whole

_PINHOLE_KEYS = ("fl_x", "fl_y", "cx", "cy")
_DISTORTION_KEYS = ("k1", "k2", "k3", "k4", "p1", "p2")
#: Coefficients each model uses (nerfstudio / COLMAP names); a non-zero one outside its model is refused.
_MODEL_KEYS = {
    "PINHOLE": (),
    "SIMPLE_PINHOLE": (),
    "OPENCV": ("k1", "k2", "k3", "p1", "p2"),
    "OPENCV_FISHEYE": ("k1", "k2", "k3", "k4"),
}
_MAX_COEFFICIENT = 100.0  # |k|, |p|: real lenses stay within a few units
_MAX_SIDE = 100_000  # w, h in pixels
#: Focal length and principal point against the image's long side / own side (sane cameras only).
_FOCAL_RANGE = (0.01, 100.0)
_CENTRE_RANGE = (-1.0, 2.0)
_UNDISTORT_CACHE = 8


@dataclass(frozen=True)
class _Camera:
    """fx, fy, cx, cy in pixels; ``model`` a key of ``_MODEL_KEYS``; ``coeffs`` (k1, k2, k3, k4, p1, p2)."""

    pinhole: tuple[float, float, float, float]
    model: str = "PINHOLE"
    coeffs: tuple[float, ...] = (0.0,) * 6

    @property
    def distorted(self) -> bool:
        return any(self.coeffs)

    def k_matrix(self) -> np.ndarray:
        fx, fy, cx, cy = self.pinhole
        return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def _read_camera(frame: dict[str, Any], top: dict[str, Any], at: str) -> tuple[_Camera, tuple[int, int] | None]:
    """The frame's camera and declared (w, h); each key per frame if present, else top level.

    A ``camera_model`` left out with distortion coefficients present is OPENCV (as nerfstudio
    reads a perspective camera with coefficients).
    """

    def pick(key: str) -> Any:
        return frame[key] if key in frame else top.get(key)

    missing = [k for k in _PINHOLE_KEYS if pick(k) is None]
    if missing:
        raise CaptureError(f"{at}: missing intrinsics {', '.join(missing)} (neither in the frame nor at the top level)")
    fx, fy = (_number(pick(k), f"{at}: {k}", positive=True) for k in ("fl_x", "fl_y"))
    cx, cy = (_number(pick(k), f"{at}: {k}") for k in ("cx", "cy"))
    coeffs = tuple(
        0.0 if pick(k) is None else _number(pick(k), f"{at}: {k}", low=-_MAX_COEFFICIENT, high=_MAX_COEFFICIENT)
        for k in _DISTORTION_KEYS
    )
    model = pick("camera_model")
    if model is None:
        model = "OPENCV" if any(coeffs) else "PINHOLE"
    if model not in _MODEL_KEYS:
        raise CaptureError(
            f"{at}: camera_model {model!r:.40} is not supported; supported: {', '.join(_MODEL_KEYS)} "
            "(others: undistort the frames first)"
        )
    foreign = [k for k, c in zip(_DISTORTION_KEYS, coeffs, strict=True) if c and k not in _MODEL_KEYS[model]]
    if foreign:
        raise CaptureError(f"{at}: camera_model {model} has no coefficient {', '.join(foreign)} (non-zero here)")
    w, h = pick("w"), pick("h")
    size = None if w is None and h is None else (_whole(w, f"{at}: w", _MAX_SIDE), _whole(h, f"{at}: h", _MAX_SIDE))
    return _Camera((fx, fy, cx, cy), model, coeffs), size


def _check_camera_fits(camera: _Camera, size: tuple[int, int], at: str) -> None:
    """Focal lengths within ``_FOCAL_RANGE`` x the long side, principal point within ``_CENTRE_RANGE``
    x its side (a number outside these is a unit or parsing mistake, not a camera)."""
    w, h = size
    fx, fy, cx, cy = camera.pinhole
    long_side = max(w, h)
    for key, value in (("fl_x", fx), ("fl_y", fy)):
        lo, hi = (r * long_side for r in _FOCAL_RANGE)
        if not lo <= value <= hi:
            raise CaptureError(
                f"{at}: {key} = {value:g} px is not a focal length for a {w}x{h} image ({lo:g} to {hi:g})"
            )
    for key, value, side in (("cx", cx, w), ("cy", cy, h)):
        lo, hi = (r * side for r in _CENTRE_RANGE)
        if not lo <= value <= hi:
            raise CaptureError(
                f"{at}: {key} = {value:g} px is not a principal point for a {w}x{h} image ({lo:g} to {hi:g})"
            )


def _distort(camera: _Camera, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Normalised pinhole coordinates -> where the lens puts them (same units), OpenCV models."""
    k1, k2, k3, k4, p1, p2 = camera.coeffs
    if camera.model == "OPENCV_FISHEYE":
        r = np.hypot(x, y)
        theta = np.arctan(r)
        t2 = theta * theta
        theta_d = theta * (1 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4))))
        ratio = np.divide(theta_d, r, out=np.ones_like(r), where=r > 1e-12)
        return x * ratio, y * ratio
    r2 = x * x + y * y
    radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xy = x * y
    return x * radial + 2 * p1 * xy + p2 * (r2 + 2 * x * x), y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * xy


@lru_cache(maxsize=_UNDISTORT_CACHE)
def _source_grid(camera: _Camera, w: int, h: int) -> tuple[np.ndarray, np.ndarray]:
    """(h, w) float64 x and y, in the input image's continuous pixel coordinates, of the point each
    output pixel (pinhole, same K) sees; pixel (u, v) of the output is the ray through (u+0.5, v+0.5).
    Cached: the frames of a capture share one camera."""
    fx, fy, cx, cy = camera.pinhole
    u = (np.arange(w) + 0.5 - cx) / fx
    v = (np.arange(h) + 0.5 - cy) / fy
    xd, yd = _distort(camera, *np.meshgrid(u, v))
    xs, ys = xd * fx + cx, yd * fy + cy
    xs.flags.writeable = ys.flags.writeable = False
    return xs, ys


# --------------------------------------------------------------------------- EXIF orientation

#: EXIF orientation (1..8) -> (mirror left-right first, then quarter turns counter-clockwise) that
#: display the stored pixels, as PIL's ImageOps.exif_transpose does.
_EXIF_DISPLAY = {
    1: (False, 0),
    2: (True, 0),
    3: (False, 2),
    4: (True, 2),
    5: (True, 1),
    6: (False, 3),
    7: (True, 3),
    8: (False, 1),
}


def _rigid_turns(orientation: int, label: str) -> int:
    """Quarter turns of a posed frame's EXIF orientation; a mirroring one is refused (no rigid pose
    follows a mirror image)."""
    mirror, turns = _EXIF_DISPLAY.get(orientation, (False, 0))
    if mirror:
        raise CaptureError(
            f"{label}: EXIF orientation {orientation} mirrors the image; a mirrored frame has no rigid camera pose, "
            "save it unmirrored"
        )
    return turns


def _orient(array: np.ndarray, orientation: int) -> np.ndarray:
    """The stored (H, W, ...) pixels as displayed under an EXIF orientation (1..8)."""
    mirror, turns = _EXIF_DISPLAY.get(orientation, (False, 0))  # a tag out of 1..8 is no orientation
    if mirror:
        array = array[:, ::-1]
    return np.rot90(array, turns) if turns else array


def _turned_camera(
    k: np.ndarray, c2w_cv: np.ndarray, turns: int, size: tuple[int, int]
) -> tuple[np.ndarray, np.ndarray]:
    """K and camera-to-world (OpenCV axes) of a frame whose (w, h) stored image is shown turned
    ``turns`` quarter turns counter-clockwise: the same rays, so back-projection gives the same points.

    A displayed pixel is p' = A p (continuous coordinates), the camera axes turn with R (X' = R X):
    K' = A K R^T and c2w' = c2w R^T.
    """
    if turns == 0:
        return k, c2w_cv
    w, h = size
    turn = {1: ((0, 1), (-1, 0), (0, w)), 2: ((-1, 0), (0, -1), (w, h)), 3: ((0, -1), (1, 0), (h, 0))}[turns]
    a = np.eye(3)
    a[:2, :2], a[:2, 2] = np.array(turn[:2], float), turn[2]
    r = np.eye(3)
    r[:2, :2] = a[:2, :2]
    r4 = np.eye(4)
    r4[:3, :3] = r
    return a @ k @ r.T, c2w_cv @ r4.T
