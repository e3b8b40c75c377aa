"""Pictures of the segmentation: per-level segment renders, a colour per node, views side by side;
and query answers shown in their context (`save_answer_picture`).

A segment render of level k composites each Gaussian's node colour (its node at level k,
`SegmentTree.labels`) with the view's top-K weights (`gather_features`, the same linear rendering
the features use), over a white background; Gaussians left in the root (not clustered) are dark
grey. Colours are a fixed function of the node id (golden-ratio hues), so a node keeps its colour in
every view and every picture of the same tree.

An answer picture shows a query's answer nodes (every hit of a flat answer, the terminal node of a
chain's best path) and its context (the other nodes of that path: "the box" of "the mug on the box")
in one view, with a legend. The view is not a node's own optimal view (Sec 3.3 picks close-ups,
which cut the context away): it is the view in which the most of those nodes are visible (a node is
visible when it is the front-most Gaussian's node at 0.05 % of the pixels or more), then the one
where the least visible of them covers the most pixels. A pixel belongs to a node when its heaviest
contributor is one of the node's Gaussians.
"""

from __future__ import annotations

import colorsys
from pathlib import Path
from typing import Sequence

import numpy as np

__all__ = ["node_colors", "render_segments", "segment_grid", "save_segment_renders", "answer_view",
           "front_ids", "save_answer_picture", "render_answer"]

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


_ANSWER, _CONTEXT = (0.9, 0.15, 0.1), (0.1, 0.35, 0.95)


def _answer_groups(graph, result) -> list[tuple[str, np.ndarray, tuple[float, float, float]]]:
    """``(legend text, member Gaussians, colour)`` of the answer nodes, then of the context nodes."""
    if not result.results:
        return []
    answers = result.results if result.mode != "chain" else result.results[:1]
    out = [(f"answer: {h.path[-1].label or h.path[-1].object or 'node'} #{h.node_id} ({h.score:.2f})",
            graph.node(h.node_id).members, _ANSWER) for h in answers]
    if result.mode == "chain":
        out += [(f"context: {s.label or s.object or 'node'} #{s.node_id}", graph.node(s.node_id).members, _CONTEXT)
                for s in result.results[0].path[:-1]]
    return out


def answer_view(members: Sequence[np.ndarray], front_ids: Sequence[np.ndarray]) -> int:
    """The view (index into `front_ids`, each ``[H, W]`` the front-most Gaussian per pixel, -1 = none)
    showing the most of the nodes `members` (module docstring)."""
    best, best_key = 0, None
    for v, ids in enumerate(front_ids):
        counts = np.array([np.isin(ids, m).sum() for m in members], np.float64)
        shown = counts >= max(1.0, 0.0005 * ids.size)
        key = (int(shown.sum()), float(counts[shown].min()) if shown.any() else 0.0)
        if best_key is None or key > best_key:
            best, best_key = v, key
    return best


def save_answer_picture(path: str | Path, graph, result, image_of, front_ids: Sequence[np.ndarray],
                        view_names: Sequence[str] | None = None) -> Path:
    """Draw `result` (a `lego_graph.query.QueryResult` on `graph`) in its `answer_view`, answer nodes
    red and context nodes blue, with a legend and the query as the title; ``image_of(v) -> [H, W, 3]``
    gives a view's image (0..1). Returns the path written (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Patch

    groups = _answer_groups(graph, result)
    v = answer_view([m for _, m, _ in groups], front_ids) if groups else 0
    img = np.asarray(image_of(v), np.float32).copy()
    ids = front_ids[v]
    for _, members, colour in reversed(groups):  # answers drawn last, over their context
        inside = np.isin(ids, members) & (ids >= 0)
        img[inside] = 0.4 * img[inside] + 0.6 * np.asarray(colour, np.float32)
    fig, ax = plt.subplots(figsize=(6, 6 * img.shape[0] / img.shape[1] + 0.8), dpi=100)
    ax.imshow(np.clip(img, 0, 1), interpolation="nearest")
    ax.set_axis_off()
    name = view_names[v] if view_names is not None else f"view {v}"
    title = f"{result.query or ''!s}" + (" (no match)" if result.no_match else "")
    ax.set_title(f"{title}\n{name}", fontsize=9)
    handles = [Patch(color=c, label=t) for t, _, c in groups] or [Patch(color="white", label="no node answers")]
    ax.legend(handles=handles, loc="lower left", fontsize=7, framealpha=0.85)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, bbox_inches="tight")
    plt.close(fig)
    return path


def front_ids(run_dir: str | Path, stems: Sequence[str]) -> list[np.ndarray]:
    """Per view (image stem), ``[H, W]`` the front-most Gaussian of each pixel from the run's
    contributions stage (-1 = none); `RunDirError` when the stage is missing."""
    from lego.errors import RunDirError
    from lego.render.contributions import Contributions

    folder = Path(run_dir) / "contributions"
    if not (folder / "manifest.json").exists():
        raise RunDirError(f"{folder} holds no finished contributions stage: the answer picture needs the build's run "
                          "directory (lego build writes it)")
    return [Contributions.load(folder / f"{stem}.npz").ids[..., 0].numpy() for stem in stems]


def render_answer(path: str | Path, graph, result, scene_dir: str | Path, run_dir: str | Path) -> Path:
    """`save_answer_picture` of `result` with the images of `scene_dir` and the contributions of the
    build's `run_dir` (the version's ``scene_dir`` and ``run_dir`` parameters)."""
    from lego.scene.loaders import load_scene

    record = load_scene(scene_dir)
    stems = [Path(p).stem for p in record.image_paths]
    return save_answer_picture(path, graph, result, record.image, front_ids(run_dir, stems), stems)
