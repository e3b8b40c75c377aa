"""Training an RGB 3D Gaussian Splatting field from a scene's photos (Kerbl et al. 2023).

`fit_gaussians(record, config)` optimises a Gaussian field against the training views of a
`SceneRecord` with the differentiable rasterizer of `lego.render.rasterize`, following the paper's
Sec. 5 and 6 (the equations cited beside each piece):

- Parameters (Sec. 5.1): means, unnormalised quaternions, log scales, logit opacities and SH
  coefficients are optimised raw; every step builds the activated `Gaussians` from them
  (normalised quaternion, exp, sigmoid), so the field written at the end is an INRIA PLY as any.
- Loss (Eq. 7): ``(1 - lambda) L1 + lambda D-SSIM`` with lambda = 0.2, D-SSIM taken as
  ``1 - SSIM`` as the reference implementation does; SSIM (Wang et al. 2004) with an 11x11 Gaussian
  window, sigma 1.5, C1 = 0.01^2, C2 = 0.03^2 (`ssim`).
- Optimiser (Sec. 6.1 and the reference implementation's defaults): Adam (eps 1e-15) with one
  learning rate per parameter: positions 1.6e-4 x scene extent decaying exponentially to
  1.6e-6 x extent over the run, SH DC 2.5e-3, higher SH bands 2.5e-3 / 20, opacity 0.05,
  scaling 5e-3, rotation 1e-3. The scene extent is 1.1 x the largest distance of a camera centre
  from their mean (the reference's camera "radius"). One random view per step (a shuffled pass over
  the views, reshuffled when it runs out).
- SH warm-up (Sec. 6.1): the first 1000 iterations render degree 0 only; one band is added every
  ``sh_every`` iterations up to ``sh_degree``.
- Adaptive density control (Sec. 5.2): from ``densify_from`` to ``densify_until``, every
  ``densify_every`` iterations, the Gaussians whose view-space positional gradient (the norm of
  d loss / d 2D mean in normalised device coordinates, averaged over the views that drew them)
  exceeds ``grad_threshold`` = 0.0002 are densified: small ones (largest scale <= ``percent_dense``
  x extent) are cloned, large ones are split into two samples of their own distribution with
  scales divided by 1.6. Then Gaussians with opacity < 0.005 are pruned, and, after the first
  opacity reset, those larger than 0.1 x extent in world space. Every ``opacity_reset_every`` =
  3000 iterations (while densifying) opacities are clamped to at most 0.01. The Adam moments of
  cloned/split Gaussians start at zero and those of reset opacities are zeroed, as in the reference.
- Background: ``"auto"`` renders over a random colour each step for opaque photos (which pushes
  the field to cover every pixel) and over the scene's own background for RGBA images (the paper's
  synthetic-scene protocol); ``"random"`` always draws a random colour (transparent target pixels
  are composited over the same colour, so the field learns the images' alpha); ``"scene"`` always
  uses the record's background. Reported loss and PSNR use the record's background.
- Evaluation (not in the paper's training loop): views 0, ``holdout``, 2 ``holdout``, ... (every 8th
  by default, the 3DGS convention for scenes without a test split) are held out of training;
  ``eval_views`` of them, evenly spaced, are rendered every ``eval_every`` iterations (the PSNR curve)
  and at the end, and every training view only with ``eval_train``. ``max_seconds`` stops the
  optimisation early (the learning-rate and densification schedule stays that of ``iterations``).
  The images of the training and evaluated views are read once and kept as tensors.
- Initialisation (Sec. 5.1): the record's COLMAP (or point-cloud PLY) ``points`` when present,
  coloured by them; otherwise ``init_points`` uniformly random points, grey, drawn in the box of
  the camera centres padded by the scene extent on every side and kept only where at least
  ``init_min_views`` of the cameras see them (in front of the camera, inside its image): the
  generic form of the paper's random cube around a synthetic object. Scales start isotropic at the
  root mean square distance to the 3 nearest neighbours, opacities at 0.1, quaternions at identity.

Deviations from the paper's defaults, all for a CPU budget (`bench/bench_fit.py` measures the
torch backend's seconds per iteration and the held-out PSNR curve): ``iterations`` 3000 instead of 30,000
(``densify_until`` defaults to half the run, as the paper's 15,000 of 30,000, and the position
learning rate decays over the run); ``max_gaussians`` 50,000 caps densification (the highest
gradients win when the cap binds; the paper has no cap); ``init_points`` 10,000 random points
instead of 100,000; the image ``downscale`` of the CLI is chosen so the long side is at most 320 px
(the paper trains at full resolution, up to 1.6k px); pruning by screen-space size (the reference's
20 px rule) is not done, only the world-space rule. A GPU user gets gsplat through ``backend``
("auto" picks it for CUDA tensors when installed) and should raise the settings back to the paper's.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, replace

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from lego.config import FitConfig
from lego.errors import ConfigError, SceneError
from lego.render.rasterize import RenderOutput, rasterize, resolve_backend
from lego.scene.gaussians import quat_to_rotmat
from lego.scene.cameras import Cameras
from lego.scene.gaussians import Gaussians, rgb_to_sh_dc
from lego.scene.record import SceneRecord

__all__ = [
    "FitReport", "fit_gaussians", "ssim", "photometric_loss", "psnr", "evaluate_views", "split_views", "sample_views",
    "scene_extent", "auto_downscale", "downscaled_record", "initial_gaussians", "random_points",
    "raw_parameters", "activate", "make_optimizer", "new_stats", "accumulate_grad", "densify", "prune",
    "reset_opacity",
]

_ADAM_EPS = 1e-15  # the reference implementation's Adam epsilon


@dataclass
class FitReport:
    """What `fit_gaussians` did."""

    iterations: int  # optimisation steps run (fewer than asked when max_seconds stopped the run)
    views: int  # training views
    held_out: int  # views held out of training (FitConfig.holdout)
    image_size: tuple[int, int]  # (width, height) of the first training view
    init: str  # "points" | "random" | "given"
    initial_gaussians: int
    gaussians: int  # in the fitted field
    eval_views: list[int]  # the held-out views evaluated (FitConfig.eval_views of them)
    eval_loss: float | None  # Eq. 7 loss of the fitted field, mean over eval_views (scene background)
    eval_psnr: float | None  # dB, mean over eval_views (scene background); None without eval_views
    train_loss: float | None  # the same over every training view, with FitConfig.eval_train only
    train_psnr: float | None
    curve: list[dict]  # every eval_every iterations: iteration, train_seconds, gaussians, eval_loss, eval_psnr
    seconds: float  # in all: initialisation, optimisation (image reads included) and evaluations
    train_seconds: float  # the optimisation loop alone (evaluations during it excluded)
    eval_seconds: float  # rendering the evaluated views, during the run and at the end
    backend: str  # the rasterizer backend that ran
    stopped: str  # "iterations" (all run) | "max_seconds" (the time budget ran out first)

    def to_json(self) -> dict:
        out = asdict(self)
        out["image_size"] = list(self.image_size)
        out["seconds_per_iteration"] = self.train_seconds / max(self.iterations, 1)
        return out


# --- image losses ----------------------------------------------------------------------------------------


def _gaussian_window(size: int, sigma: float, dtype: torch.dtype, device: torch.device) -> Tensor:
    """Normalised 2D Gaussian window ``[size, size]``."""
    x = torch.arange(size, dtype=dtype, device=device) - (size - 1) / 2
    g = torch.exp(-(x * x) / (2 * sigma * sigma))
    g = g / g.sum()
    return g[:, None] * g[None, :]


def ssim(x: Tensor, y: Tensor, window: int = 11, sigma: float = 1.5) -> Tensor:
    """Mean SSIM (Wang et al. 2004) of two images ``[H, W, C]`` in 0..1 (a scalar tensor).

    Local statistics under an ``window x window`` Gaussian window (sigma 1.5), zero padded to the
    image size, constants C1 = 0.01^2 and C2 = 0.03^2 (dynamic range 1), averaged over pixels and
    channels: the SSIM of the 3DGS reference implementation.
    """
    if x.shape != y.shape or x.ndim != 3:
        raise ConfigError(f"ssim needs two images of the same shape [H, W, C], got {tuple(x.shape)} and {tuple(y.shape)}")
    C = x.shape[-1]
    w = _gaussian_window(window, sigma, x.dtype, x.device).expand(C, 1, window, window)
    a, b = x.permute(2, 0, 1)[None], y.permute(2, 0, 1)[None]  # [1, C, H, W]

    def blur(t: Tensor) -> Tensor:
        return F.conv2d(t, w, padding=window // 2, groups=C)

    mu_a, mu_b = blur(a), blur(b)
    var_a = blur(a * a) - mu_a * mu_a
    var_b = blur(b * b) - mu_b * mu_b
    cov = blur(a * b) - mu_a * mu_b
    c1, c2 = 0.01**2, 0.03**2
    s = ((2 * mu_a * mu_b + c1) * (2 * cov + c2)) / ((mu_a * mu_a + mu_b * mu_b + c1) * (var_a + var_b + c2))
    return s.mean()


def photometric_loss(render: Tensor, target: Tensor, lambda_dssim: float = 0.2) -> Tensor:
    """Eq. 7: ``(1 - lambda) L1 + lambda (1 - SSIM)`` of two images ``[H, W, 3]``."""
    l1 = (render - target).abs().mean()
    return (1.0 - lambda_dssim) * l1 + lambda_dssim * (1.0 - ssim(render, target))


def psnr(render: Tensor, target: Tensor) -> float:
    """Peak signal-to-noise ratio in dB of two images in 0..1."""
    mse = float(((render - target) ** 2).mean())
    return float("inf") if mse == 0 else -10.0 * math.log10(mse)


# --- scene geometry and initialisation ------------------------------------------------------------------


def scene_extent(cameras: Cameras) -> float:
    """1.1 x the largest distance of a camera centre from the centres' mean (1.0 for a single camera)."""
    c = cameras.centers.double()
    radius = float((c - c.mean(0)).norm(dim=-1).max())
    return 1.1 * radius if radius > 0 else 1.0


