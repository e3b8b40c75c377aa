"""Rendering of Gaussian fields: the CPU reference rasterizer, the gsplat backend, contributions.

`rasterize` renders one view (RGB or any per-Gaussian features, alpha, expected depth, top-K
contributions); `render_contributions` does it for many views; `gather_features` renders features
from stored contributions without rasterising (DESIGN.md, decision 1); `render_preview` makes the
pictures of `lego render`.
"""

from lego.render.contributions import Contributions, gather_features
from lego.render.rasterize import BACKENDS, RenderOutput, rasterize, render_contributions, resolve_backend
from lego.render.preview import Preview, render_preview
from lego.render.sh import eval_sh, sh_colors

__all__ = [
    "Contributions", "gather_features", "RenderOutput", "rasterize", "render_contributions",
    "resolve_backend", "BACKENDS", "eval_sh", "sh_colors", "Preview", "render_preview",
]
