"""Pictures for people checking their data (`lego render`): one view of a scene or of a bare PLY.

`render_preview` renders view ``v`` of a loaded scene with its Gaussians (or a PLY given instead),
as RGB or as coloured depth, optionally beside the view's photo.

`framing_camera` places a camera for a PLY that comes without cameras. Assumptions (a heuristic, the
paper has no such step): the scene's "up" is the direction of least spread of the Gaussian centres
(the ground plane of most captures spans the two others); its sign is chosen so that up points
along -y when that axis dominates (COLMAP/INRIA captures, y down) and along +z or +x otherwise. The
camera looks at the median centre from 25 degrees above the plane, across the direction of largest
spread, far enough for the 75th-percentile radius to fit the field of view.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from lego.errors import ConfigError, SceneError
from lego.scene.cameras import look_at
from lego.scene.gaussians import Gaussians

__all__ = ["framing_camera", "colorize_depth", "to_uint8", "Preview", "render_preview"]


def framing_camera(gaussians: Gaussians, width: int, height: int, fov_x_deg: float = 60.0,
                   elevation_deg: float = 25.0) -> tuple[Tensor, Tensor]:
    """(viewmat ``[4, 4]``, K ``[3, 3]``) of a camera that frames `gaussians` (see the module docstring)."""
    if len(gaussians) == 0:
        raise ConfigError("cannot frame an empty Gaussian field")
    means = gaussians.means.detach().double().cpu()
    center = means.median(dim=0).values
    offsets = means - center
    radius = float(torch.quantile(offsets.norm(dim=-1), 0.75)) if len(means) > 1 else 1.0
    radius = max(radius, 1e-3)
    if len(means) >= 3:
        _, _, V = torch.linalg.svd(offsets - offsets.mean(0), full_matrices=False)
        major, up = V[0], V[2]
    else:
        major, up = torch.tensor([1.0, 0, 0], dtype=torch.float64), torch.tensor([0, 0, 1.0], dtype=torch.float64)
    axis = int(up.abs().argmax())
    if (axis == 1 and up[1] > 0) or (axis != 1 and up[axis] < 0):
        up = -up
    side = torch.linalg.cross(up, major)
    side = side / side.norm()
    el = math.radians(elevation_deg)
    fx = 0.5 * width / math.tan(math.radians(fov_x_deg) / 2)
    half_fov = math.atan(0.5 * min(width, height) / fx)
    dist = 1.1 * radius / math.sin(half_fov)
    eye = center + dist * (math.cos(el) * side + math.sin(el) * up)
    K = torch.tensor([[fx, 0.0, width / 2], [0.0, fx, height / 2], [0.0, 0.0, 1.0]])
    return look_at(eye, center, up), K


def colorize_depth(depth: np.ndarray, alpha: np.ndarray, cmap: str = "turbo") -> np.ndarray:
    """``[H, W, 3]`` float in 0..1: depth through a colour map (near..far = 2nd..98th percentile of the
    covered pixels), black where nothing was rendered (alpha < 0.05)."""
    import matplotlib

    covered = alpha >= 0.05
    out = np.zeros((*depth.shape, 3), dtype=np.float32)
    if covered.any():
        lo, hi = np.percentile(depth[covered], [2, 98])
        t = np.clip((depth - lo) / max(hi - lo, 1e-9), 0.0, 1.0)
        out[covered] = matplotlib.colormaps[cmap](t[covered])[:, :3]
    return out


def to_uint8(image: np.ndarray) -> np.ndarray:
    """Float ``[H, W, C]`` in 0..1 -> uint8 (clipped, rounded)."""
    return np.round(np.clip(image, 0.0, 1.0) * 255.0).astype(np.uint8)


@dataclass
class Preview:
    image: np.ndarray  # [H, W, 3] uint8 (twice as wide with the photo beside it)
    info: dict = field(default_factory=dict)  # what was rendered (view, size, Gaussians, source)


def render_preview(
    source: str | Path,
    *,
    view: int = 0,
    gaussians: str | Path | None = None,
    downscale: int = 1,
    depth: bool = False,
    size: tuple[int, int] = (640, 480),
    background: tuple[float, float, float] | None = None,
    compare: bool = False,
    backend: str = "auto",
) -> Preview:
    """Render view `view` of the scene at `source`, or frame a bare Gaussian PLY (see the module docstring).

    ``gaussians`` replaces the scene's own field; ``size`` (w, h) applies to a bare PLY only;
    ``background`` defaults to the scene's (black for a bare PLY); ``compare`` puts the view's photo
    on the left.
    """
    from lego.render.rasterize import rasterize
    from lego.scene.loaders import load_scene
    from lego.scene.ply import read_ply

    source = Path(source)
    photo = None
    if source.suffix == ".ply" and source.is_file():
        if view != 0 or compare:
            raise ConfigError(f"{source} is a bare PLY without cameras: --view and --compare do not apply")
        g = read_ply(gaussians or source)
        width, height = size
        if width < 1 or height < 1:
            raise ConfigError(f"image size must be positive, got {width}x{height}")
        viewmat, K = framing_camera(g, width, height)
        bg = background if background is not None else (0.0, 0.0, 0.0)
        info = {"source": str(source), "camera": "automatic framing", "gaussians_path": str(gaussians or source)}
    else:
        record = load_scene(source, downscale=downscale, background=background)
        if gaussians is not None:
            g, g_path = read_ply(gaussians), Path(gaussians)
        elif record.gaussians is not None:
            g, g_path = record.gaussians, record.gaussians_path
        else:
            raise SceneError(
                f"scene {source} has no Gaussians (no gaussians.ply, point_cloud/iteration_*/point_cloud.ply or "
                "ply_file_path); pass a PLY with --gaussians"
            )
        if not 0 <= view < len(record):
            raise ConfigError(f"view {view} is out of range: the scene has {len(record)} views (0..{len(record) - 1})")
        viewmat, K = record.cameras.viewmats[view], record.cameras.Ks[view]
        width, height = record.cameras.size(view)
        bg = record.background
        if compare:
            photo = record.image(view)
        info = {"source": str(source), "view": view, "name": record.cameras.names[view], "format": record.format,
                "gaussians_path": str(g_path)}
    with torch.no_grad():
        out = rasterize(g, viewmat, K, width, height, background=torch.tensor(bg, dtype=g.means.dtype), backend=backend)
    alpha = out.alpha.cpu().numpy()
    picture = colorize_depth(out.depth.cpu().numpy(), alpha) if depth else out.image.cpu().numpy()
    if photo is not None:
        picture = np.concatenate([photo, picture], axis=1)
    h, w = picture.shape[:2]  # the picture's size: with `compare`, photo and render side by side
    info.update(width=w, height=h, gaussians=len(g), mode="depth" if depth else "rgb",
                coverage=round(float((alpha > 0.5).mean()), 4))
    return Preview(to_uint8(picture), info)
