"""A deliberately naive re-statement of the 3DGS compositing loop, for the tests only.

One Python iteration per Gaussian (front to back) over a dense pixel grid, written the way the
reference CUDA kernel reads (skip alpha < 1/255, stop a pixel at the first Gaussian that would take T
below 1e-4), in float64. A Gaussian reaches the pixels of the tiles its 3-sigma box touches, as in
the tiled renderer. Used to check the vectorised, tiled, chunked implementation on tiny scenes.
"""

from __future__ import annotations

import torch

from lego.render.torch_rasterizer import TILE_SIZE, Projection


def dense_composite(proj: Projection, opacities, colors, width: int, height: int):
    """(color [H,W,D], weight [H,W], depth_sum [H,W], per-pixel {projection index: weight} dicts)."""
    ys, xs = torch.meshgrid(torch.arange(height, dtype=torch.float64) + 0.5,
                            torch.arange(width, dtype=torch.float64) + 0.5, indexing="ij")
    tile_x, tile_y = (xs // TILE_SIZE).long(), (ys // TILE_SIZE).long()
    T = torch.ones(height, width, dtype=torch.float64)
    done = torch.zeros(height, width, dtype=torch.bool)
    color = torch.zeros(height, width, colors.shape[1], dtype=torch.float64)
    weight = torch.zeros(height, width, dtype=torch.float64)
    depth = torch.zeros(height, width, dtype=torch.float64)
    per_pixel = [[{} for _ in range(width)] for _ in range(height)]
    for g in torch.argsort(proj.depths).tolist():
        (lo_x, lo_y), (hi_x, hi_y) = proj.tile_min[g].tolist(), proj.tile_max[g].tolist()
        in_rect = (tile_x >= lo_x) & (tile_x < hi_x) & (tile_y >= lo_y) & (tile_y < hi_y)
        a, b, c = proj.conics[g].double().tolist()
        dx, dy = xs - float(proj.means2d[g, 0]), ys - float(proj.means2d[g, 1])
        power = -0.5 * (a * dx * dx + c * dy * dy) - b * dx * dy
        alpha = torch.clamp(float(opacities[g]) * torch.exp(power), max=0.99)
        skip = ~in_rect | done | (alpha < 1.0 / 255.0)
        test_T = T * (1.0 - alpha)
        stop = ~skip & (test_T < 1e-4)
        done |= stop
        take = ~skip & ~stop
        w = torch.where(take, alpha * T, torch.zeros_like(T))
        color += w[..., None] * colors[g].double()
        weight += w
        depth += w * float(proj.depths[g])
        T = torch.where(take, test_T, T)
        for i, j in torch.nonzero(take).tolist():
            per_pixel[i][j][g] = float(w[i, j])
    return color, weight, depth, per_pixel
