"""`SceneRecord`: the one typed record every scene loader returns.

Nothing downstream of a loader reads raw scene files: stages take a `SceneRecord`. Images are
loaded lazily (`image(v)`), downscaled by the record's integer factor, and RGBA images are
composited over `background`; `image_alpha(v)` gives the colour premultiplied by alpha and the
alpha itself, for a caller that composites over other backgrounds. Cameras in the record already
match the downscaled image size.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from lego.errors import ImageError
from lego.scene.cameras import Cameras
from lego.scene.gaussians import Gaussians

__all__ = ["SceneRecord", "PointCloud", "read_image", "read_image_alpha"]


@dataclass
class PointCloud:
    """A sparse point cloud (e.g. COLMAP points3D) usable to initialise Gaussians."""

    xyz: np.ndarray  # [P, 3] float32
    rgb: np.ndarray  # [P, 3] float32 in 0..1


@dataclass
class SceneRecord:
    root: Path  # the scene directory
    format: str  # "blender" | "instant-ngp" | "colmap" | "lego-synth"
    cameras: Cameras  # [V], sized for the downscaled images
    image_paths: list[Path]  # [V]
    downscale: int = 1
    background: tuple[float, float, float] = (0.0, 0.0, 0.0)  # for RGBA images, 0..1
    depth_paths: list[Path] | None = None  # [V] optional depth maps (.npy, metres along z)
    gaussians: Gaussians | None = None  # an imported or trained Gaussian field
    gaussians_path: Path | None = None
    masks_dir: Path | None = None  # per-view MaskSet files, see lego.masks
    points: PointCloud | None = None
    missing_images: list[str] = field(default_factory=list)  # frames listed but not found (skipped)
    extra: dict = field(default_factory=dict)  # loader-specific metadata (e.g. aabb_scale)

    def __len__(self) -> int:
        return len(self.cameras)

    def image(self, v: int) -> np.ndarray:
        """View v as float32 ``[H, W, 3]`` in 0..1 (downscaled, alpha composited over `background`)."""
        return composite(self.image_alpha(v), self.background)

    def image_alpha(self, v: int) -> np.ndarray:
        """View v as float32 ``[H, W, 4]``: colour premultiplied by alpha, then alpha (1 where the file
        has none), downscaled."""
        w, h = self.cameras.size(v)
        return read_image_alpha(self.image_paths[v], size=(w, h))


def composite(image_alpha: np.ndarray, background: tuple[float, float, float]) -> np.ndarray:
    """``[H, W, 3]``: a premultiplied ``[H, W, 4]`` image over a constant background colour."""
    alpha = image_alpha[..., 3:4]
    return np.ascontiguousarray(image_alpha[..., :3] + np.asarray(background, dtype=np.float32) * (1.0 - alpha))


def read_image(path: Path, size: tuple[int, int] | None = None,
               background: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> np.ndarray:
    """Read an image file as float32 ``[H, W, 3]`` in 0..1, resized (area filter) to `size` = (W, H),
    RGBA composited over `background`."""
    return composite(read_image_alpha(path, size), background)


def read_image_alpha(path: Path, size: tuple[int, int] | None = None) -> np.ndarray:
    """Read an image file as float32 ``[H, W, 4]`` in 0..1, resized (area filter) to `size` = (W, H):
    colour premultiplied by alpha, then alpha (1 for a file without alpha)."""
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as im:
            im.load()
            if size is not None and im.size != tuple(size):
                im = im.resize(tuple(size), Image.Resampling.BOX)
            has_alpha = im.mode in ("RGBA", "LA") or (im.mode == "P" and "transparency" in im.info)
            arr = np.asarray(im.convert("RGBA" if has_alpha else "RGB"), dtype=np.float32) / 255.0
    except FileNotFoundError:
        raise ImageError(f"image not found: {path}") from None
    except (UnidentifiedImageError, OSError) as exc:
        raise ImageError(f"cannot read image {path}: {exc}") from None
    if arr.shape[-1] == 3:
        return np.concatenate([arr, np.ones_like(arr[..., :1])], axis=-1)
    alpha = arr[..., 3:4]
    return np.concatenate([arr[..., :3] * alpha, alpha], axis=-1)
