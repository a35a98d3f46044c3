"""prose.gravity: the one up axis of the geometry stage and of the camera-height scale prior."""

import numpy as np
import pytest

from prose.gravity import floor_height, up_axis
from prose.io.capture import CaptureError

# Cameras of a level walk (OpenCV: +y is down), up = +z in the world.
LEVEL = np.tile(np.array([[1.0, 0, 0, 0], [0, 0, 1, 0], [0, -1, 0, 1.5], [0, 0, 0, 1]]), (4, 1, 1))
FEW_POINTS = np.zeros((10, 3), np.float32)  # too few for the normal estimate: the camera prior answers


def test_bundle_gravity_gives_up_unless_estimation_is_asked_for():
    gravity = np.array([0.0, -2.0, 0.0])  # not unit: normalised
    for mode in ("auto", "bundle"):
        up, source = up_axis(gravity, FEW_POINTS, LEVEL, mode)
        assert source == "bundle" and np.allclose(up, [0, 1, 0])
    up, source = up_axis(gravity, FEW_POINTS, LEVEL, "estimate")
    assert source == "camera" and np.allclose(up, [0, 0, 1])


def test_no_gravity_is_estimated_or_refused_by_mode():
    up, source = up_axis(None, FEW_POINTS, LEVEL, "auto")
    assert source == "camera" and np.allclose(up, [0, 0, 1])
    with pytest.raises(
        CaptureError, match=r"^room-7: geometry.gravity='bundle' but the capture has no gravity vector$"
    ):
        up_axis(None, FEW_POINTS, LEVEL, "bundle", "room-7")


def test_floor_height_is_a_low_percentile_along_up():
    heights = np.r_[np.zeros(99), -5.0, np.linspace(0.0, 2.0, 100)]  # one stray point under the floor
    pts = np.stack([np.zeros_like(heights), np.zeros_like(heights), heights], axis=1)
    assert floor_height(pts, np.array([0.0, 0.0, 1.0])) == pytest.approx(0.0)
    assert floor_height(pts, np.array([0.0, 0.0, 1.0]), percentile=0.0) == pytest.approx(-5.0)
    assert floor_height(np.zeros((0, 3)), np.array([0.0, 0.0, 1.0])) == 0.0
