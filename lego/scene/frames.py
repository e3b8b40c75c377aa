"""What a format parser hands to `lego.scene.loaders`: frames as listed by the source, not yet checked.

A parser (`lego.scene.transforms`, `lego.scene.colmap`) only reads its files; `load_scene` then does
everything formats share: finding and checking the images, resolving intrinsics against the real
image sizes, downscaling, picking up Gaussians/masks/depth, and building the `SceneRecord`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from lego.scene.record import PointCloud

__all__ = ["FrameSpec", "ParsedScene"]


@dataclass
class FrameSpec:
    """One listed view."""

    label: str  # how the source names the image (shown in messages), e.g. "images/0001.jpg"
    candidates: list[Path]  # image paths to try in order (several when the source omits the extension)
    viewmat: np.ndarray  # [4, 4] float64 world-to-camera, OpenCV axes
    intrinsics: dict[str, float]  # subset of fl_x fl_y cx cy camera_angle_x camera_angle_y (pixels/radians)
    size: tuple[int, int] | None  # (w, h) the intrinsics refer to; None = the image's own size
    distortion: np.ndarray | None = None  # [5] k1 k2 p1 p2 k3, None = ideal pinhole
    depth: Path | None = None  # a depth map the source lists for this view


@dataclass
class ParsedScene:
    format: str  # "blender" | "instant-ngp" | "colmap" | "lego-synth"
    source: Path  # the file or model folder that was read (for messages)
    frames: list[FrameSpec]
    points: PointCloud | None = None
    ply_hint: Path | None = None  # a PLY the source names (Gaussians or an initial point cloud)
    default_background: tuple[float, float, float] = (0.0, 0.0, 0.0)
    extra: dict = field(default_factory=dict)
