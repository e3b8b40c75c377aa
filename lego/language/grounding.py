"""View-aware language grounding: Optimal View Selection and crop embeddings (Sec 3.3).

For a segment c (a non-root node of the `SegmentTree`) and a view v the paper scores

    S(c, v) = |c_vis^v| / |c|  *  |m_c^v| / (H W)  *  IoU(m_c^v, m*)

(3D visibility x 2D coverage x semantic alignment), keeps the top-tau views, crops each image by the
best-aligned SAM mask m*, embeds the crops and average-pools them into E_c. Choices where the paper
is silent:

- **Visible Gaussians** (``c_vis^v``): the Gaussians that are one of the top-K contributors
  (`Contributions.ids`) of at least one pixel of v.
- **Projected mask** ``m_c^v`` (`project_segments`): the pixels where c holds the majority of the
  rendered weight, ``sum_k w[p, k] [g_pk in c] >= min_weight`` with ``min_weight = 0.5``, i.e. c's
  alpha-composited indicator thresholded at one half (the usual way a 3D segment is rendered to a
  binary mask). Segments of one level are disjoint, so at most one of them wins a pixel; pixels where
  no segment reaches the threshold (background, boundaries) belong to none. Computed per level for
  all segments of that level at once (one label map, then bincounts), not per (segment, view).
- **m\\***: the SAM mask of v (any granularity) with the highest IoU with ``m_c^v``.
- **tau** = 3 (`ground_segments(tau=...)`); views with S = 0 are never chosen, so a segment seen in
  fewer views gets fewer crops, and one seen in none gets no embedding (reported, not invented).
- *Deviation* — **complete views first** (``complete_first=True``): a view where ``m_c^v`` touches
  the image border shows only part of the segment, yet the coverage factor favours exactly such
  close-ups, and there m* is the mask of the visible part (a plush bear seen from up close: its
  head), so the crop names the part. The top-tau views are taken by S among the views where
  ``m_c^v`` does not touch the border, and only then among the others; ``complete_first=False`` is
  the paper's ranking by S alone.
- *Deviation* — **the crop must show the segment** (``min_iou``, default 0.2): a view is used
  only where IoU(m_c^v, m*) >= 0.2, and a segment with no such view gets no embedding. The crop is
  cut by m*, not by the segment, so where the best-aligned mask barely overlaps the segment the crop
  shows something else: a node of a few dozen Gaussians scattered over three objects (feature
  clustering's leftovers under a table leg) had IoU 0.07 with its m*, the flowerpot, was labelled
  "pot" and answered "the flowerpot next to the mug". S alone would pick such a view, since it is
  the only one. ``min_iou=0`` is the paper's rule.
- **Crops**: the bounding box of m*, pixels outside m* filled with white (``background``), as LaGa
  does rather than LangSplat's black: a cut-out object on white is the common "isolated product
  photo" in CLIP's web training data, while black reads as a dark scene; the paper does not say.
  E_c is the mean of the crop embeddings, normalised to unit length.

``docs/graph.md`` explains these choices with their figures; ``docs/deviations.md`` gives each
deviation's figure.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from lego.errors import ConfigError, MaskError, RunDirError
from lego.language.encoders import Crop, Encoder
from lego.masks.maskset import MaskSet
from lego.render.contributions import Contributions
from lego.segment import SegmentTree

__all__ = ["ViewChoice", "ViewScores", "Grounding", "project_segments", "view_scores", "ground_segments"]

_FORMAT = "lego-grounding/2"
_SCORE_FIELDS = ("score", "visibility", "coverage", "iou", "best_mask", "cut")


@dataclass(frozen=True)
class ViewChoice:
    """One optimal view of a segment and the SAM mask m* its crop was cut by."""

    view: int
    score: float  # S(c, v)
    visibility: float  # |c_vis^v| / |c|
    coverage: float  # |m_c^v| / (H W)
    iou: float  # IoU(m_c^v, m*)
    mask: int  # index of m* in the view's MaskSet
    box: tuple[int, int, int, int]  # (x0, y0, x1, y1) of m*, exclusive end


@dataclass
class ViewScores:
    """S(c, v) and its three factors for every tree node (row = node id; the root's row is 0) and view."""

    score: np.ndarray  # [n_nodes, V] float32
    visibility: np.ndarray  # [n_nodes, V] float32
    coverage: np.ndarray  # [n_nodes, V] float32
    iou: np.ndarray  # [n_nodes, V] float32, with m*
    best_mask: np.ndarray  # [n_nodes, V] int32, index of m* in view v's MaskSet, -1 = none
    cut: np.ndarray  # [n_nodes, V] bool, m_c^v touches the image border

    def top_views(self, tau: int, complete_first: bool = True, min_iou: float = 0.0) -> np.ndarray:
        """``[n_nodes, tau]`` int64 view indices by decreasing S (views where the segment is cut by the
        border after the others when `complete_first`), -1 where fewer views are eligible: S > 0 and
        IoU(m_c^v, m*) >= `min_iou`."""
        tau = min(int(tau), self.score.shape[1])
        eligible = (self.score > 0) & (self.iou >= min_iou)
        key = -self.score.astype(np.float64) + (2.0 * self.cut if complete_first else 0.0)  # S <= 1
        key[~eligible] = 3.0  # never chosen: after every other view
        order = np.argsort(key, axis=1, kind="stable")[:, :tau]
        return np.where(np.take_along_axis(eligible, order, 1), order, -1)


@dataclass
class Grounding:
    """The result of grounding: E_c for the segments seen in some view, and the views used."""

    model_id: str  # the encoder's model id (the key of the embeddings in the database)
    dim: int
    node_ids: np.ndarray  # [m] int64 tree node ids with an embedding, ascending
    embeddings: np.ndarray  # [m, dim] float32 unit rows, E_c of node_ids[i]
    views: dict[int, tuple[ViewChoice, ...]]  # every non-root node id -> its views, best first (may be empty)
    scores: ViewScores = field(repr=False)

    def embedding(self, node_id: int) -> np.ndarray | None:  # [dim] or None when the node was never seen
        i = np.searchsorted(self.node_ids, node_id)
        if i < len(self.node_ids) and self.node_ids[i] == node_id:
            return self.embeddings[i]
        return None

    def save(self, path: str | Path) -> None:
        """One ``.npz`` (no pickle): embeddings, the chosen views as columns, and the score matrices."""
        rows = [(node, c) for node, cs in sorted(self.views.items()) for c in cs]
        col = lambda f, dt: np.array([f(node, c) for node, c in rows], dt)  # noqa: E731
        np.savez_compressed(
            path, format=np.array(_FORMAT), model_id=np.array(self.model_id), dim=np.array(self.dim),
            node_ids=self.node_ids, embeddings=self.embeddings,
            all_nodes=np.array(sorted(self.views), np.int64), view_node=col(lambda n, c: n, np.int64),
            view=col(lambda n, c: c.view, np.int64), mask=col(lambda n, c: c.mask, np.int64),
            box=col(lambda n, c: c.box, np.int64).reshape(-1, 4),
            factors=col(lambda n, c: (c.score, c.visibility, c.coverage, c.iou), np.float64).reshape(-1, 4),
            **{f"scores_{k}": getattr(self.scores, k) for k in _SCORE_FIELDS},
        )

    @classmethod
    def load(cls, path: str | Path) -> "Grounding":
        try:
            with np.load(path, allow_pickle=False) as z:
                if "format" not in z or str(z["format"]) != _FORMAT:
                    raise RunDirError(f"{path} is not a grounding file (expected format {_FORMAT})")
                views: dict[int, list[ViewChoice]] = {int(n): [] for n in z["all_nodes"]}
                for n, v, m, box, f in zip(z["view_node"], z["view"], z["mask"], z["box"], z["factors"]):
                    views[int(n)].append(ViewChoice(int(v), float(f[0]), float(f[1]), float(f[2]), float(f[3]),
                                                    int(m), tuple(int(b) for b in box)))
                scores = ViewScores(**{k: z[f"scores_{k}"] for k in _SCORE_FIELDS})
                return cls(str(z["model_id"]), int(z["dim"]), z["node_ids"], z["embeddings"],
                           {n: tuple(cs) for n, cs in views.items()}, scores)
        except (OSError, ValueError, KeyError) as exc:
            raise RunDirError(f"cannot read grounding file {path}: {exc}") from None


def _progress(quiet: bool):
    from rich.console import Console
    from rich.progress import Progress

    return Progress(console=Console(stderr=True), disable=quiet, transient=True)


def _flat(contrib: Contributions) -> tuple[np.ndarray, np.ndarray]:
    H, W = contrib.shape
    ids = contrib.ids.numpy().reshape(H * W, -1)
    weights = contrib.weights.numpy().reshape(H * W, -1).astype(np.float32, copy=False)
    return ids, weights


def _project_flat(ids: np.ndarray, weights: np.ndarray, labels: np.ndarray, min_weight: float) -> np.ndarray:
    """`project_segments` on flattened ``[P, K]`` contributions -> ``[P]`` int64."""
    lab = np.where(ids >= 0, labels[np.maximum(ids, 0)], -1)  # [P, K]
    w = np.where(lab >= 0, weights, 0.0)
    first = lab[:, 0]
    best = first.astype(np.int64)
    best_w = np.where(lab == first[:, None], w, 0.0).sum(1)
    # the heaviest contributor's label is the answer when the pixel has no other label, or when it
    # already holds half of the weight (compositing weights sum to <= 1, so no label can hold more)
    settled = (best_w >= 0.5) | ((lab == first[:, None]) | (lab < 0)).all(1)
    mixed = np.flatnonzero(~settled)
    if mixed.size:  # the other pixels: weight per label, by comparing the K labels pairwise
        lm, wm = lab[mixed], w[mixed]
        share = ((lm[:, :, None] == lm[:, None, :]) * wm[:, None, :]).sum(-1)  # [Q, K]
        share = np.where(lm >= 0, share, -1.0)
        j = share.argmax(1)
        rows = np.arange(mixed.size)
        best[mixed], best_w[mixed] = lm[rows, j], share[rows, j]
    return np.where((best >= 0) & (best_w >= min_weight), best, -1)


def project_segments(contrib: Contributions, labels: np.ndarray, min_weight: float = 0.5) -> np.ndarray:
    """Render disjoint 3D segments to a 2D label map (the projected masks m_c^v of Sec 3.3).

    contrib: one view's top-K contributions; labels: ``[N]`` int, a segment label >= 0 per Gaussian
    (-1 = in no segment); a pixel gets the label holding the largest share of its rendered weight
    when that share is >= `min_weight`, else -1. Returns ``[H, W]`` int64.
    """
    labels = np.asarray(labels)
    ids, weights = _flat(contrib)
    if ids.size and ids.max() >= len(labels):
        raise RunDirError(f"contributions name Gaussian {int(ids.max())} but only {len(labels)} labels are given")
    return _project_flat(ids, weights, labels.astype(np.int64), float(min_weight)).reshape(contrib.shape)


def _level_labels(tree: SegmentTree) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """level -> (node ids [n_l], labels [N] int64: index into the node ids, -1 = no node at that level)."""
    out = {}
    for level in range(1, tree.depth + 1):
        nodes = tree.at_level(level)
        lab = np.full(tree.n_gaussians, -1, np.int64)
        for i, node in enumerate(nodes):
            lab[node.gaussians] = i
        out[level] = (np.array([n.id for n in nodes], np.int64), lab)
    return out


def view_scores(tree: SegmentTree, contributions: Sequence[Contributions], masks: Sequence[MaskSet], *,
                min_weight: float = 0.5, quiet: bool = True) -> ViewScores:
    """S(c, v) for every non-root node c and view v (Sec 3.3), vectorised over the segments of a level.

    contributions[v] and masks[v] belong to view v (same H, W); either may be a lazy sequence (each
    item is read once, in order).
    """
    if len(contributions) != len(masks):
        raise ConfigError(f"{len(contributions)} contribution maps but {len(masks)} mask sets: one of each per view")
    V, n = len(contributions), len(tree)
    out = {k: np.zeros((n, V), np.float32) for k in ("score", "visibility", "coverage", "iou")}
    best_mask = np.full((n, V), -1, np.int32)
    cut = np.zeros((n, V), bool)
    levels = _level_labels(tree)
    sizes = np.array([max(len(node.gaussians), 1) for node in tree.nodes], np.float64)
    with _progress(quiet) as progress:
        task = progress.add_task("grounding: view scores", total=V)
        for v in range(V):
            contrib, ms = contributions[v], masks[v]
            H, W = contrib.shape
            if ms.shape != (H, W):
                raise MaskError(f"view {v}: masks are {ms.shape[0]}x{ms.shape[1]} but contributions {H}x{W}")
            ids, weights = _flat(contrib)
            if ids.size and ids.max() >= tree.n_gaussians:
                raise RunDirError(f"view {v}: contributions name Gaussian {int(ids.max())} but the segment "
                                  f"tree has {tree.n_gaussians}; were they rendered from another field?")
            seen_mask = np.zeros(tree.n_gaussians, bool)
            seen_mask[ids[ids >= 0]] = True  # (np.unique would sort P*K ids: 10x slower)
            visible = np.flatnonzero(seen_mask)
            m_idx, p_idx = np.nonzero(ms.masks.reshape(len(ms), H * W))
            border = np.ones((H, W), bool)
            border[1:-1, 1:-1] = False
            border = border.reshape(-1)
            area_m = ms.areas.astype(np.float64)
            for node_ids, lab in levels.values():
                nl = len(node_ids)
                seen = lab[visible]
                vis = np.bincount(seen[seen >= 0], minlength=nl) / sizes[node_ids]
                pix = _project_flat(ids, weights, lab, min_weight)
                area_c = np.bincount(pix[pix >= 0], minlength=nl).astype(np.float64)
                rim = pix[border]
                cut[node_ids, v] = np.bincount(rim[rim >= 0], minlength=nl) > 0
                iou = np.zeros(nl)
                if len(ms):
                    keys = pix[p_idx]
                    hit = keys >= 0
                    inter = np.bincount(m_idx[hit] * nl + keys[hit], minlength=len(ms) * nl).reshape(len(ms), nl)
                    union = area_m[:, None] + area_c[None, :] - inter
                    ious = np.where(union > 0, inter / np.maximum(union, 1), 0.0)  # [M, nl]
                    best = ious.argmax(0)
                    iou = ious[best, np.arange(nl)]
                    best_mask[node_ids, v] = np.where(iou > 0, best, -1)
                cov = area_c / (H * W)
                out["visibility"][node_ids, v] = vis
                out["coverage"][node_ids, v] = cov
                out["iou"][node_ids, v] = iou
                out["score"][node_ids, v] = vis * cov * iou
            progress.advance(task)
    return ViewScores(best_mask=best_mask, cut=cut, **out)


def _box(mask: np.ndarray) -> tuple[int, int, int, int]:
    rows, cols = np.flatnonzero(mask.any(1)), np.flatnonzero(mask.any(0))
    return int(cols[0]), int(rows[0]), int(cols[-1]) + 1, int(rows[-1]) + 1


def ground_segments(tree: SegmentTree, contributions: Sequence[Contributions], masks: Sequence[MaskSet],
                    images: Callable[[int], np.ndarray] | Sequence[np.ndarray], encoder: Encoder, *,
                    tau: int = 3, background: Sequence[float] = (1.0, 1.0, 1.0), min_weight: float = 0.5,
                    complete_first: bool = True, min_iou: float = 0.2, scores: ViewScores | None = None,
                    batch_size: int = 64, quiet: bool = True) -> Grounding:
    """Embed every non-root segment of `tree` (Sec 3.3): optimal views, m* crops, mean embedding.

    images: view index -> ``[H, W, 3]`` float32 0..1 (e.g. ``SceneRecord.image``) or a sequence of
    them; only the chosen views are read, each once. scores: precomputed `view_scores` (else computed
    here). Crops are encoded `batch_size` at a time.
    """
    if isinstance(tau, bool) or not isinstance(tau, (int, np.integer)) or tau < 1:
        raise ConfigError(f"tau (views per segment) must be an int >= 1, got {tau!r}")
    bg = np.asarray(background, np.float32).reshape(-1)
    if bg.shape != (3,) or not ((bg >= 0) & (bg <= 1)).all():
        raise ConfigError(f"background must be 3 numbers in 0..1 (RGB), got {list(background)}")
    if scores is None:
        scores = view_scores(tree, contributions, masks, min_weight=min_weight, quiet=quiet)
    elif scores.score.shape != (len(tree), len(masks)):
        raise ConfigError(f"scores are for {scores.score.shape[0]} nodes x {scores.score.shape[1]} views, "
                          f"the tree has {len(tree)} nodes and there are {len(masks)} views")
    if not 0.0 <= min_iou <= 1.0:
        raise ConfigError(f"min_iou (least IoU of a segment with its crop's mask) must be in 0..1, got {min_iou!r}")
    top = scores.top_views(tau, complete_first, min_iou)
    load = images if callable(images) else images.__getitem__
    node_of_view: dict[int, list[int]] = {}
    for node, v in zip(*np.nonzero(top >= 0)):
        node_of_view.setdefault(int(top[node, v]), []).append(int(node))
    views: dict[int, list[ViewChoice]] = {node.id: [] for node in tree.nodes[1:]}
    sums = np.zeros((len(tree), encoder.dim), np.float64)
    pending: list[tuple[int, Crop]] = []

    def flush() -> None:
        if pending:
            emb = np.asarray(encoder.encode_crops([c for _, c in pending]), np.float64)
            np.add.at(sums, [node for node, _ in pending], emb)
            pending.clear()

    with _progress(quiet) as progress:
        task = progress.add_task("grounding: crops", total=len(node_of_view))
        for v in sorted(node_of_view):
            image = np.asarray(load(v), np.float32)
            ms = masks[v]
            if image.shape != (*ms.shape, 3):
                raise MaskError(f"view {v}: image is {list(image.shape)} but its masks are {ms.shape[0]}x{ms.shape[1]}")
            for node in node_of_view[v]:
                m = int(scores.best_mask[node, v])
                mask = ms.masks[m]
                x0, y0, x1, y1 = box = _box(mask)
                sub_mask = mask[y0:y1, x0:x1]
                crop = np.where(sub_mask[..., None], image[y0:y1, x0:x1], bg)
                pending.append((node, Crop(crop.astype(np.float32), v, box, sub_mask.copy())))
                views[node].append(ViewChoice(
                    view=v, score=float(scores.score[node, v]), visibility=float(scores.visibility[node, v]),
                    coverage=float(scores.coverage[node, v]), iou=float(scores.iou[node, v]), mask=m, box=box,
                ))
                if len(pending) >= batch_size:
                    flush()
            progress.advance(task)
        flush()
    counts = (top >= 0).sum(1)
    grounded = np.flatnonzero(counts > 0)
    emb = sums[grounded] / counts[grounded, None]
    emb /= np.maximum(np.linalg.norm(emb, axis=1, keepdims=True), 1e-12)
    ordered = {node: tuple(sorted(vs, key=lambda c: -c.score)) for node, vs in views.items()}
    return Grounding(model_id=encoder.model_id, dim=int(encoder.dim), node_ids=grounded.astype(np.int64),
                     embeddings=emb.astype(np.float32), views=ordered, scores=scores)
