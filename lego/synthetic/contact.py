"""The contact sheet of a synthetic scene: views, simulated SAM masks and ground-truth level maps.

One row per chosen view (a far ring view, a near ring view, and the close-up and the detail view
that show the deepest object largest): the image and its simulated SAM masks by granularity
(`lego.masks.overlay.draw_overlay`: whole red, part green, subpart blue), then the ground-truth
node map at every depth (one stable colour per node, white lines between nodes, background dark,
the labels of the largest nodes that begin at that depth written on them).
Reading a row left to right shows the view dependence the level stage must undo: the same flower
is a "part" in the far row and a "whole" in the detail row.
"""

from __future__ import annotations

import colorsys
from pathlib import Path
from typing import Sequence

import numpy as np

from lego.masks.maskset import MaskSet
from lego.synthetic.groundtruth import GroundTruth

__all__ = ["contact_sheet", "node_colors", "pick_views"]

_DEPTH_NAMES = {1: "objects", 2: "parts", 3: "subparts"}


def node_colors(n: int) -> np.ndarray:
    """``[n, 3]`` uint8 distinct, stable colours (golden-ratio hues, varying value)."""
    out = np.zeros((n, 3), np.uint8)
    for i in range(n):
        h = (i * 0.618033988749895) % 1.0
        s = 0.55 + 0.35 * ((i * 7) % 3) / 2
        v = 0.95 - 0.25 * ((i * 5) % 2)
        out[i] = np.round(np.array(colorsys.hsv_to_rgb(h, s, v)) * 255)
    return out


def _level_panel(ids: np.ndarray, colors: np.ndarray) -> np.ndarray:
    panel = np.full(ids.shape + (3,), 35, np.uint8)
    fg = ids >= 0
    panel[fg] = colors[ids[fg]]
    edge = np.zeros_like(fg)
    edge[:, 1:] |= ids[:, 1:] != ids[:, :-1]
    edge[1:, :] |= ids[1:, :] != ids[:-1, :]
    panel[edge & fg] = 255
    return panel


def pick_views(truth: GroundTruth, kinds: Sequence[str], n_views: int = 4) -> list[int]:
    """Views for the sheet: the first far and near ring views, then the close-up and detail views
    where the deepest object covers the most pixels."""
    deep = max((o for o in truth.objects), key=lambda o: (o.get("levels", 0), o["id"]), default=None)
    picks: list[int] = []
    for kind in ("far", "near"):
        if kind in kinds:
            picks.append(list(kinds).index(kind))
    for kind in ("close-up", "detail"):
        cand = [v for v, k in enumerate(kinds) if k == kind]
        if cand and deep is not None:
            picks.append(max(cand, key=lambda v: truth.node_areas(v)[deep["id"]]))
    for v in range(len(kinds)):  # top up with the other views in order
        if len(picks) >= n_views:
            break
        if v not in picks:
            picks.append(v)
    return picks[:n_views]


def _label_nodes(pil, ids: np.ndarray, depth: int, truth: GroundTruth, scale: int, font, max_labels: int = 6) -> None:
    """Write the labels of the largest nodes whose own depth is `depth` at their innermost pixel."""
    from PIL import ImageDraw
    from scipy.ndimage import distance_transform_edt

    nodes, counts = np.unique(ids[ids >= 0], return_counts=True)
    keep = [(c, n) for n, c in zip(nodes, counts) if truth.nodes[n].depth == depth and c >= max(30, 0.015 * ids.size)]
    draw = ImageDraw.Draw(pil)
    for _, n in sorted(keep, reverse=True)[:max_labels]:
        inner = distance_transform_edt(np.pad(ids == n, 1))[1:-1, 1:-1]
        y, x = np.unravel_index(int(np.argmax(inner)), inner.shape)
        text = truth.nodes[n].label
        w = draw.textlength(text, font=font)
        x0 = min(max(2, (x + 0.5) * scale - w / 2), pil.width - w - 2)
        y0 = min(max(15, (y + 0.5) * scale - 6), pil.height - 14)  # below the panel title, inside the panel
        draw.text((x0, y0), text, fill=(255, 255, 255), font=font, stroke_width=2, stroke_fill=(0, 0, 0))


def contact_sheet(path: str | Path, truth: GroundTruth, images: Sequence[np.ndarray], masksets: Sequence[MaskSet],
                  kinds: Sequence[str], n_views: int = 4) -> Path:
    """Write the contact sheet PNG (module docstring) and return its path."""
    from PIL import Image, ImageDraw

    from lego.masks.overlay import draw_overlay

    from PIL import ImageFont

    font = ImageFont.load_default(size=11)
    colors = node_colors(len(truth))
    rows = []
    for v in pick_views(truth, kinds, n_views):
        overlay = draw_overlay(images[v], masksets[v])
        scale = overlay.shape[0] // images[v].shape[0]
        maps = truth.view_maps(v)
        panels = [overlay]
        for d in range(1, maps.shape[0]):
            pil = Image.fromarray(_level_panel(maps[d], colors))
            pil = pil.resize((pil.width * scale, pil.height * scale), Image.Resampling.NEAREST)
            _label_nodes(pil, maps[d], d, truth, scale, font)
            draw = ImageDraw.Draw(pil)
            label = f"GT depth {d}" + (f" ({_DEPTH_NAMES[d]})" if d in _DEPTH_NAMES else "")
            draw.rectangle([0, 0, 6 * len(label) + 6, 13], fill=(0, 0, 0))
            draw.text((3, 1), label, fill=(255, 255, 255))
            panels.append(np.pad(np.asarray(pil), ((0, 0), (2, 0), (0, 0)), constant_values=255))
        row = np.concatenate(panels, axis=1)
        header = Image.new("RGB", (row.shape[1], 18), (255, 255, 255))
        n_objects = len(np.unique(maps[1][maps[1] >= 0]))
        ImageDraw.Draw(header).text(
            (4, 3), f"{truth.view_names[v]}  ({kinds[v]} view)  {len(masksets[v])} simulated SAM masks, "
                    f"{n_objects} objects visible", fill=(0, 0, 0))
        rows.append(np.concatenate([np.asarray(header), row], axis=0))
    width = max(r.shape[1] for r in rows)
    rows = [np.pad(r, ((0, 6), (0, width - r.shape[1]), (0, 0)), constant_values=255) for r in rows]
    title = Image.new("RGB", (width, 40), (255, 255, 255))
    draw = ImageDraw.Draw(title)
    meta = truth.meta
    draw.text((4, 2), f"lego synth {meta.get('preset', '?')} (seed {meta.get('seed', '?')}): {len(truth.view_names)} views, "
                      f"{truth.n_gaussians} Gaussians, {len(truth)} ground-truth nodes, max depth {truth.max_depth}",
              fill=(0, 0, 0), font=ImageFont.load_default(size=14))
    draw.text((4, 22), "each row: the view | simulated SAM masks by granularity (red whole, green part, blue subpart) | "
                       "ground-truth node maps by tree depth (1 = objects), labelled where a node begins",
              fill=(60, 60, 60), font=font)
    path = Path(path)
    Image.fromarray(np.concatenate([np.asarray(title)] + rows, axis=0)).save(path)
    return path
