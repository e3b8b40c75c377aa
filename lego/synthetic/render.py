"""Rendering a synthetic world with the project's rasterizer: RGB, depth, contributions, GT maps.

Each view is rasterised once (`lego.render.rasterize.rasterize` with ``top_k``): the SH colours
over the preset's background, the expected depth, alpha and the top-K contributions. The per-pixel
ground-truth node ids at every tree depth are derived from those same contributions, not from a
second render: at each depth, from the object level down, the pixel takes the node with the largest
summed compositing weight among its top-K contributors, counting only contributors inside the node
chosen one depth above (a top-down, nested vote). Why this and not one-hot ``colors=`` renders:
one-hot maps need one channel per node (hundreds) per view, while the top-K weights are already
there and are exactly what the trainer lifts masks with; the nested vote keeps every depth's map a
refinement of the one above (a pixel's nodes always form a root-to-leaf path), which a separate
argmax per depth would not guarantee at part boundaries. A pixel is background (-1 at every depth)
when its alpha is below ``ALPHA_FOREGROUND``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from lego.errors import ConfigError
from lego.render.contributions import Contributions
from lego.synthetic.groundtruth import BACKGROUND
from lego.synthetic.world import World

__all__ = ["ViewRender", "render_world", "gt_maps_from_contributions", "ALPHA_FOREGROUND", "TOP_K"]

ALPHA_FOREGROUND = 0.5  # pixels with less accumulated opacity are background in the GT maps
TOP_K = 16  # contributors kept per pixel


@dataclass
class ViewRender:
    """One rendered view of a synthetic world."""

    image: np.ndarray  # [H, W, 3] float32 0..1, composited over the preset's background
    contributions: Contributions  # ids / weights [H, W, K], depth / alpha [H, W]
    maps: np.ndarray  # [D+1, H, W] int32 ground-truth node ids per depth, -1 = background

    @property
    def depth(self) -> np.ndarray:  # [H, W] float32 expected depth along camera z, 0 where alpha == 0
        return self.contributions.depth.numpy()


def gt_maps_from_contributions(ids: np.ndarray, weights: np.ndarray, alpha: np.ndarray, path: np.ndarray,
                               alpha_min: float = ALPHA_FOREGROUND) -> np.ndarray:
    """Per-pixel GT node ids at every depth by the nested top-down vote (module docstring).

    ids ``[H, W, K]`` (-1 = none), weights ``[H, W, K]``, alpha ``[H, W]``; path ``[N, D+1]``: the
    node of every Gaussian at every depth. Returns ``[D+1, H, W]`` int32, -1 on the background.
    """
    H, W, K = ids.shape
    D1 = path.shape[1]
    valid = ids >= 0
    nodes = path[np.where(valid, ids, 0)]  # [H, W, K, D+1]
    w = np.where(valid, weights, 0.0).astype(np.float64)
    fg = (alpha >= alpha_min) & valid.any(-1)
    out = np.full((D1, H, W), BACKGROUND, dtype=np.int32)
    out[0][fg] = 0
    keep = valid.copy()
    for d in range(1, D1):
        nd = nodes[..., d]
        wk = np.where(keep, w, 0.0)
        score = ((nd[..., :, None] == nd[..., None, :]) * wk[..., None, :]).sum(-1)  # [H, W, K]
        score = np.where(keep, score, -1.0)
        win = np.take_along_axis(nd, score.argmax(-1)[..., None], -1)[..., 0]
        out[d] = np.where(fg, win, BACKGROUND)
        keep &= nd == win[..., None]
    return out


def render_world(world: World, views: list[int] | None = None, top_k: int = TOP_K, quiet: bool = False,
                 backend: str = "auto") -> list[ViewRender]:
    """Render `views` (default: all) of `world`: image, contributions and GT maps per view."""
    from rich.console import Console
    from rich.progress import Progress

    from lego.render.rasterize import rasterize

    if isinstance(top_k, bool) or not isinstance(top_k, int) or top_k < 1:
        raise ConfigError(f"top_k must be an int >= 1, got {top_k!r}")
    cams = world.cameras
    views = list(range(len(cams))) if views is None else list(views)
    bg = torch.tensor(world.preset.background, dtype=torch.float32)
    path = world.truth.gaussian_ids
    out = []
    with torch.no_grad(), Progress(disable=quiet, transient=True, console=Console(stderr=True)) as progress:
        task = progress.add_task(f"rendering {len(views)} views", total=len(views))
        for v in views:
            w, h = cams.size(v)
            r = rasterize(world.gaussians, cams.viewmats[v], cams.Ks[v], w, h, background=bg, top_k=top_k,
                          backend=backend)
            c = r.contributions()
            maps = gt_maps_from_contributions(c.ids.numpy(), c.weights.numpy(), c.alpha.numpy(), path)
            out.append(ViewRender(r.image.detach().cpu().clamp(0, 1).numpy().astype(np.float32), c, maps))
            progress.advance(task)
    return out
