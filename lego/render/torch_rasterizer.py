"""The reference rasterizer: standard 3D Gaussian Splatting in pure PyTorch (CPU or any device).

Implements the forward model of Kerbl et al. 2023 ("3D Gaussian Splatting", Sec. 4-6) as gsplat
does, in three vectorised stages:

1. `project_gaussians` - EWA splatting (Zwicker et al. 2002): camera-space mean ``t = R m + T``,
   covariance ``Sigma = R_q S S^T R_q^T``, 2D covariance ``J W Sigma W^T J^T + 0.3 I`` (the low-pass
   dilation; J is the projection Jacobian with ``x/z``, ``y/z`` clamped to 1.3x the field of view as
   in the reference renderer), conic = inverse 2D covariance, radius = ``ceil(3 sqrt(lambda_max))``
   (3-sigma extent; given the opacities, no further than where alpha falls to 1/255, as gsplat).
   Gaussians with camera ``z < near`` (0.01) or a degenerate 2D covariance are culled; so are those
   whose box misses the image.
2. `bin_tiles` - every Gaussian is listed in each 16x16 tile its 3-sigma box touches; the (tile,
   depth) keys are sorted once, so each tile's list is front to back by camera z of the mean.
3. `composite` - front-to-back alpha compositing at pixel centres (integer + 0.5):
   ``alpha = min(0.99, o * exp(-0.5 d^T conic d))``, Gaussians with ``alpha < 1/255`` are skipped,
   ``w_i = alpha_i T_i`` with ``T_i = prod_{j<i} (1 - alpha_j)``, and a pixel stops at the first
   Gaussian that would take its transmittance below 1e-4 (that Gaussian and all behind it add
   nothing), exactly as the reference CUDA kernel.

Vectorisation: tiles are sorted by list length and processed in groups whose padded work tensor
``[tiles, 256, segment]`` holds at most ``chunk_elements`` values (the memory knob; at least one
tile-segment). Peak memory is about ten such tensors (~170 MB at the default 2**22 in float32) plus
O(N) per-Gaussian tensors; `bench/bench_render.py` measures it. Each tile's list is consumed in
depth segments of ``segment`` Gaussians carrying the transmittance; a tile leaves its group as soon
as all its pixels have stopped (the vectorised form of the kernel's early exit). The Gaussian
quadratic form is evaluated as one batched matrix product: with tile-local pixel coordinates
``u`` and ``phi(u) = [ux^2, uy^2, ux uy, ux, uy, 1]``, ``-0.5 d^T conic d + log o = phi(u) . psi``
where ``psi`` holds the expanded conic, mean and log-opacity of a (Gaussian, tile) pair.

Differences from the CUDA kernel, all numerically negligible: the kernel also skips a Gaussian whose
quadratic form is positive (impossible for a positive-definite conic up to rounding, so not tested
here); transmittance for the background is ``1 - sum_i w_i`` (equal to the product by telescoping).

Autograd: everything returned except the top-K ids/weights is differentiable in means, quats,
scales, opacities and colours/SH. When gradients are needed each (group, segment) step saves only its
inputs and recomputes its maps in the backward pass instead of storing every work tensor, so the work
memory stays bounded by ``chunk_elements`` (what autograd keeps beyond it is O(N + number of tile
intersections): the projection, the SH colours, the per-step gather indices), at the cost of a second
forward per step. Without top-K the step's backward is written out in closed form (`_StepFunction`,
the reference kernel's backward; equal to autograd through the step to rounding); with top-K it runs
under `torch.utils.checkpoint`.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor
from torch.utils.checkpoint import checkpoint

from lego.scene.gaussians import quat_to_rotmat

__all__ = [
    "TILE_SIZE", "NEAR_PLANE", "EPS_2D", "ALPHA_MIN", "ALPHA_MAX", "T_MIN",
    "DEFAULT_CHUNK_ELEMENTS", "DEFAULT_SEGMENT",
    "Projection", "Binning", "Composite",
    "project_gaussians", "bin_tiles", "composite",
]

TILE_SIZE = 16  # pixels per tile side
NEAR_PLANE = 0.01  # Gaussians with camera z below this are culled
EPS_2D = 0.3  # low-pass dilation added to the 2D covariance (pixels^2)
ALPHA_MIN = 1.0 / 255.0  # contributions with a smaller alpha are skipped
ALPHA_MAX = 0.99  # alpha clamp
T_MIN = 1e-4  # a pixel stops before its transmittance would drop below this
DEFAULT_CHUNK_ELEMENTS = 2**22  # values per [tiles, 256, segment] work tensor (the memory knob)
DEFAULT_SEGMENT = 128  # Gaussians per tile consumed per step

_PIX = TILE_SIZE * TILE_SIZE


@dataclass
class Projection:
    """The M Gaussians that survive culling, projected into one view (M <= N)."""

    ids: Tensor  # [M] int64 index into the input Gaussians
    means2d: Tensor  # [M, 2] pixel coordinates (x right, y down)
    conics: Tensor  # [M, 3] inverse 2D covariance (a, b, c) of [[a, b], [b, c]]
    radii: Tensor  # [M] int64 radius in pixels (3 sigma, or where alpha falls to ALPHA_MIN given opacities)
    depths: Tensor  # [M] camera z of the mean
    tile_min: Tensor  # [M, 2] int64 first tile (x, y) touched
    tile_max: Tensor  # [M, 2] int64 one past the last tile (x, y) touched


@dataclass
class Binning:
    """Per-tile front-to-back lists of projected Gaussians."""

    gauss: Tensor  # [I] int64 index into the Projection, sorted by (tile, depth)
    tile_starts: Tensor  # [T] int64 offset of each tile's list in `gauss`
    tile_counts: Tensor  # [T] int64 length of each tile's list
    tiles_x: int
    tiles_y: int


@dataclass
class Composite:
    """Composited maps of one view (before the background is added)."""

    color: Tensor  # [H, W, C] sum_i w_i c_i
    weight: Tensor  # [H, W] sum_i w_i = 1 - T_final
    depth_sum: Tensor  # [H, W] sum_i w_i z_i
    top_ids: Tensor | None  # [H, W, K] int64 Projection index of the top-K contributors, -1 = none
    top_weights: Tensor | None  # [H, W, K] their weights, heaviest first


def project_gaussians(
    means: Tensor,  # [N, 3] world
    quats: Tensor,  # [N, 4] wxyz
    scales: Tensor,  # [N, 3] linear
    viewmat: Tensor,  # [4, 4] world-to-camera, OpenCV
    K: Tensor,  # [3, 3]
    width: int,
    height: int,
    near: float = NEAR_PLANE,
    eps2d: float = EPS_2D,
    opacities: Tensor | None = None,  # [N]: bound the extent by where alpha reaches ALPHA_MIN
) -> Projection:
    """EWA projection of 3D Gaussians to 2D (Zwicker et al. 2002; 3DGS Eq. 5), with culling.

    With `opacities` the radius is ``ceil(min(3, sqrt(2 ln(o / ALPHA_MIN))) sqrt(lambda_max))`` and
    Gaussians with ``o < ALPHA_MIN`` are culled (gsplat's opacity-aware extent): beyond that radius
    ``alpha = o exp(-0.5 d^T conic d) <= o exp(-0.5 |d|^2 / lambda_max) <= ALPHA_MIN``, so the
    (Gaussian, tile) pairs it drops are ones the compositor cuts anyway and the render and its
    gradients are unchanged, with fewer pairs to evaluate.
    """
    R, T = viewmat[:3, :3], viewmat[:3, 3]
    cam = means @ R.T + T  # [N, 3]
    keep = torch.nonzero(cam[:, 2] >= near).squeeze(1)
    cam, q, s = cam[keep], quats[keep], scales[keep]
    x, y, z = cam.unbind(-1)

    M = quat_to_rotmat(q) * s[:, None, :]  # [M, 3, 3] = R_q S
    cov_cam = R @ (M @ M.transpose(1, 2)) @ R.T  # [M, 3, 3]

    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    tan_x, tan_y = 0.5 * width / fx, 0.5 * height / fy
    tx = z * torch.clamp(x / z, -(cx / fx + 0.3 * tan_x), (width - cx) / fx + 0.3 * tan_x)
    ty = z * torch.clamp(y / z, -(cy / fy + 0.3 * tan_y), (height - cy) / fy + 0.3 * tan_y)
    zeros = torch.zeros_like(z)
    J = torch.stack(
        [fx / z, zeros, -fx * tx / (z * z), zeros, fy / z, -fy * ty / (z * z)], dim=-1
    ).reshape(-1, 2, 3)
    cov2d = J @ cov_cam @ J.transpose(1, 2)  # [M, 2, 2]
    a = cov2d[:, 0, 0] + eps2d
    b = cov2d[:, 0, 1]
    c = cov2d[:, 1, 1] + eps2d
    det = a * c - b * b

    means2d = torch.stack([fx * x / z + cx, fy * y / z + cy], dim=-1)
    with torch.no_grad():
        mid = 0.5 * (a + c)
        lam = mid + torch.sqrt(torch.clamp(mid * mid - det, min=0.1))
        extent = torch.full_like(lam, 3.0)
        if opacities is not None:
            o = opacities.detach()[keep].to(lam.dtype)
            extent = torch.sqrt(2.0 * torch.log((o / ALPHA_MIN).clamp_min(1.0))).clamp_max(3.0)
        radii = torch.ceil(extent * torch.sqrt(lam)).long()
        lo = torch.floor((means2d - radii[:, None]) / TILE_SIZE).long()
        hi = torch.ceil((means2d + radii[:, None]) / TILE_SIZE).long()
        grid = torch.tensor([(width + TILE_SIZE - 1) // TILE_SIZE, (height + TILE_SIZE - 1) // TILE_SIZE],
                            device=means.device)
        lo = torch.minimum(lo.clamp_min(0), grid)
        hi = torch.minimum(hi.clamp_min(0), grid)
        ok = (det > 0) & ((hi - lo) > 0).all(-1)
        if opacities is not None:
            ok &= o >= ALPHA_MIN
        sel = torch.nonzero(ok).squeeze(1)

    det = det[sel]
    conics = torch.stack([c[sel] / det, -b[sel] / det, a[sel] / det], dim=-1)
    return Projection(
        ids=keep[sel], means2d=means2d[sel], conics=conics, radii=radii[sel], depths=z[sel],
        tile_min=lo[sel], tile_max=hi[sel],
    )


@torch.no_grad()
def bin_tiles(proj: Projection, width: int, height: int) -> Binning:
    """List each projected Gaussian in every tile its 3-sigma box touches, front to back per tile."""
    dev = proj.depths.device
    tiles_x = (width + TILE_SIZE - 1) // TILE_SIZE
    tiles_y = (height + TILE_SIZE - 1) // TILE_SIZE
    by_depth = torch.argsort(proj.depths)
    span = (proj.tile_max - proj.tile_min)[by_depth]  # [M, 2]
    counts = span[:, 0] * span[:, 1]  # [M]
    seq = torch.repeat_interleave(torch.arange(len(counts), device=dev), counts)  # [I] position in depth order
    local = torch.arange(len(seq), device=dev) - (torch.cumsum(counts, 0) - counts)[seq]
    lo = proj.tile_min[by_depth[seq]]
    tile = (lo[:, 1] + local // span[seq, 0]) * tiles_x + lo[:, 0] + local % span[seq, 0]
    tile, order = torch.sort(tile, stable=True)  # by tile, front to back within a tile
    tile_counts = torch.bincount(tile, minlength=tiles_x * tiles_y)
    return Binning(by_depth[seq[order]], torch.cumsum(tile_counts, 0) - tile_counts, tile_counts, tiles_x, tiles_y)


def _pixel_features(dtype: torch.dtype, device: torch.device) -> Tensor:
    """``phi(u) [256, 6]`` at the tile-local pixel centres u (row-major within a tile)."""
    j = torch.arange(_PIX, device=device)
    ux = (j % TILE_SIZE).to(dtype) + 0.5
    uy = (j // TILE_SIZE).to(dtype) + 0.5
    return torch.stack([ux * ux, uy * uy, ux * uy, ux, uy, torch.ones_like(ux)], dim=-1)


def _step(phi: Tensor, psi: Tensor, feats: Tensor, T_in: Tensor, top_k: int):
    """Composite one depth segment for a group of tiles.

    phi ``[256, 6]``; psi ``[G, S, 6]``; feats ``[G, S, C + 1]`` (colour, camera z); T_in ``[G, 256]``
    the transmittance over every earlier Gaussian (stopped pixels included). Returns T_out
    ``[G, 256]``, sums ``[G, 256, C + 2]`` of ``w * colour``, ``w * z`` and ``w`` and, when top_k > 0,
    the top weights and their segment indices ``[G, 256, k]`` (detached).
    """
    zero = torch.zeros((), dtype=psi.dtype, device=psi.device)
    power = torch.matmul(phi, psi.transpose(1, 2))  # [G, 256, S] log(o) - 0.5 d^T conic d
    alpha = torch.exp(power).clamp_max(ALPHA_MAX)
    alpha = torch.where(alpha >= ALPHA_MIN, alpha, zero)
    keep = 1.0 - alpha
    trans = torch.cumprod(keep, dim=-1) * T_in[..., None]  # T after each Gaussian
    w = torch.where(trans >= T_MIN, alpha * (trans / keep), zero)
    sums = torch.cat([torch.bmm(w, feats), w.sum(-1, keepdim=True)], dim=-1)
    if top_k == 0:
        return trans[..., -1], sums
    top_w, top_i = torch.topk(w.detach(), min(top_k, w.shape[-1]), dim=-1)
    return trans[..., -1], sums, top_w, top_i


class _StepFunction(torch.autograd.Function):
    """`_step` without top-K, with its backward written out (the reference kernel's backward pass).

    Saves only the step's inputs and recomputes the forward maps in backward, like
    `torch.utils.checkpoint`, but differentiates them in closed form instead of through autograd.
    With ``c_i = alpha_i prod_{j<i} (1 - alpha_j)`` (the weight before the stop mask ``m_i``),
    ``w_i = m_i T_in c_i``, ``T_out = T_in prod_j (1 - alpha_j)`` and ``g_i = dL/dw_i``:

        dL/dalpha_i = g_i m_i T_in c_i / alpha_i - (sum_{k>i} g_k w_k + dL/dT_out T_out) / (1 - alpha_i)
        dL/dT_in = sum_i g_i m_i c_i + dL/dT_out prod_j (1 - alpha_j)

    and ``alpha = exp(power)`` passes its gradient where it is neither clamped at ``ALPHA_MAX`` nor
    cut below ``ALPHA_MIN``, as autograd through `_step` would.
    """

    @staticmethod
    def forward(ctx, phi: Tensor, psi: Tensor, feats: Tensor, T_in: Tensor):
        ctx.save_for_backward(phi, psi, feats, T_in)
        return _step(phi, psi, feats, T_in, 0)

    @staticmethod
    def backward(ctx, g_T: Tensor | None, g_sums: Tensor | None):
        phi, psi, feats, T_in = ctx.saved_tensors
        zero = torch.zeros((), dtype=psi.dtype, device=psi.device)
        raw = torch.exp(torch.matmul(phi, psi.transpose(1, 2)))  # [G, 256, S]
        alpha = torch.where(raw >= ALPHA_MIN, raw.clamp_max(ALPHA_MAX), zero)
        keep = 1.0 - alpha
        prod = torch.cumprod(keep, dim=-1)  # prod_{j<=i} (1 - alpha_j)
        trans = prod * T_in[..., None]  # T after each Gaussian
        before = torch.where(trans >= T_MIN, trans / keep, zero)  # m_i T_in prod_{j<i} (1 - alpha_j)
        w = alpha * before
        if g_sums is None:
            g_sums = torch.zeros((*T_in.shape, feats.shape[-1] + 1), dtype=psi.dtype, device=psi.device)
        g_w = torch.matmul(g_sums[..., :-1], feats.transpose(1, 2)) + g_sums[..., -1:]  # [G, 256, S]
        g_feats = torch.matmul(w.transpose(1, 2), g_sums[..., :-1])  # [G, S, C + 1]
        gw_w = g_w * w
        total = gw_w.sum(-1)
        after = total[..., None] - torch.cumsum(gw_w, dim=-1)  # sum_{k>i} g_k w_k
        # Where T_in < T_MIN no Gaussian passes the stop mask, so every g_k w_k is zero there.
        g_T_in = total / T_in.clamp_min(T_MIN)
        if g_T is not None:
            after = after + (g_T * trans[..., -1])[..., None]
            g_T_in = g_T_in + g_T * prod[..., -1]
        g_alpha = g_w * before - after / keep
        g_power = torch.where(raw <= ALPHA_MAX, g_alpha * alpha, zero)  # alpha is 0 where cut
        g_psi = torch.matmul(g_power.transpose(1, 2), phi)  # [G, S, 6]
        return None, g_psi, g_feats, g_T_in


def composite(
    proj: Projection,
    binning: Binning,
    opacities: Tensor,  # [M] opacity of each projected Gaussian
    colors: Tensor,  # [M, C] colour/feature of each projected Gaussian
    width: int,
    height: int,
    top_k: int = 0,
    chunk_elements: int = DEFAULT_CHUNK_ELEMENTS,
    segment: int = DEFAULT_SEGMENT,
) -> Composite:
    """Front-to-back compositing of the binned Gaussians (3DGS Eq. 3), vectorised over tiles.

    Only gathers and elementwise ops on the per-step path (no scatter): the state of a group is kept
    compact for its active tiles, and a tile's sums are retired when it stops.
    """
    dev, dtype = colors.device, colors.dtype
    C = colors.shape[1]
    phi = _pixel_features(dtype, dev)
    need_grad = torch.is_grad_enabled() and any(
        t.requires_grad for t in (proj.means2d, proj.conics, proj.depths, opacities, colors)
    )

    # Per-Gaussian tables with one padding row M: an invisible Gaussian (log-opacity -1e4).
    pad = len(proj.depths)
    zero_row = torch.zeros((1,), dtype=dtype, device=dev)
    mx, my = (torch.cat([v, zero_row]) for v in proj.means2d.unbind(-1))
    ca, cb, cc = (torch.cat([v, zero_row]) for v in proj.conics.unbind(-1))
    log_o = torch.cat([torch.log(opacities.clamp_min(1e-30)), torch.full((1,), -1e4, dtype=dtype, device=dev)])
    feats = torch.cat([torch.cat([colors, proj.depths[:, None]], 1), torch.zeros((1, C + 1), dtype=dtype, device=dev)])
    last = max(len(binning.gauss) - 1, 0)

    counts = binning.tile_counts
    order = torch.argsort(counts, descending=True)
    order = order[counts[order] > 0]
    counts_sorted = counts[order].tolist()
    pix = torch.arange(_PIX, device=dev)
    done_tiles, done_sums, done_w, done_i = [], [], [], []
    i = 0
    while i < len(counts_sorted):
        seg = min(segment, counts_sorted[i])
        n = max(1, chunk_elements // (_PIX * seg))
        tiles = order[i : i + n]
        i += n
        x0 = ((tiles % binning.tiles_x) * TILE_SIZE).to(dtype)
        y0 = ((tiles // binning.tiles_x) * TILE_SIZE).to(dtype)
        start, length = binning.tile_starts[tiles], counts[tiles]
        # Pixels outside the image start stopped (transmittance 0): they add nothing and are cropped.
        T = ((x0[:, None] + (pix % TILE_SIZE) < width) & (y0[:, None] + (pix // TILE_SIZE) < height)).to(dtype)
        sums = torch.zeros((len(tiles), _PIX, C + 2), dtype=dtype, device=dev)
        run_w = torch.zeros((len(tiles), _PIX, top_k), dtype=dtype, device=dev)
        run_i = torch.full((len(tiles), _PIX, top_k), -1, dtype=torch.long, device=dev)
        pos = 0
        while len(tiles) > 0:
            steps = pos + torch.arange(seg, device=dev)
            slot = (start[:, None] + steps[None, :]).clamp_max(last)
            g = torch.where(steps[None, :] < length[:, None], binning.gauss[slot], pad)  # [A, S]
            lx, ly = mx[g] - x0[:, None], my[g] - y0[:, None]
            a_, b_, c_ = ca[g], cb[g], cc[g]
            psi = torch.stack(
                [-0.5 * a_, -0.5 * c_, -b_, a_ * lx + b_ * ly, c_ * ly + b_ * lx,
                 log_o[g] - 0.5 * a_ * lx * lx - 0.5 * c_ * ly * ly - b_ * lx * ly],
                dim=-1,
            )
            if need_grad and top_k == 0:
                out = _StepFunction.apply(phi, psi, feats[g], T)
            elif need_grad:
                out = checkpoint(_step, phi, psi, feats[g], T, top_k, use_reentrant=False)
            else:
                out = _step(phi, psi, feats[g], T, top_k)
            T, sums = out[0], sums + out[1]
            if top_k > 0:
                with torch.no_grad():
                    seg_ids = torch.gather(g[:, None, :].expand(-1, _PIX, -1), 2, out[3])
                    run_w, best = torch.topk(torch.cat([run_w, out[2]], -1), top_k, dim=-1)
                    run_i = torch.gather(torch.cat([run_i, seg_ids], -1), 2, best)
            pos += seg
            with torch.no_grad():
                alive = (T >= T_MIN).any(-1) & (length > pos)
            if not bool(alive.all()):
                stop = ~alive
                done_tiles.append(tiles[stop])
                done_sums.append(sums[stop])
                done_w.append(run_w[stop])
                done_i.append(run_i[stop])
                tiles, x0, y0, start, length = tiles[alive], x0[alive], y0[alive], start[alive], length[alive]
                T, sums, run_w, run_i = T[alive], sums[alive], run_w[alive], run_i[alive]

    # One gather per output assembles the image; tiles without Gaussians read the zero row.
    n_tiles = binning.tiles_x * binning.tiles_y
    row = torch.full((n_tiles,), len(torch.cat(done_tiles)) if done_tiles else 0, dtype=torch.long, device=dev)
    if done_tiles:
        flat = torch.cat(done_tiles)
        row[flat] = torch.arange(len(flat), device=dev)

    def assemble(parts: list[Tensor], fill: float, shape: tuple[int, ...], tdtype: torch.dtype) -> Tensor:
        table = torch.cat([*parts, torch.full((1, _PIX, *shape), fill, dtype=tdtype, device=dev)])[row]
        tiles = table.reshape(binning.tiles_y, binning.tiles_x, TILE_SIZE, TILE_SIZE, *shape)
        img = tiles.transpose(1, 2).reshape(binning.tiles_y * TILE_SIZE, binning.tiles_x * TILE_SIZE, *shape)
        return img[:height, :width]

    total = assemble(done_sums, 0.0, (C + 2,), dtype)
    top_ids = top_weights = None
    if top_k > 0:
        with torch.no_grad():
            top_weights = assemble(done_w, 0.0, (top_k,), dtype)
            top_ids = assemble(done_i, -1, (top_k,), torch.long)
            top_ids = torch.where((top_weights > 0) & (top_ids != pad), top_ids, -1)
            top_weights = torch.where(top_ids >= 0, top_weights, 0.0)
    return Composite(total[..., :C], total[..., C + 1], total[..., C], top_ids, top_weights)
