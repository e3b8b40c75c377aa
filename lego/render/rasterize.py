"""`rasterize`: render a Gaussian field into one view, with per-pixel top-K contributions.

The one entry point every stage uses (DESIGN.md, decision 2: two backends, one contract). The
``torch`` backend (`lego.render.torch_rasterizer`) is the reference and runs anywhere; the ``gsplat``
backend (`lego.render.gsplat_backend`) is used only when asked for, or by ``"auto"`` when the
Gaussians are on a CUDA device and gsplat imports. Colours are the 3DGS view-dependent SH colours
(`lego.render.sh`) unless ``colors [N, D]`` gives any per-Gaussian features, which are composited
with the very same weights (the synthetic world renders ground-truth maps that way; the feature
gather of decision 1 is checked against it).

With ``retain_means2d=True`` the render also keeps the projected 2D means of the Gaussians it drew
with their gradient retained: after a loss on the image is backpropagated, `RenderOutput.means2d_grad`
gives the view-space positional gradient that 3DGS adaptive density control thresholds (Kerbl et al.
2023, Sec. 5.2; used by `lego.fit`).

`render_contributions` computes `Contributions` (top-K ids and weights, depth, alpha) for many views
without gradients.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torch import Tensor

from lego.errors import ConfigError, DependencyError
from lego.render.contributions import Contributions
from lego.render.sh import sh_colors
from lego.render.torch_rasterizer import DEFAULT_CHUNK_ELEMENTS, bin_tiles, composite, project_gaussians
from lego.scene.cameras import Cameras
from lego.scene.gaussians import Gaussians

__all__ = ["RenderOutput", "rasterize", "render_contributions", "resolve_backend", "check_backend", "BACKENDS"]

BACKENDS = ("auto", "torch", "gsplat")


@dataclass
class RenderOutput:
    """What `rasterize` returns for one view."""

    image: Tensor  # [H, W, C] composited SH colours (C=3) or given `colors` (C=D), over background
    alpha: Tensor  # [H, W] accumulated opacity 1 - T_final
    depth: Tensor  # [H, W] expected depth sum(w*z)/alpha along camera z, 0 where alpha == 0
    ids: Tensor | None  # [H, W, K] int32 top-K contributor ids (-1 = none), when top_k > 0
    weights: Tensor | None  # [H, W, K] float32 w = alpha*T, heaviest first
    # retain_means2d=True only: the pixel means the backend rendered from (its own layout, grad
    # retained), the ids [M] of the Gaussians it drew, and their rows in means2d.reshape(-1, 2)
    # (None: row m is Gaussian visible[m]).
    means2d: Tensor | None = field(default=None, repr=False)
    visible: Tensor | None = field(default=None, repr=False)
    means2d_rows: Tensor | None = field(default=None, repr=False)

    def means2d_grad(self) -> tuple[Tensor, Tensor]:
        """``(ids [M], grad [M, 2])``: d loss / d (pixel mean) of each drawn Gaussian, after backward."""
        if self.means2d is None or self.visible is None:
            raise ConfigError("this render kept no 2D means: call rasterize(..., retain_means2d=True)")
        if self.means2d.grad is None:
            raise ConfigError("the 2D means have no gradient yet: backpropagate a loss on this render first")
        grad = self.means2d.grad.reshape(-1, 2)
        return self.visible, grad if self.means2d_rows is None else grad[self.means2d_rows]

    def contributions(self) -> Contributions:
        """The top-K contributions of this render (detached, float32, on the CPU)."""
        if self.ids is None or self.weights is None:
            raise ConfigError("this render has no contributions: call rasterize(..., top_k=K) with K > 0")
        return Contributions(
            ids=self.ids.detach().cpu().to(torch.int32),
            weights=self.weights.detach().cpu().float(),
            depth=self.depth.detach().cpu().float(),
            alpha=self.alpha.detach().cpu().float(),
        )


def _gsplat_importable() -> bool:
    from lego.render.gsplat_backend import gsplat_available

    return gsplat_available()


def check_backend(backend: str) -> None:
    """`ConfigError` unless `backend` is one of `BACKENDS`."""
    if backend not in BACKENDS:
        raise ConfigError(f"unknown rasterizer backend {backend!r}; choose one of {', '.join(BACKENDS)}")


def resolve_backend(backend: str, device: torch.device) -> str:
    """The backend that ``backend`` ("auto" | "torch" | "gsplat") means for tensors on `device`."""
    check_backend(backend)
    if backend == "torch":
        return "torch"
    on_cuda = device.type == "cuda" and torch.cuda.is_available()
    if backend == "auto":
        return "gsplat" if on_cuda and _gsplat_importable() else "torch"
    if not on_cuda:
        raise DependencyError(
            "backend='gsplat' needs CUDA and the Gaussians on a CUDA device; use backend='torch' on the CPU"
        )
    if not _gsplat_importable():
        raise DependencyError("backend='gsplat' needs gsplat: pip install 'lego-toolkit[gpu]' (or use backend='torch')")
    return "gsplat"


def _check_inputs(gaussians, viewmat, K, width, height, colors, background, top_k, sh_degree) -> int:
    if not isinstance(gaussians, Gaussians):
        raise ConfigError(f"rasterize expects a Gaussians object, got {type(gaussians).__name__}")
    if not isinstance(viewmat, Tensor) or tuple(viewmat.shape) != (4, 4):
        raise ConfigError(f"viewmat must be a [4, 4] tensor, got {getattr(viewmat, 'shape', type(viewmat).__name__)}")
    if not isinstance(K, Tensor) or tuple(K.shape) != (3, 3):
        raise ConfigError(f"K must be a [3, 3] tensor, got {getattr(K, 'shape', type(K).__name__)}")
    if not (torch.isfinite(viewmat).all() and torch.isfinite(K).all()):
        raise ConfigError("viewmat or K contains NaN or infinity")
    if float(K[0, 0]) <= 0 or float(K[1, 1]) <= 0:
        raise ConfigError(f"focal lengths must be positive, got fx={float(K[0, 0])}, fy={float(K[1, 1])}")
    for name, v in (("width", width), ("height", height)):
        if isinstance(v, bool) or not isinstance(v, int) or v <= 0:
            raise ConfigError(f"{name} must be a positive int, got {v!r}")
    if isinstance(top_k, bool) or not isinstance(top_k, int) or top_k < 0:
        raise ConfigError(f"top_k must be an int >= 0, got {top_k!r}")
    N = len(gaussians)
    if colors is not None and (not isinstance(colors, Tensor) or colors.ndim != 2 or colors.shape[0] != N):
        raise ConfigError(f"colors must be [{N}, D], got {getattr(colors, 'shape', type(colors).__name__)}")
    C = colors.shape[1] if colors is not None else 3
    if background is not None and (not isinstance(background, Tensor) or tuple(background.shape) != (C,)):
        raise ConfigError(f"background must be a [{C}] tensor, got {getattr(background, 'shape', type(background).__name__)}")
    degree = gaussians.sh_degree if sh_degree is None else sh_degree
    if colors is None and not 0 <= degree <= gaussians.sh_degree:
        raise ConfigError(f"sh_degree must be 0..{gaussians.sh_degree} for these Gaussians, got {sh_degree}")
    return degree


def rasterize(
    gaussians: Gaussians,
    viewmat: Tensor,  # [4, 4] world-to-camera, OpenCV
    K: Tensor,  # [3, 3]
    width: int,
    height: int,
    *,
    colors: Tensor | None = None,  # [N, D] per-Gaussian values instead of SH colours
    sh_degree: int | None = None,
    background: Tensor | None = None,  # [C]
    top_k: int = 0,
    backend: str = "auto",
    chunk_elements: int = DEFAULT_CHUNK_ELEMENTS,
    retain_means2d: bool = False,
) -> RenderOutput:
    """Render one view of `gaussians` (3DGS forward model, see `lego.render.torch_rasterizer`).

    Differentiable in the Gaussians' parameters and in `colors` (image, alpha and depth; ids and
    weights are detached). ``sh_degree`` defaults to the field's degree. ``background`` (default
    zeros) is added with the final transmittance. ``chunk_elements`` bounds the size of the torch
    backend's work tensors (memory knob, see `torch_rasterizer`). ``retain_means2d`` keeps the 2D
    means for `RenderOutput.means2d_grad` (the means must require grad).
    """
    degree = _check_inputs(gaussians, viewmat, K, width, height, colors, background, top_k, sh_degree)
    if isinstance(chunk_elements, bool) or not isinstance(chunk_elements, int) or chunk_elements < 1:
        raise ConfigError(f"chunk_elements must be a positive int, got {chunk_elements!r}")
    if retain_means2d and not (torch.is_grad_enabled() and gaussians.means.requires_grad):
        raise ConfigError("retain_means2d=True needs Gaussians whose means require grad, with autograd enabled")
    dev, dtype = gaussians.means.device, gaussians.means.dtype
    viewmat = viewmat.to(device=dev, dtype=dtype)
    K = K.to(device=dev, dtype=dtype)
    C = colors.shape[1] if colors is not None else 3
    bg = torch.zeros(C, dtype=dtype, device=dev) if background is None else background.to(device=dev, dtype=dtype)

    if resolve_backend(backend, dev) == "gsplat":
        from lego.render.gsplat_backend import rasterize_gsplat

        image, alpha, depth, meta = rasterize_gsplat(
            gaussians, viewmat, K, width, height, colors=colors, sh_degree=degree, background=bg
        )
        means2d = visible = None
        if retain_means2d:
            means2d = meta["means2d"]  # [1, N, 2]
            means2d.retain_grad()
            radii = meta["radii"][0].reshape(len(gaussians), -1)  # [N, 1] or [N, 2], by gsplat version
            visible = torch.nonzero((radii > 0).all(-1)).squeeze(1)
        ids = weights = None
        if top_k > 0:  # gsplat has no top-K output: the torch compositor on the same device
            with torch.no_grad():
                none = torch.zeros((len(gaussians), 0), dtype=dtype, device=dev)
                ref = _rasterize_torch(gaussians, viewmat, K, width, height, none, degree, bg[:0], top_k, chunk_elements)
            ids, weights = ref.ids, ref.weights
        return RenderOutput(image, alpha, depth, ids, weights, means2d, visible, visible)
    return _rasterize_torch(gaussians, viewmat, K, width, height, colors, degree, bg, top_k, chunk_elements,
                            retain_means2d)


def _rasterize_torch(gaussians, viewmat, K, width, height, colors, degree, bg, top_k, chunk_elements,
                     retain_means2d=False) -> RenderOutput:
    means = gaussians.means
    proj = project_gaussians(means, gaussians.quats, gaussians.scales, viewmat, K, width, height,
                             opacities=gaussians.opacities)
    if retain_means2d:
        proj.means2d.retain_grad()
    if colors is None:
        R, t = viewmat[:3, :3], viewmat[:3, 3]
        feats = sh_colors(means[proj.ids], gaussians.sh[proj.ids], -(R.T @ t), degree)
    else:
        feats = colors.to(means.dtype)[proj.ids]
    comp = composite(
        proj, bin_tiles(proj, width, height), gaussians.opacities[proj.ids], feats, width, height,
        top_k=top_k, chunk_elements=chunk_elements,
    )
    alpha = comp.weight
    image = comp.color + (1.0 - alpha)[..., None] * bg
    depth = torch.where(alpha > 0, comp.depth_sum / alpha.clamp_min(1e-12), torch.zeros_like(alpha))
    ids = weights = None
    if top_k > 0:
        lookup = torch.cat([proj.ids, proj.ids.new_full((1,), -1)])  # index -1 (no contributor) -> -1
        ids = lookup[comp.top_ids].to(torch.int32)
        weights = comp.top_weights.float()
    if retain_means2d:
        return RenderOutput(image, alpha, depth, ids, weights, proj.means2d, proj.ids)
    return RenderOutput(image, alpha, depth, ids, weights)


def render_contributions(
    gaussians: Gaussians,
    cameras: Cameras,
    top_k: int = 16,
    views: list[int] | None = None,
    quiet: bool = False,
    *,
    backend: str = "auto",
) -> list[Contributions]:
    """Top-K contributions (ids, weights, depth, alpha) of every view in `views` (default: all)."""
    if isinstance(top_k, bool) or not isinstance(top_k, int) or top_k < 1:
        raise ConfigError(f"top_k must be an int >= 1, got {top_k!r}")
    views = list(range(len(cameras))) if views is None else list(views)
    for v in views:
        if not 0 <= v < len(cameras):
            raise ConfigError(f"view {v} is out of range: the cameras hold {len(cameras)} views")
    from rich.progress import Progress

    no_colors = torch.zeros((len(gaussians), 0), dtype=gaussians.means.dtype, device=gaussians.means.device)
    out: list[Contributions] = []
    with torch.no_grad(), Progress(disable=quiet, transient=True, console=_stderr_console()) as progress:
        task = progress.add_task("rendering contributions", total=len(views))
        for v in views:
            w, h = cameras.size(v)
            r = rasterize(
                gaussians, cameras.viewmats[v], cameras.Ks[v], w, h, colors=no_colors, top_k=top_k, backend=backend
            )
            out.append(r.contributions())
            progress.advance(task)
    return out


def _stderr_console():
    from rich.console import Console

    return Console(stderr=True)
