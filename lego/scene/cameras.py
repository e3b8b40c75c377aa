"""Pinhole cameras in the project's convention.

Convention (used everywhere in `lego`): OpenCV camera axes, x right, y down, z forward; poses are
world-to-camera 4x4 matrices ``viewmats [V, 4, 4]``; intrinsics ``Ks [V, 3, 3]`` in pixels for an
image of ``widths[v] x heights[v]``, pixel centres at integer + 0.5. Loaders convert OpenGL/Blender
camera-to-world poses at load time (`opengl_c2w_to_viewmat`), so nothing downstream sees another
convention. Lens distortion, where a source has it, is removed by the loader (images are
undistorted on load), so these cameras are ideal pinholes.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torch import Tensor

from lego.errors import SceneError

__all__ = ["Cameras", "opengl_c2w_to_viewmat", "viewmat_to_opengl_c2w", "look_at"]

# Flips y and z: OpenGL camera axes (x right, y up, z backward) -> OpenCV (x right, y down, z forward).
_GL_TO_CV = torch.diag(torch.tensor([1.0, -1.0, -1.0, 1.0], dtype=torch.float64))


@dataclass
class Cameras:
    """A set of V pinhole cameras (float32 tensors on the CPU unless moved)."""

    viewmats: Tensor  # [V, 4, 4] world-to-camera, OpenCV axes
    Ks: Tensor  # [V, 3, 3] intrinsics in pixels
    widths: Tensor  # [V] int64
    heights: Tensor  # [V] int64
    names: list[str] = field(default_factory=list)  # [V] e.g. image file stems

    def __post_init__(self) -> None:
        V = self.viewmats.shape[0] if self.viewmats.ndim == 3 else -1
        if self.viewmats.shape != (V, 4, 4):
            raise SceneError(f"viewmats must be [V, 4, 4], got {tuple(self.viewmats.shape)}")
        if self.Ks.shape != (V, 3, 3):
            raise SceneError(f"Ks must be [{V}, 3, 3], got {tuple(self.Ks.shape)}")
        if self.widths.shape != (V,) or self.heights.shape != (V,):
            raise SceneError(
                f"widths/heights must be [{V}], got {tuple(self.widths.shape)} / {tuple(self.heights.shape)}"
            )
        if not self.names:
            self.names = [f"view_{i:04d}" for i in range(V)]
        if len(self.names) != V:
            raise SceneError(f"{len(self.names)} camera names for {V} cameras")
        if not torch.isfinite(self.viewmats).all() or not torch.isfinite(self.Ks).all():
            raise SceneError("camera poses or intrinsics contain NaN or infinity")
        self.viewmats = self.viewmats.float()
        self.Ks = self.Ks.float()
        self.widths = self.widths.long()
        self.heights = self.heights.long()

    def __len__(self) -> int:
        return self.viewmats.shape[0]

    def size(self, v: int) -> tuple[int, int]:
        """(width, height) of view v in pixels."""
        return int(self.widths[v]), int(self.heights[v])

    @property
    def centers(self) -> Tensor:  # [V, 3] camera centres in world coordinates
        R = self.viewmats[:, :3, :3]
        t = self.viewmats[:, :3, 3]
        return -(R.transpose(1, 2) @ t[..., None])[..., 0]

    def subset(self, idx: list[int] | Tensor) -> "Cameras":
        idx_t = torch.as_tensor(idx, dtype=torch.long)
        return Cameras(
            self.viewmats[idx_t], self.Ks[idx_t], self.widths[idx_t], self.heights[idx_t],
            [self.names[i] for i in idx_t.tolist()],
        )

    def downscaled(self, factor: int) -> "Cameras":
        """Cameras for images downscaled by an integer factor (sizes floor-divided, K rescaled)."""
        if factor < 1:
            raise SceneError(f"downscale factor must be >= 1, got {factor}")
        if factor == 1:
            return self
        if len(self) and (self.widths < factor).any() | (self.heights < factor).any():
            v = int(torch.argmin(torch.minimum(self.widths, self.heights)))
            raise SceneError(f"downscale {factor} leaves no pixel of view '{self.names[v]}' "
                             f"({self.widths[v]}x{self.heights[v]}): choose a factor of at most "
                             f"{int(torch.minimum(self.widths, self.heights).min())}")
        w = self.widths // factor
        h = self.heights // factor
        Ks = self.Ks.clone()
        Ks[:, 0, :] *= (w.float() / self.widths.float())[:, None]
        Ks[:, 1, :] *= (h.float() / self.heights.float())[:, None]
        return Cameras(self.viewmats.clone(), Ks, w, h, list(self.names))


def opengl_c2w_to_viewmat(c2w: Tensor) -> Tensor:
    """OpenGL/Blender camera-to-world ``[..., 4, 4]`` -> OpenCV world-to-camera ``[..., 4, 4]``.

    ``c2w`` must be a rigid pose (the parsers check file poses first, `lego.scene.transforms`); a
    singular one raises torch's ``LinAlgError``.
    """
    c2w = c2w.to(torch.float64)
    if c2w.shape[-2:] == (3, 4):
        bottom = torch.zeros(*c2w.shape[:-2], 1, 4, dtype=c2w.dtype)
        bottom[..., 0, 3] = 1.0
        c2w = torch.cat([c2w, bottom], dim=-2)
    return torch.linalg.inv(c2w @ _GL_TO_CV).float()


def viewmat_to_opengl_c2w(viewmat: Tensor) -> Tensor:
    """OpenCV world-to-camera ``[..., 4, 4]`` -> OpenGL/Blender camera-to-world ``[..., 4, 4]`` float64
    (the inverse of `opengl_c2w_to_viewmat`, what a transforms.json stores)."""
    return torch.linalg.inv(viewmat.to(torch.float64)) @ _GL_TO_CV


def look_at(eye: Tensor, target: Tensor, up: Tensor | None = None) -> Tensor:
    """OpenCV world-to-camera ``[4, 4]`` for a camera at `eye` looking at `target` (+z world up)."""
    eye = torch.as_tensor(eye, dtype=torch.float64)
    target = torch.as_tensor(target, dtype=torch.float64)
    up = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64) if up is None else torch.as_tensor(up, dtype=torch.float64)
    z = target - eye
    z = z / z.norm()
    x = torch.linalg.cross(z, up)
    if x.norm() < 1e-9:  # looking straight along `up`
        x = torch.linalg.cross(z, torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64))
    x = x / x.norm()
    y = torch.linalg.cross(z, x)  # y points down in the image
    R = torch.stack([x, y, z])  # rows: camera axes in world coordinates
    M = torch.eye(4, dtype=torch.float64)
    M[:3, :3] = R
    M[:3, 3] = -R @ eye
    return M.float()