def auto_downscale(cameras: Cameras, long_side: int = 320) -> int:
    """The smallest integer factor that brings every view's long side to at most `long_side` px."""
    if isinstance(long_side, bool) or not isinstance(long_side, int) or long_side < 1:
        raise ConfigError(f"long_side must be a positive int, got {long_side!r}")
    longest = int(torch.maximum(cameras.widths, cameras.heights).max())
    return max(1, math.ceil(longest / long_side))


def downscaled_record(record: SceneRecord, factor: int) -> SceneRecord:
    """`record` with its images and cameras downscaled by a further integer `factor`.

    The same as loading the scene with ``downscale = record.downscale * factor`` (`load_scene`
    divides the cameras the same way and images are resized on read), without reading it again.
    """
    if isinstance(factor, bool) or not isinstance(factor, int) or factor < 1:
        raise ConfigError(f"downscale must be an int >= 1, got {factor!r}")
    if factor == 1:
        return record
    cams = record.cameras.downscaled(factor)
    if int(cams.widths.min()) < 1 or int(cams.heights.min()) < 1:
        raise ConfigError(f"downscale {factor * record.downscale} leaves images of zero size")
    return replace(record, cameras=cams, downscale=record.downscale * factor)


def _seen_share(points: Tensor, cameras: Cameras) -> Tensor:
    """Share ``[P]`` of the cameras that see each point ``[P, 3]`` (in front, inside the image)."""
    R, t = cameras.viewmats[:, :3, :3], cameras.viewmats[:, :3, 3]  # [V, 3, 3], [V, 3]
    cam = torch.einsum("vij,pj->vpi", R, points) + t[:, None]  # [V, P, 3]
    z = cam[..., 2]
    uv = torch.einsum("vij,vpj->vpi", cameras.Ks[:, :2], cam) / z.clamp_min(1e-9)[..., None]  # [V, P, 2]
    inside = (z > 0) & (uv[..., 0] >= 0) & (uv[..., 1] >= 0)
    inside &= (uv[..., 0] < cameras.widths[:, None]) & (uv[..., 1] < cameras.heights[:, None])
    return inside.float().mean(0)


