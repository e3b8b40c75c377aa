"""Undistortion on load: a blob drawn at the distorted position of a pixel lands back on that pixel."""

from __future__ import annotations

import numpy as np
import pytest

from lego.scene.undistort import distort_normalized, undistort_image

K = np.array([[80.0, 0, 48.0], [0, 82.0, 40.0], [0, 0, 1]])
W, H = 96, 80


def _blob(cx: float, cy: float) -> np.ndarray:
    v, u = np.meshgrid(np.arange(H) + 0.5, np.arange(W) + 0.5, indexing="ij")
    img = np.exp(-((u - cx) ** 2 + (v - cy) ** 2) / (2 * 1.5**2))
    return np.repeat(img[..., None], 3, axis=2).astype(np.float32)


@pytest.mark.parametrize("coeffs", [[0.3, -0.05, 0, 0, 0], [0.2, 0.05, 0.01, -0.01, 0.02], [-0.25, 0, 0, 0, 0]])
def test_blob_at_distorted_position_moves_to_the_ideal_pixel(coeffs):
    coeffs = np.array(coeffs)
    u0, v0 = 85.5, 70.5  # an ideal pixel centre near the corner, where distortion is strong
    # The OpenCV model written out independently of the module.
    x, y = (u0 - 48.0) / 80.0, (v0 - 40.0) / 82.0
    k1, k2, p1, p2, k3 = coeffs
    r2 = x * x + y * y
    rad = 1 + k1 * r2 + k2 * r2**2 + k3 * r2**3
    xd, yd = x * rad + 2 * p1 * x * y + p2 * (r2 + 2 * x * x), y * rad + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    assert np.allclose(distort_normalized(np.array(x), np.array(y), coeffs), (xd, yd))
    src = _blob(80.0 * xd + 48.0, 82.0 * yd + 40.0)
    assert np.hypot(80.0 * xd + 48.0 - u0, 82.0 * yd + 40.0 - v0) > 1.5  # the shift is real
    out = undistort_image(src, K, coeffs)
    peak = np.unravel_index(np.argmax(out[..., 0]), (H, W))
    assert (peak[1] + 0.5, peak[0] + 0.5) == (u0, v0)


def test_zero_coefficients_return_the_image_unchanged():
    img = _blob(30.0, 20.0)
    assert undistort_image(img, K, np.zeros(5)) is img
