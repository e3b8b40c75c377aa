"""Lens distortion removed at load time, so every camera in the project is an ideal pinhole.

Model: OpenCV's (Brown-Conrady) radial-tangential distortion, the one instant-ngp/nerfstudio
(``k1 k2 k3 p1 p2``) and COLMAP (SIMPLE_RADIAL ``k``, RADIAL ``k1 k2``, OPENCV ``k1 k2 p1 p2``) use.
For normalised coordinates ``(x, y) = ((u - cx) / fx, (v - cy) / fy)`` and ``r^2 = x^2 + y^2``:

    x_d = x (1 + k1 r^2 + k2 r^4 + k3 r^6) + 2 p1 x y + p2 (r^2 + 2 x^2)
    y_d = y (1 + k1 r^2 + k2 r^4 + k3 r^6) + p1 (r^2 + 2 y^2) + 2 p2 x y

Decision (the issue leaves it open; `lego.scene.cameras` promises ideal pinholes): the loaders keep
the source intrinsics K and image size, and `UndistortedSceneRecord.image` resamples each image on
read: the undistorted pixel at ``(u, v)`` takes the bilinear sample of the source at the distorted
position ``K (x_d, y_d)``; positions outside the source repeat the nearest edge pixel. The source
coefficients are carried in ``record.distortion`` for anyone who needs the raw model. Depth maps and
imported masks are assumed to be given for the undistorted images.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lego.scene.record import SceneRecord

__all__ = ["DISTORTION_KEYS", "distort_normalized", "undistort_image", "UndistortedSceneRecord"]

DISTORTION_KEYS = ("k1", "k2", "p1", "p2", "k3")  # the order of a coefficient vector [5]


def distort_normalized(x: np.ndarray, y: np.ndarray, coeffs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Apply the distortion ``coeffs [5]`` (k1 k2 p1 p2 k3) to normalised coordinates."""
    k1, k2, p1, p2, k3 = (float(c) for c in coeffs)
    r2 = x * x + y * y
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
    yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
    return xd, yd


def undistort_image(image: np.ndarray, K: np.ndarray, coeffs: np.ndarray) -> np.ndarray:
    """The ideal-pinhole image ``[H, W, C]`` (same K and size) of a distorted source image ``[H, W, C]``."""
    from scipy.ndimage import map_coordinates

    coeffs = np.asarray(coeffs, dtype=np.float64)
    if not coeffs.any():
        return image
    H, W = image.shape[:2]
    fx, fy, cx, cy = float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])
    v, u = np.meshgrid(np.arange(H, dtype=np.float64) + 0.5, np.arange(W, dtype=np.float64) + 0.5, indexing="ij")
    xd, yd = distort_normalized((u - cx) / fx, (v - cy) / fy, coeffs)
    rows, cols = fy * yd + cy - 0.5, fx * xd + cx - 0.5  # array indices of the source pixel centres
    out = np.empty_like(image)
    for c in range(image.shape[2]):
        out[..., c] = map_coordinates(image[..., c], [rows, cols], order=1, mode="nearest")
    return out


@dataclass
class UndistortedSceneRecord(SceneRecord):
    """A `SceneRecord` whose source images are distorted: `image` and `image_alpha` return them
    undistorted (premultiplied colour and alpha are interpolated alike, so compositing commutes
    with the undistortion)."""

    distortion: np.ndarray | None = None  # [V, 5] k1 k2 p1 p2 k3 of each source view

    def image_alpha(self, v: int) -> np.ndarray:
        img = super().image_alpha(v)
        if self.distortion is None:
            return img
        return undistort_image(img, self.cameras.Ks[v].numpy(), self.distortion[v])
