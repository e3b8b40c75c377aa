"""The LERF-OVS evaluation of a scene graph: text-queried segmentation mIoU and localisation accuracy.

Labels (LangSplat's annotations of LERF scenes, one JSON per labelled frame, LabelMe-like)::

    {"info": {"name": "frame_00053.jpg", "width": W, "height": H},
     "objects": [{"category": "coffee mug", "segmentation": [[x, y], ...], "bbox": [x1, y1, x2, y2]}, ...]}

A category's ground truth in a frame is the union of its objects' polygons (filled with integer
vertex coordinates, as LangSplat does) and the list of their boxes. ``info.name``'s stem names the
scene view (image stem); the view is rendered at the label's size (intrinsics rescaled).

Per frame and category, with the text embedded by the graph's own model (Supp B, "Evaluation
Protocols", for LERF-OVS: grounded CLIP features, no scene graph traversal, no LLM):

1. cosine S_n of the text with every embedded node of the top three levels;
2. the level holding the best node *visible in the frame* (rendered weight of at least one pixel),
   S_max, is selected; every node of that level with S >= 0.9 S_max is matched (`lego_graph.query`'s
   flat rule: the threshold is S_max itself when S_max <= 0);
3. segmentation: the matched nodes' Gaussians are rendered (per-pixel sum of their top-K weights,
   `lego.render.contributions`), and the map goes through LangSplat's evaluation steps
   (``eval/evaluate_iou_loc.py``): smoothing (the mean of the map and its 30 x 30 box filter),
   min-max normalisation to [-1, 1] clipped to [0, 1], threshold 0.4, a 7 x 7 majority filter;
   IoU with the ground-truth mask;
4. localisation: the similarity map of the selected level (per pixel, the weights times the cosine
   of each contributor's node) is box filtered (30 x 30) and its maximum taken; a hit when a pixel of
   that maximum lies in one of the category's boxes.

mIoU is the mean IoU over every (frame, category); the localisation accuracy is the share of hits.
Where LangSplat selects the level per query by the largest smoothed relevancy, here the level is
the one of S_max (step 2), as the paper says; LangSplat's relevancy with canonical negatives is not
used: the paper scores clusters by plain cosine.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from lego.errors import ConfigError, SceneError

__all__ = ["LerfFrame", "read_lerf_labels", "lerf_masks", "evaluate_lerf", "SMOOTH_PX", "MAJORITY_PX",
           "MASK_THRESHOLD"]

SMOOTH_PX = 30  # LangSplat's box filter (relevancy smoothing and localisation)
MAJORITY_PX = 7  # LangSplat's `smooth`: the majority of the 7 x 7 window
MASK_THRESHOLD = 0.4  # LangSplat's --mask_thresh


@dataclass
class LerfFrame:
    name: str  # info.name, e.g. "frame_00053.jpg"
    width: int
    height: int
    objects: list[tuple[str, list[tuple[float, float]], tuple[float, float, float, float]]]  # category, polygon, bbox
    path: Path

    @property
    def categories(self) -> list[str]:
        return list(dict.fromkeys(c for c, _, _ in self.objects))


def _number(value, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not np.isfinite(value):
        raise SceneError(f"{where} must be a number, got {value!r}")
    return float(value)


def _read_frame(path: Path) -> LerfFrame:
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise SceneError(f"cannot read LERF label file {path}: {exc}") from None
    info = data.get("info") if isinstance(data, dict) else None
    if not isinstance(info, dict) or not isinstance(info.get("name"), str):
        raise SceneError(f"{path}: a LERF label file needs info.name (the frame's image), info.width and info.height")
    size = [info.get("width"), info.get("height")]
    if not all(isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in size):
        raise SceneError(f"{path}: info.width and info.height must be positive integers, got {size}")
    objects = data.get("objects")
    if not isinstance(objects, list):
        raise SceneError(f"{path}: 'objects' must be a list of labelled objects")
    out = []
    for i, obj in enumerate(objects):
        where = f"{path}: objects[{i}]"
        if not isinstance(obj, dict) or not isinstance(obj.get("category"), str) or not obj["category"].strip():
            raise SceneError(f"{where} needs a category (the text query)")
        poly, box = obj.get("segmentation"), obj.get("bbox")
        if not isinstance(poly, list) or len(poly) < 3 or not all(isinstance(p, list) and len(p) == 2 for p in poly):
            raise SceneError(f"{where}.segmentation must be a polygon, a list of at least 3 [x, y] points")
        flat = [v for item in box for v in (item if isinstance(item, list) else [item])] if isinstance(box, list) else []
        if len(flat) != 4:
            raise SceneError(f"{where}.bbox must be [x1, y1, x2, y2]")
        points = [(_number(x, f"{where}.segmentation"), _number(y, f"{where}.segmentation")) for x, y in poly]
        out.append((obj["category"], points, tuple(_number(v, f"{where}.bbox") for v in flat)))
    return LerfFrame(info["name"], size[0], size[1], out, path)


def read_lerf_labels(folder: str | Path) -> list[LerfFrame]:
    """Every ``*.json`` label file of `folder`, in name order (`SceneError` names a bad file)."""
    folder = Path(folder)
    if not folder.is_dir():
        raise SceneError(f"LERF labels {folder}: no such folder (one JSON file per labelled frame)")
    frames = [_read_frame(p) for p in sorted(folder.glob("*.json"))]
    if not frames:
        raise SceneError(f"LERF labels {folder} hold no .json label file")
    return frames


def lerf_masks(frame: LerfFrame) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """category -> (ground-truth mask ``[H, W]`` bool, boxes ``[n, 4]`` x1 y1 x2 y2)."""
    from PIL import Image, ImageDraw

    out: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for category, poly, box in frame.objects:
        canvas = Image.new("L", (frame.width, frame.height), 0)
        ImageDraw.Draw(canvas).polygon([(int(x), int(y)) for x, y in poly], fill=1, outline=1)
        mask = np.asarray(canvas, bool)
        if category in out:
            old, boxes = out[category]
            out[category] = (old | mask, np.vstack([boxes, np.asarray(box)[None]]))
        else:
            out[category] = (mask, np.asarray(box, np.float64)[None])
    return out


def _smooth(x: np.ndarray) -> np.ndarray:
    """LangSplat's 30 x 30 mean filter (cv2.filter2D's default border: reflect without the edge)."""
    from scipy.ndimage import uniform_filter

    return uniform_filter(x.astype(np.float64), size=SMOOTH_PX, mode="mirror")


def segmentation_mask(rendered: np.ndarray, threshold: float = MASK_THRESHOLD) -> np.ndarray:
    """Step 3's chain on a rendered map ``[H, W]`` -> a bool mask (see the module docstring)."""
    from scipy.ndimage import uniform_filter

    smoothed = 0.5 * (rendered + _smooth(rendered))
    span = smoothed - smoothed.min()
    normalised = np.clip(span / (span.max() + 1e-9) * 2.0 - 1.0, 0.0, 1.0)
    mask = normalised > threshold
    return uniform_filter(mask.astype(np.float64), size=MAJORITY_PX, mode="nearest") > 0.5


