"""Pictures for people checking their data (`lego render`): one view of a scene or of a bare PLY.

`render_preview` renders view ``v`` of a loaded scene with its Gaussians (or a PLY given instead),
as RGB or as coloured depth, optionally beside the view's photo.

A bare PLY comes without cameras: its view is one of the camera rig `lego.scene.rig` makes from the
field (an orbit around it or inside-out from its centre, detected unless ``cameras`` says which, or
the cameras of a transforms.json), optionally moved to ``eye`` and/or turned to ``target``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from lego.errors import ConfigError, SceneError

__all__ = ["colorize_depth", "to_uint8", "Preview", "render_preview"]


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
    cameras: str = "auto",
    n_views: int = 24,
    eye: tuple[float, float, float] | None = None,
    target: tuple[float, float, float] | None = None,
) -> Preview:
    """Render view `view` of the scene at `source`, or of a bare Gaussian PLY's camera rig (see the
    module docstring).

    ``gaussians`` replaces the scene's own field; ``size`` (w, h), ``cameras`` (auto | orbit | inside
    | a transforms.json), ``n_views``, ``eye`` and ``target`` apply to a bare PLY only;
    ``background`` defaults to the scene's (black for a bare PLY); ``compare`` puts the view's photo
    on the left.
    """
    from lego.render.rasterize import rasterize
    from lego.scene.loaders import load_scene
    from lego.scene.ply import read_ply

    source = Path(source)
    photo = None
    if source.suffix == ".ply" and source.is_file():
        from lego.scene.rig import aim, field_frame, rig_cameras

        if compare:
            raise ConfigError(f"{source} is a bare PLY without photos: --compare does not apply")
        g = read_ply(gaussians or source)
        rig, how = rig_cameras(g, cameras, n_views=n_views, size=size)
        if not 0 <= view < len(rig):
            raise ConfigError(f"view {view} is out of range: the camera rig has {len(rig)} views (0..{len(rig) - 1})")
        viewmat, K = rig.viewmats[view], rig.Ks[view]
        width, height = rig.size(view)
        if eye is not None or target is not None:
            frame = field_frame(g)
            viewmat = aim(viewmat, frame.up, eye=None if eye is None else torch.tensor(eye),
                          target=None if target is None else torch.tensor(target), center=frame.center)
        bg = background if background is not None else (0.0, 0.0, 0.0)
        info = {"source": str(source), "view": view, "cameras": how, "gaussians_path": str(gaussians or source)}
    else:
        if cameras != "auto" or eye is not None or target is not None:
            raise ConfigError(f"{source} is a scene with its own cameras: --cameras, --from and --look-at apply to a "
                              "bare PLY")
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
