"""A plan view of a scene graph as SVG: what the service's ``render`` operation returns.

The database holds no images, only geometry, so the picture is drawn from the nodes' bounding
boxes: each node of the drawn level is its box projected onto the two axes along which the
centroids of all nodes spread most (the third axis, usually the scene's up direction, is dropped),
drawn thin and grey, so the context around the answer shows. Highlighted nodes (any level) are
drawn on top, filled, numbered and listed in a legend with their level and label. Text only, no
dependency: a browser, an agent or a notebook shows it as is.
"""

from __future__ import annotations

from html import escape
from typing import Sequence

import numpy as np

from lego_graph.errors import NodeNotFound
from lego_graph.model import SceneGraph

__all__ = ["plan_svg"]

_COLOURS = ("#e6194b", "#3cb44b", "#4363d8", "#f58231", "#911eb4", "#42d4f4", "#f032e6", "#bfef45")
_SIZE = 640  # drawing area in px
_LEGEND = 220


def plan_svg(graph: SceneGraph, highlight: Sequence[int] = (), *, level: int | None = None, title: str = "") -> str:
    """The SVG text (module docstring); `level`: the context level drawn (default the coarsest)."""
    t = graph.table
    marked = list(dict.fromkeys(int(n) for n in highlight))
    missing = [n for n in marked if n not in graph]
    if missing:
        raise NodeNotFound(f"the graph has no node {missing[0]} to highlight ({len(graph)} nodes)")
    width, height = _SIZE + _LEGEND, _SIZE + 40
    out = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{width}" height="{height}" '
           f'viewBox="0 0 {width} {height}" font-family="sans-serif" font-size="12">',
           f'<rect width="{width}" height="{height}" fill="white"/>',
           f'<text x="8" y="18" font-size="14">{escape(title)}</text>']
    if len(t.ids):
        axes = np.argsort(-np.ptp(t.centroid, axis=0))[:2]
        lo, hi = t.bbox_min[:, axes].min(0), t.bbox_max[:, axes].max(0)
        scale = (_SIZE - 20) / max(float(np.max(hi - lo)), 1e-9)

        def box(r: int) -> tuple[float, float, float, float]:
            a, b = (t.bbox_min[r, axes] - lo) * scale, (t.bbox_max[r, axes] - lo) * scale
            return 10 + a[0], 30 + (_SIZE - 20) - b[1], max(b[0] - a[0], 1.0), max(b[1] - a[1], 1.0)

        context = int(t.level.min()) if level is None else level
        for r in np.flatnonzero(t.level == context).tolist():
            x, y, w, h = box(r)
            out.append(f'<rect x="{x:.1f}" y="{y:.1f}" width="{w:.1f}" height="{h:.1f}" fill="none" '
                       f'stroke="#999" stroke-width="1"><title>#{int(t.ids[r])} {escape(t.label[r] or "")}</title></rect>')
        rows = graph.rows(np.asarray(marked, np.int64)) if marked else np.zeros(0, np.int64)
        for k, (n, r) in enumerate(zip(marked, rows.tolist())):
            x, y, w, h = box(r)
            c = _COLOURS[k % len(_COLOURS)]
            out.append(f'<rect x="{x:.1f}" y="{y:.1f}" width="{w:.1f}" height="{h:.1f}" fill="{c}" '
                       f'fill-opacity="0.35" stroke="{c}" stroke-width="2"/>')
            out.append(f'<text x="{x + 2:.1f}" y="{y + 12:.1f}" fill="{c}">{k + 1}</text>')
            out.append(f'<rect x="{_SIZE + 10}" y="{34 + 18 * k}" width="12" height="12" fill="{c}"/>')
            out.append(f'<text x="{_SIZE + 28}" y="{44 + 18 * k}">{k + 1}: #{n} level {int(t.level[r])} '
                       f'{escape(t.label[r] or "")}</text>')
        names = "xyz"
        out.append(f'<text x="8" y="{height - 6}" fill="#666">plan view: {names[axes[0]]} right, '
                   f'{names[axes[1]]} up; grey: level {context}</text>')
    out.append("</svg>")
    return "\n".join(out)