def _level_nodes(graph, model_id: str, levels: Sequence[int], n_gaussians: int):
    """Per level: (node of each Gaussian [N] as a row into the level's embedded nodes, or -1; node ids
    [m]; embeddings [m, d])."""
    out = {}
    for level in levels:
        ids, vectors = graph.embedding_matrix(model_id, levels=[level])
        owner = np.full(n_gaussians, -1, np.int64)
        for row, node_id in enumerate(ids):
            owner[graph.node(int(node_id)).members] = row
        out[level] = (owner, ids, vectors)
    return out


def evaluate_lerf(graph, scene_dir: str | Path, labels: str | Path, *, gaussians: str | Path | None = None,
                  encoder=None, model_id: str | None = None, levels: int = 3, ratio: float = 0.9,
                  threshold: float = MASK_THRESHOLD, top_k: int = 16) -> dict[str, Any]:
    """Score `graph` (built from `scene_dir`'s field) on the LERF-OVS labels in `labels` (see the
    module docstring). encoder: a `lego_graph` text encoder (default: the one registered for the
    graph's model). Returns the summary and one row per (frame, category)."""
    import torch

    from lego.eval.scene import _check_graph
    from lego.render.rasterize import render_contributions
    from lego.scene.cameras import Cameras
    from lego.scene.loaders import load_scene
    from lego.scene.ply import read_ply
    from lego_graph.encoders import encode_texts, resolve_text_encoder
    from lego_graph.query import default_model

    if not 0 < ratio <= 1 or not 0 <= threshold < 1 or levels < 1:
        raise ConfigError(f"ratio must be in (0, 1], threshold in [0, 1) and levels >= 1, got {ratio}, {threshold}, "
                          f"{levels}")
    frames = read_lerf_labels(labels)
    record = load_scene(scene_dir)
    field = read_ply(gaussians) if gaussians is not None else record.gaussians
    if field is None:
        raise SceneError(f"{scene_dir} has no Gaussian field: pass the PLY the graph was built from (--gaussians)")
    means = field.means.numpy()
    _check_graph(graph, means, Path(scene_dir), "the graph", "evaluate it on the scene it was built from")
    names = {n: v for v, n in enumerate(record.cameras.names)}
    views = []
    for f in frames:
        stem = Path(f.name).stem
        if stem not in names:
            raise SceneError(f"{f.path}: frame {f.name!r} is no view of {scene_dir} (its views: "
                             f"{', '.join(list(names)[:5])}{' ...' if len(names) > 5 else ''})")
        views.append(names[stem])
    model_id = model_id or default_model(graph)
    encoder = encoder or resolve_text_encoder(model_id, dim=graph.embedding_dims.get(model_id))
    chosen_levels = sorted({int(n.level) for n in graph.nodes.values() if model_id in n.embeddings})[:levels]
    per_level = _level_nodes(graph, model_id, chosen_levels, len(means))
    categories = sorted({c for f in frames for c in f.categories})
    text = dict(zip(categories, encode_texts(encoder, categories)))

    cams = record.cameras
    Ks = cams.Ks[views].clone()
    for i, f in enumerate(frames):  # intrinsics for the label's image size
        w, h = cams.size(views[i])
        Ks[i, 0] *= f.width / w
        Ks[i, 1] *= f.height / h
    label_cams = Cameras(cams.viewmats[views], Ks, torch.tensor([f.width for f in frames]),
                         torch.tensor([f.height for f in frames]), [f.name for f in frames])
    contributions = render_contributions(field, label_cams, top_k=top_k, quiet=True)
    rows = []
    for f, c in zip(frames, contributions):
        ids, weights = c.ids.numpy(), c.weights.numpy()  # [H, W, K]
        valid = ids >= 0
        for category, (gt, boxes) in lerf_masks(f).items():
            best = None  # (s_max, level, owner rows of the pixels' contributors, scores)
            for level in chosen_levels:
                owner, node_ids, vectors = per_level[level]
                if not len(node_ids):
                    continue
                scores = vectors @ text[category]
                rows_px = np.where(valid, owner[np.where(valid, ids, 0)], -1)
                seen = np.bincount(rows_px[rows_px >= 0], weights=weights[rows_px >= 0], minlength=len(node_ids)) >= 1
                if not seen.any():
                    continue
                s_max = float(scores[seen].max())
                if best is None or s_max > best[0]:
                    best = (s_max, level, rows_px, scores, node_ids)
            if best is None:
                rows.append({"frame": f.name, "category": category, "iou": 0.0, "hit": False, "level": None,
                             "s_max": None, "nodes": []})
                continue
            s_max, level, rows_px, scores, node_ids = best
            matched = scores >= min(ratio * s_max, s_max)
            hit_px = rows_px >= 0
            in_match = np.zeros(rows_px.shape, bool)
            in_match[hit_px] = matched[rows_px[hit_px]]
            seg = segmentation_mask((weights * in_match).sum(-1))
            union = np.logical_or(seg, gt).sum()
            iou = float(np.logical_and(seg, gt).sum() / union) if union else 0.0
            similarity = np.zeros(rows_px.shape)
            similarity[hit_px] = scores[rows_px[hit_px]]
            located = _smooth((weights * similarity).sum(-1))
            ys, xs = np.nonzero(located == located.max())
            hit = bool(any(((xs >= min(b[0], b[2])) & (xs <= max(b[0], b[2])) & (ys >= min(b[1], b[3]))
                            & (ys <= max(b[1], b[3]))).any() for b in boxes))
            rows.append({"frame": f.name, "category": category, "iou": round(iou, 6), "hit": hit, "level": level,
                         "s_max": round(s_max, 6), "nodes": [int(i) for i in node_ids[matched]]})
    return {
        "frames": len(frames), "queries": len(rows), "model": model_id, "levels": chosen_levels,
        "mIoU": round(float(np.mean([r["iou"] for r in rows])), 6),
        "localization_accuracy": round(float(np.mean([r["hit"] for r in rows])), 6),
        "protocol": {"ratio": ratio, "threshold": threshold, "smooth_px": SMOOTH_PX, "majority_px": MAJORITY_PX,
                     "top_k": top_k},
        "results": rows,
    }
