"""Pictures of the segmentation: per-level segment renders, a colour per node, views side by side.

A segment render of level k composites each Gaussian's node colour (its node at level k,
`SegmentTree.labels`) with the view's top-K weights (`gather_features`, the same linear rendering
the features use), over a white background; Gaussians left in the root (not clustered) are dark
grey. Colours are a fixed function of the node id (golden-ratio hues), so a node keeps its colour in
every view and every picture of the same tree.
"""

from __future__ import annotations

import colorsys
from pathlib import Path
from typing import Sequence

import numpy as np

__all__ = ["node_colors", "render_segments", "segment_grid", "save_segment_renders"]

_ROOT_COLOR = (0.25, 0.25, 0.25)


def node_colors(n_nodes: int) -> np.ndarray:
    """``[n_nodes, 3]`` float32 RGB in 0..1: node 0 (the root) dark grey, others distinct hues."""
    colors = np.zeros((max(n_nodes, 1), 3), dtype=np.float32)
    colors[0] = _ROOT_COLOR
    for i in range(1, n_nodes):
        h = (i * 0.618033988749895) % 1.0
        s = 0.55 + 0.4 * ((i * 7) % 3) / 2
        v = 0.95 - 0.25 * ((i * 5) % 2)
        colors[i] = colorsys.hsv_to_rgb(h, s, v)
    return colors


def render_segments(tree, contributions, level: int) -> np.ndarray:
    """``[H, W, 3]`` float32: the level-`level` segments of `tree` rendered in one view."""
    import torch

    from lego.render.contributions import gather_features

    H, W = contributions.shape
    K = contributions.top_k
    per_gaussian = torch.from_numpy(node_colors(len(tree))[tree.labels(level)])  # [N, 3]
    ids = contributions.ids.reshape(H * W, K)
    weights = contributions.weights.reshape(H * W, K)
    rgb = gather_features(per_gaussian, ids, weights)  # [H*W, 3]
    kept = torch.where(ids >= 0, weights, torch.zeros_like(weights)).sum(1, keepdim=True)
    rgb = rgb + (1.0 - kept.clamp(0, 1))  # white background
    return rgb.reshape(H, W, 3).clamp(0, 1).numpy()


def segment_grid(tree, contributions: Sequence, levels: Sequence[int],
                 images: Sequence[np.ndarray] | None = None) -> np.ndarray:
    """``[rows*H, cols*W, 3]`` uint8: one row per view, columns = [its image,] then each level."""
    rows = []
    for v, c in enumerate(contributions):
        tiles = [np.asarray(images[v], dtype=np.float32)] if images is not None else []
        tiles += [render_segments(tree, c, k) for k in levels]
        H = max(t.shape[0] for t in tiles)
        tiles = [np.pad(t, ((0, H - t.shape[0]), (0, 2), (0, 0)), constant_values=1.0) for t in tiles]
        rows.append(np.concatenate(tiles, axis=1))
    W = max(r.shape[1] for r in rows)
    rows = [np.pad(r, ((0, 2), (0, W - r.shape[1]), (0, 0)), constant_values=1.0) for r in rows]
    return (np.concatenate(rows, axis=0) * 255).round().astype(np.uint8)


def save_segment_renders(path: str | Path, tree, contributions: Sequence, *, images: Sequence[np.ndarray] | None = None,
                         max_level: int | None = None, scale: int = 2) -> Path:
    """Write `segment_grid` for levels 1..max_level (default: the tree's depth) as a PNG, with a
    header row naming the columns; each tile enlarged `scale` times (nearest neighbour)."""
    from PIL import Image, ImageDraw

    levels = list(range(1, (max_level or max(tree.depth, 1)) + 1))
    grid = segment_grid(tree, contributions, levels, images)
    img = Image.fromarray(grid)
    img = img.resize((img.width * scale, img.height * scale), Image.Resampling.NEAREST)
    H, W = contributions[0].shape
    header = 16
    canvas = Image.new("RGB", (img.width, img.height + header), (255, 255, 255))
    canvas.paste(img, (0, header))
    draw = ImageDraw.Draw(canvas)
    names = (["image"] if images is not None else []) + [f"level {k}" for k in levels]
    for c, name in enumerate(names):
        draw.text((c * (W + 2) * scale + 2, 2), name, fill=(0, 0, 0))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    canvas.save(path)
    return path
