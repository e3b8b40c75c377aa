"""The gsplat backend (CUDA): the same forward model as the torch reference, much faster on a GPU.

Assumptions: gsplat (>= 1.4, ``pip install 'lego-toolkit[gpu]'``) is imported lazily, only inside
`rasterize_gsplat`, and only after CUDA is known to be available: importing it on a CPU machine may
start a JIT compile of its CUDA kernels. `gsplat_available` checks that the package is installed
without importing it. gsplat is called in "classic" mode with the same near plane (0.01), low-pass
(0.3) and tile size (16) as `lego.render.torch_rasterizer`, and ``render_mode="RGB+ED"`` (expected
depth normalised by alpha, the same definition as the torch backend); its ``meta`` dict (projected
``means2d [1, N, 2]``, ``radii``, ...) is returned too, for the positional gradient of
`lego.render.rasterize` (``retain_means2d``). gsplat has no per-pixel top-K
output; `lego.render.rasterize` computes the contributions with the torch compositor on the same
CUDA device when ``top_k > 0``.
"""

from __future__ import annotations

import importlib.util

import torch
from torch import Tensor

from lego.errors import DependencyError
from lego.render.torch_rasterizer import EPS_2D, NEAR_PLANE, TILE_SIZE
from lego.scene.gaussians import Gaussians

__all__ = ["gsplat_available", "rasterize_gsplat"]


def gsplat_available() -> bool:
    """True when CUDA is available and the gsplat package is installed (checked without importing it)."""
    return torch.cuda.is_available() and importlib.util.find_spec("gsplat") is not None


def rasterize_gsplat(
    gaussians: Gaussians,
    viewmat: Tensor,  # [4, 4] world-to-camera, OpenCV
    K: Tensor,  # [3, 3]
    width: int,
    height: int,
    *,
    colors: Tensor | None,  # [N, D] or None for SH colours
    sh_degree: int,
    background: Tensor,  # [C]
) -> tuple[Tensor, Tensor, Tensor, dict]:
    """Render with ``gsplat.rasterization``: (image ``[H, W, C]``, alpha ``[H, W]``, depth ``[H, W]``, meta)."""
    if not gsplat_available():
        raise DependencyError("the gsplat backend needs CUDA and gsplat (pip install 'lego-toolkit[gpu]')")
    try:
        import gsplat
    except ImportError as exc:
        raise DependencyError(f"gsplat is installed but does not import: {exc}") from None

    if colors is None:
        feats, degree = gaussians.sh[:, : (sh_degree + 1) ** 2], sh_degree
    else:
        feats, degree = colors, None
    render, alphas, meta = gsplat.rasterization(
        gaussians.means, gaussians.quats, gaussians.scales, gaussians.opacities, feats,
        viewmat[None], K[None], width, height,
        near_plane=NEAR_PLANE, eps2d=EPS_2D, sh_degree=degree, packed=False, tile_size=TILE_SIZE,
        backgrounds=background[None], render_mode="RGB+ED", rasterize_mode="classic",
    )
    return render[0, ..., :-1], alphas[0, ..., 0], render[0, ..., -1], meta