def random_points(cameras: Cameras, n: int, min_views: float, generator: torch.Generator) -> Tensor:
    """Up to `n` points ``[P, 3]`` uniform in the camera centres' box padded by the scene extent,
    kept where at least `min_views` of the cameras see them (rejection sampling, at most 100 rounds)."""
    centres = cameras.centers
    pad = scene_extent(cameras)
    lo, hi = centres.min(0).values - pad, centres.max(0).values + pad
    batch = max(4096, 2**22 // max(len(cameras), 1))  # candidates per round, [V, batch, 3] work tensors
    found: list[Tensor] = []
    total = 0
    for _ in range(100):
        cand = lo + (hi - lo) * torch.rand(batch, 3, generator=generator)
        keep = cand[_seen_share(cand, cameras) >= min_views]
        found.append(keep)
        total += len(keep)
        if total >= n:
            break
    points = torch.cat(found)[:n]
    if len(points) == 0:
        raise SceneError(f"no random initial point is seen by {min_views:.0%} of the {len(cameras)} cameras; "
                         "lower init_min_views or give the scene a point cloud (COLMAP points3D)")
    return points


def _knn_scales(points: Tensor) -> Tensor:
    """Isotropic initial scale ``[P]``: RMS distance to the 3 nearest other points (Sec. 5.1)."""
    from scipy.spatial import cKDTree

    xyz = points.double().numpy()
    k = min(4, len(xyz))
    if k < 2:
        return torch.full((len(xyz),), 0.01, dtype=points.dtype)
    dist, _ = cKDTree(xyz).query(xyz, k=k)
    rms = np.sqrt(((dist[:, 1:] ** 2).mean(1)).clip(1e-7))  # the reference's floor on the squared distance
    return torch.from_numpy(rms).to(points.dtype)


def initial_gaussians(record: SceneRecord, config: FitConfig, generator: torch.Generator) -> tuple[Gaussians, str]:
    """The starting field and how it was made ("points" | "random"), see the module docstring."""
    if record.points is not None and len(record.points.xyz) > 0:
        xyz = torch.from_numpy(record.points.xyz).float()
        rgb = torch.from_numpy(record.points.rgb).float().clamp(0, 1)
        if len(xyz) > config.max_gaussians:
            pick = torch.randperm(len(xyz), generator=generator)[: config.max_gaussians]
            xyz, rgb = xyz[pick], rgb[pick]
        how = "points"
    else:
        xyz = random_points(record.cameras, min(config.init_points, config.max_gaussians), config.init_min_views,
                            generator)
        rgb = torch.full_like(xyz, 0.5)
        how = "random"
    n = len(xyz)
    sh = torch.zeros(n, (config.sh_degree + 1) ** 2, 3)
    sh[:, 0] = rgb_to_sh_dc(rgb)
    quats = torch.zeros(n, 4)
    quats[:, 0] = 1.0
    g = Gaussians(xyz, quats, _knn_scales(xyz)[:, None].expand(n, 3).contiguous(),
                  torch.full((n,), config.init_opacity), sh)
    return g, how


# --- parameters and optimiser ---------------------------------------------------------------------------

_PARAMS = ("means", "quats", "log_scales", "logit_opacities", "sh_dc", "sh_rest")


def raw_parameters(g: Gaussians) -> dict[str, Tensor]:
    """The optimised (pre-activation) parameters of a field, as leaf tensors that require grad::

        means [N, 3], quats [N, 4] (unnormalised), log_scales [N, 3], logit_opacities [N],
        sh_dc [N, 1, 3], sh_rest [N, K - 1, 3]
    """
    eps = 1e-6
    o = g.opacities.detach().double().clamp(eps, 1 - eps)
    values = {
        "means": g.means, "quats": g.quats, "log_scales": torch.log(g.scales.detach()),
        "logit_opacities": torch.log(o / (1 - o)).to(g.opacities.dtype),
        "sh_dc": g.sh[:, :1], "sh_rest": g.sh[:, 1:],
    }
    return {k: v.detach().clone().contiguous().requires_grad_(True) for k, v in values.items()}


def activate(params: dict[str, Tensor]) -> Gaussians:
    """The activated field (normalised quaternions, exp scales, sigmoid opacities) of `raw_parameters`."""
    q = params["quats"]
    return Gaussians(
        params["means"], q / q.norm(dim=-1, keepdim=True).clamp_min(1e-12), torch.exp(params["log_scales"]),
        torch.sigmoid(params["logit_opacities"]), torch.cat([params["sh_dc"], params["sh_rest"]], dim=1),
    )


def make_optimizer(params: dict[str, Tensor], config: FitConfig, extent: float) -> torch.optim.Adam:
    """Adam with one group per parameter, named, at the paper's learning rates (Sec. 6.1)."""
    lrs = {"means": config.lr_means * extent, "quats": config.lr_quats, "log_scales": config.lr_scales,
           "logit_opacities": config.lr_opacity, "sh_dc": config.lr_sh_dc, "sh_rest": config.lr_sh_rest}
    return torch.optim.Adam([{"params": [params[k]], "lr": lrs[k], "name": k} for k in _PARAMS], eps=_ADAM_EPS)


def _means_lr(step: int, config: FitConfig, extent: float) -> float:
    """Exponential decay from lr_means to lr_means_final (x extent) over iterations 1..iterations."""
    t = 0.0 if config.iterations <= 1 else (step - 1) / (config.iterations - 1)
    return extent * math.exp((1 - t) * math.log(config.lr_means) + t * math.log(config.lr_means_final))


def _edit(params: dict[str, Tensor], optimizer: torch.optim.Adam, stats: dict[str, Tensor],
          keep: Tensor | None = None, append: dict[str, Tensor] | None = None) -> None:
    """Replace every parameter by ``cat(p[keep], append[name])``, in the optimiser (the Adam moments
    follow their rows; appended rows start at zero) and in the gradient statistics (zeroed)."""

    def rows(t: Tensor, new: Tensor) -> Tensor:
        t = t if keep is None else t[keep]
        return t if append is None else torch.cat([t, new])

    for group in optimizer.param_groups:
        name, old = group["name"], group["params"][0]
        new_rows = append[name] if append is not None else None
        state = optimizer.state.pop(old, None)
        p = rows(old.detach(), new_rows).requires_grad_(True)
        if state is not None:
            for key in ("exp_avg", "exp_avg_sq"):
                state[key] = rows(state[key], None if new_rows is None else torch.zeros_like(new_rows))
            optimizer.state[p] = state
        group["params"][0] = p
        params[name] = p
    n = len(params["means"])
    stats.update(new_stats(n, params["means"].device))


def new_stats(n: int, device: torch.device | str = "cpu") -> dict[str, Tensor]:
    """Zeroed densification statistics: summed NDC gradient norms ``grad2d [N]``, views ``count [N]``."""
    return {"grad2d": torch.zeros(n, device=device), "count": torch.zeros(n, device=device)}


def accumulate_grad(stats: dict[str, Tensor], render: RenderOutput, width: int, height: int) -> None:
    """Add one view's view-space positional gradient norms (NDC units, Sec. 5.2) to `stats`.

    The rasterizer's gradient is per pixel; NDC spans ``width / 2`` pixels per unit in x (``height /
    2`` in y), so d loss / d ndc = d loss / d pixel x (width / 2, height / 2), as the reference
    renderer computes it.
    """
    ids, grad = render.means2d_grad()  # [M], [M, 2]
    scale = torch.tensor([width / 2, height / 2], dtype=grad.dtype, device=grad.device)
    stats["grad2d"].index_add_(0, ids, (grad * scale).norm(dim=-1).to(stats["grad2d"].dtype))
    stats["count"].index_add_(0, ids, torch.ones(len(ids), dtype=stats["count"].dtype, device=ids.device))


def _split_samples(params: dict[str, Tensor], idx: Tensor, split_scale: float,
                   generator: torch.Generator) -> dict[str, Tensor]:
    """Two children of each Gaussian at `idx` ``[S]``: means drawn from its distribution, scales
    divided by `split_scale`, everything else copied (``2S`` rows per parameter)."""
    with torch.no_grad():
        scales = torch.exp(params["log_scales"][idx])  # [S, 3]
        R = quat_to_rotmat(params["quats"][idx])  # [S, 3, 3]
        noise = torch.randn(2, len(idx), 3, generator=generator).to(scales) * scales  # [2, S, 3]
        means = (params["means"][idx] + torch.einsum("sij,ksj->ksi", R, noise)).reshape(-1, 3)
        out = {k: params[k][idx].detach().repeat(2, *([1] * (params[k].ndim - 1))) for k in _PARAMS}
        out["means"] = means
        out["log_scales"] = out["log_scales"] - math.log(split_scale)
    return out


def densify(params: dict[str, Tensor], optimizer: torch.optim.Adam, stats: dict[str, Tensor], extent: float,
            config: FitConfig, generator: torch.Generator) -> tuple[int, int]:
    """Clone and split the Gaussians whose mean NDC gradient reaches ``grad_threshold`` (Sec. 5.2).

    Small Gaussians (largest scale <= percent_dense x extent) are cloned (a copy is appended), large
    ones are replaced by two `_split_samples`. When that would exceed ``max_gaussians`` only the
    highest gradients are densified. Returns (cloned, split); the statistics are reset.
    """
    with torch.no_grad():
        n = len(params["means"])
        grad = stats["grad2d"] / stats["count"].clamp_min(1)  # [N]
        chosen = torch.nonzero(grad >= config.grad_threshold).squeeze(1)
        budget = max(config.max_gaussians - n, 0)  # a clone or a split adds one Gaussian each
        if len(chosen) > budget:
            chosen = chosen[torch.argsort(grad[chosen], descending=True)[:budget]]
        large = torch.exp(params["log_scales"][chosen]).max(-1).values > config.percent_dense * extent
        clone, split = chosen[~large], chosen[large]
        children = _split_samples(params, split, config.split_scale, generator)
        append = {k: torch.cat([params[k][clone].detach(), children[k]]) for k in _PARAMS}
        keep = torch.ones(n, dtype=torch.bool, device=params["means"].device)
        keep[split] = False
    _edit(params, optimizer, stats, keep=keep, append=append)
    return len(clone), len(split)


def prune(params: dict[str, Tensor], optimizer: torch.optim.Adam, stats: dict[str, Tensor], extent: float,
          config: FitConfig, prune_large: bool) -> int:
    """Remove Gaussians with opacity < ``prune_opacity`` and, when `prune_large`, those whose
    largest scale exceeds ``prune_scale`` x extent (Sec. 5.2). A field is never pruned to nothing.
    Returns how many were removed."""
    with torch.no_grad():
        drop = torch.sigmoid(params["logit_opacities"]) < config.prune_opacity
        if prune_large:
            drop |= torch.exp(params["log_scales"]).max(-1).values > config.prune_scale * extent
        removed = int(drop.sum())
    if removed == 0 or removed == len(drop):
        return 0
    _edit(params, optimizer, stats, keep=~drop)
    return removed


def reset_opacity(params: dict[str, Tensor], optimizer: torch.optim.Adam, config: FitConfig) -> None:
    """Clamp every opacity to at most ``reset_opacity_to`` and zero its Adam moments (Sec. 5.2)."""
    with torch.no_grad():
        p = params["logit_opacities"]
        cap = math.log(config.reset_opacity_to / (1 - config.reset_opacity_to))
        p.clamp_(max=cap)
        state = optimizer.state.get(p)
        if state:
            state["exp_avg"].zero_()
            state["exp_avg_sq"].zero_()


# --- training -------------------------------------------------------------------------------------------


@dataclass
class _Target:
    """One training view's photo, split so it can be composited over any background."""

    premultiplied: Tensor  # [H, W, 3] colour x alpha
    alpha: Tensor  # [H, W, 1]
    opaque: bool  # alpha is 1 everywhere (a photo rather than an RGBA render)

    def over(self, background: Tensor) -> Tensor:  # [3] -> [H, W, 3]
        return self.premultiplied + (1.0 - self.alpha) * background


def _load_target(record: SceneRecord, v: int, device: torch.device) -> _Target:
    """View v's premultiplied colour and alpha (`SceneRecord.image_alpha`)."""
    rgba = torch.from_numpy(record.image_alpha(v)).to(device)
    alpha = rgba[..., 3:]
    return _Target(rgba[..., :3], alpha, bool((alpha == 1).all()))


def split_views(n: int, holdout: int) -> tuple[list[int], list[int]]:
    """(training views, held-out views) of a scene of `n` views: views 0, holdout, 2 holdout, ... are
    held out (the 3DGS evaluation convention for scenes without a test split, "llffhold" 8); holdout 0
    holds none out."""
    if holdout == 0:
        return list(range(n)), []
    train = [v for v in range(n) if v % holdout]
    if not train:
        raise SceneError(f"holding out every {holdout}th view leaves none of the {n} views for training; "
                         "set holdout 0 (--holdout 0)")
    return train, list(range(0, n, holdout))


def sample_views(views: list[int], n: int) -> list[int]:
    """Up to `n` of `views`, evenly spaced over them (the first and the last included)."""
    if n <= 0 or not views:
        return []
    if n >= len(views):
        return list(views)
    return [views[i] for i in np.linspace(0, len(views) - 1, n).round().astype(int).tolist()]


def evaluate_views(gaussians: Gaussians, record: SceneRecord, *, lambda_dssim: float = 0.2,
                   backend: str = "auto", views: list[int] | None = None,
                   cache: dict[int, Tensor] | None = None) -> tuple[float, float]:
    """(Eq. 7 loss, PSNR in dB) of `gaussians` against the record's images, means over `views`
    (default all), rendered over the record's background. `cache` keeps the images read, by view."""
    views = list(range(len(record))) if views is None else views
    if not views:
        raise ConfigError("evaluate_views needs at least one view")
    cache = {} if cache is None else cache
    dev = gaussians.means.device
    bg = torch.tensor(record.background, dtype=gaussians.means.dtype, device=dev)
    losses, psnrs = [], []
    with torch.no_grad():
        for v in views:
            w, h = record.cameras.size(v)
            if v not in cache:
                cache[v] = torch.from_numpy(record.image(v)).to(dev)
            target = cache[v]
            image = rasterize(gaussians, record.cameras.viewmats[v], record.cameras.Ks[v], w, h, background=bg,
                              backend=backend).image
            losses.append(float(photometric_loss(image, target, lambda_dssim)))
            psnrs.append(psnr(image, target))
    return sum(losses) / len(losses), sum(psnrs) / len(psnrs)


def _check_record(record: SceneRecord) -> None:
    if not isinstance(record, SceneRecord):
        raise ConfigError(f"fit_gaussians expects a SceneRecord, got {type(record).__name__}")
    if len(record) == 0:
        raise SceneError(f"{record.root} has no training views")


def fit_gaussians(record: SceneRecord, config: FitConfig | None = None, *, init: Gaussians | None = None,
                  quiet: bool = False) -> tuple[Gaussians, FitReport]:
    """Optimise an RGB 3DGS field on the training views of `record` (module docstring); returns the
    fitted activated `Gaussians` (detached, on the CPU, SH degree ``config.sh_degree``) and a `FitReport`.

    Views are split by ``config.holdout`` (`split_views`); ``config.eval_views`` of the held-out ones
    (`sample_views`) are rendered every ``config.eval_every`` iterations and at the end; every training
    view only with ``config.eval_train``. `init` starts from a given field instead of
    `initial_gaussians` (its SH is padded or cut to ``sh_degree``). Progress (a rich bar, and one line
    per evaluation during the run) goes to stderr unless `quiet`.
    """
    config = config or FitConfig()
    config.validate()
    _check_record(record)
    train_views, held = split_views(len(record), config.holdout)
    eval_views = sample_views(held, config.eval_views)
    t0 = time.perf_counter()
    device = torch.device(config.device)
    backend = resolve_backend(config.backend, device)
    generator = torch.Generator().manual_seed(config.seed)
    extent = scene_extent(record.cameras)
    if init is None:
        start, how = initial_gaussians(record, config, generator)
    else:
        start, how = _with_degree(init, config.sh_degree), "given"
    params = raw_parameters(start.to(device))
    optimizer = make_optimizer(params, config, extent)
    stats = new_stats(len(start), device)
    targets: dict[int, _Target] = {}
    eval_cache: dict[int, Tensor] = {}
    order: list[int] = []
    curve: list[dict] = []
    eval_seconds = 0.0

    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    console = Console(stderr=True)
    progress = Progress(TextColumn("fit"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn(),
                        TextColumn("{task.fields[info]}"), console=console, disable=quiet)

    def evaluate(step: int, train_seconds: float) -> dict:
        nonlocal eval_seconds
        t = time.perf_counter()
        with torch.no_grad():
            field = activate(params)
        loss, value = evaluate_views(field, record, lambda_dssim=config.lambda_dssim, backend=backend,
                                     views=eval_views, cache=eval_cache)
        eval_seconds += time.perf_counter() - t
        return {"iteration": step, "train_seconds": round(train_seconds, 3), "gaussians": len(field),
                "eval_loss": loss, "eval_psnr": value}

    t_train = time.perf_counter()
    step, stopped = 0, "iterations"
    with progress:
        task = progress.add_task("fit", total=config.iterations, info="")
        for step in range(1, config.iterations + 1):
            if not order:
                order = [train_views[i] for i in torch.randperm(len(train_views), generator=generator).tolist()]
            v = order.pop()
            if v not in targets:
                targets[v] = _load_target(record, v, device)
            loss = _step(params, optimizer, stats, record, v, targets[v], step, extent, config, backend, generator)
            _refine(params, optimizer, stats, step, extent, config, generator)
            train_seconds = time.perf_counter() - t_train - eval_seconds
            out_of_time = config.max_seconds is not None and train_seconds >= config.max_seconds
            if step % 10 == 0 or step == config.iterations or out_of_time:
                progress.update(task, completed=step, info=f"loss {loss:.4f}, {len(params['means'])} Gaussians")
            if eval_views and config.eval_every and (step % config.eval_every == 0 or step == config.iterations
                                                     or out_of_time):
                curve.append(evaluate(step, train_seconds))
                if not quiet:
                    console.print(f"iteration {step}: held-out PSNR {curve[-1]['eval_psnr']:.2f} dB over "
                                  f"{len(eval_views)} views, {curve[-1]['gaussians']} Gaussians, "
                                  f"{train_seconds:.0f} s of training")
            if out_of_time:
                stopped = "max_seconds"
                break
    train_seconds = time.perf_counter() - t_train - eval_seconds
    with torch.no_grad():
        fitted = activate(params)
    eval_loss = eval_psnr = train_loss = train_psnr = None
    if eval_views:
        last = curve[-1] if curve and curve[-1]["iteration"] == step else evaluate(step, train_seconds)
        eval_loss, eval_psnr = last["eval_loss"], last["eval_psnr"]
    if config.eval_train:
        t = time.perf_counter()
        train_loss, train_psnr = evaluate_views(fitted, record, lambda_dssim=config.lambda_dssim, backend=backend,
                                                views=train_views)
        eval_seconds += time.perf_counter() - t
    report = FitReport(
        iterations=step, views=len(train_views), held_out=len(held), image_size=record.cameras.size(train_views[0]),
        init=how, initial_gaussians=len(start), gaussians=len(fitted), eval_views=eval_views, eval_loss=eval_loss,
        eval_psnr=eval_psnr, train_loss=train_loss, train_psnr=train_psnr, curve=curve,
        seconds=time.perf_counter() - t0, train_seconds=train_seconds, eval_seconds=eval_seconds, backend=backend,
        stopped=stopped,
    )
    return fitted.to("cpu"), report


def _with_degree(g: Gaussians, degree: int) -> Gaussians:
    """`g` with its SH padded with zeros or cut to `degree`."""
    k = (degree + 1) ** 2
    sh = g.sh[:, :k]
    if sh.shape[1] < k:
        sh = torch.cat([sh, sh.new_zeros(len(g), k - sh.shape[1], 3)], dim=1)
    return Gaussians(g.means, g.quats, g.scales, g.opacities, sh)


def _step(params, optimizer, stats, record: SceneRecord, v: int, target: _Target, step: int, extent: float,
          config: FitConfig, backend: str, generator: torch.Generator) -> float:
    """One Adam step on view v; accumulates the densification statistics while densifying."""
    optimizer.param_groups[0]["lr"] = _means_lr(step, config, extent)  # group 0 is "means"
    dev = params["means"].device
    random_bg = config.background == "random" or (config.background == "auto" and target.opaque)
    bg = torch.rand(3, generator=generator) if random_bg else torch.tensor(record.background)
    bg = bg.to(device=dev, dtype=params["means"].dtype)
    w, h = record.cameras.size(v)
    densifying = step <= config.densify_stop
    out = rasterize(activate(params), record.cameras.viewmats[v], record.cameras.Ks[v], w, h,
                    sh_degree=min(config.sh_degree, (step - 1) // config.sh_every), background=bg, backend=backend,
                    retain_means2d=densifying)
    loss = photometric_loss(out.image, target.over(bg), config.lambda_dssim)
    loss.backward()
    if densifying:
        accumulate_grad(stats, out, w, h)
    optimizer.step()
    optimizer.zero_grad(set_to_none=True)
    return float(loss.detach())


def _refine(params, optimizer, stats, step: int, extent: float, config: FitConfig,
            generator: torch.Generator) -> None:
    """Adaptive density control after iteration `step` (Sec. 5.2, schedule in the module docstring)."""
    if step > config.densify_stop:
        return
    if step >= config.densify_from and step % config.densify_every == 0:
        densify(params, optimizer, stats, extent, config, generator)
        prune(params, optimizer, stats, extent, config, prune_large=step > config.opacity_reset_every)
    if step % config.opacity_reset_every == 0:
        reset_opacity(params, optimizer, config)
