"""Metrics of the level stage on scenes with ground truth (the synthetic world), and the comparison
of LEGO's local-peak levels (Sec 3.1) with the granularity-based and scale-based baselines.

Every mask is first matched to the ground-truth node it best explains
(`lego.synthetic.groundtruth.GroundTruth.match_mask`: highest IoU over the nodes of every depth);
a mask whose best IoU is below ``min_iou`` (a spurious or merged mask) belongs to no node and is not
scored. Masks a method drops (level 0) are not scored either; their count is reported.

- **View consistency**: for each node matched by masks of at least two views, the share of its
  masks that get its most common level; the macro mean over those nodes (``view_consistency``) and
  the share over all their masks (``view_consistency_pooled``).
- **Level agreement**: the adjusted mutual information (sklearn) between a mask's level and the
  ground-truth depth of its node (1 = object, 2 = part, ...: depth relative to the region's object,
  since objects are the tree's depth-1 nodes). AMI ignores how levels are numbered.
- ``depth_accuracy``: the share of scored masks whose level equals that depth, for reading.

The scale baseline's thresholds are `global_scale_thresholds` (1-D k-means of ln s) of
the very scales LEGO lifted, with as many levels as LEGO found: it differs from LEGO only in being
global.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from lego.errors import ConfigError, MaskError, SceneError

__all__ = ["LevelMetrics", "LevelReport", "match_masks", "truth_levels", "score_levels", "evaluate_levels",
           "load_level_inputs", "granularity_levels", "scale_levels",
           "global_scale_thresholds", "METHODS"]

METHODS = ("lego", "granularity", "scale")


@dataclass
class LevelMetrics:
    """Scores of one method's levels on one scene."""

    method: str
    view_consistency: float  # macro mean over nodes seen in >= 2 views
    view_consistency_pooled: float  # over all masks of those nodes
    level_agreement: float  # AMI(level, ground-truth depth) over scored masks
    depth_accuracy: float  # share of scored masks with level == ground-truth depth
    n_nodes: int  # nodes scored for view consistency
    n_masks: int  # masks scored (matched, level > 0)
    n_dropped: int  # matched masks the method gave level 0
    n_levels: int  # distinct levels among scored masks


@dataclass
class LevelReport:
    """LEGO and the baselines on one scene, with the assignment's timing."""

    metrics: dict[str, LevelMetrics]
    n_views: int
    n_masks: int  # all masks of all views
    n_matched: int  # masks with a node at IoU >= min_iou
    n_levels: int  # LEGO's L
    seconds: float  # wall time of `assign_levels`
    masks_per_second: float
    thresholds: list[float] = field(default_factory=list)  # scale baseline, descending
    params: dict = field(default_factory=dict)

    def to_json(self) -> dict:
        out = asdict(self)
        out["metrics"] = {k: asdict(v) for k, v in self.metrics.items()}
        return out


def match_masks(masks, truth, min_iou: float = 0.5) -> list[np.ndarray]:
    """Per view ``[M_v]`` int64: the ground-truth node each mask belongs to, -1 for none."""
    out = []
    for v, ms in enumerate(masks):
        node = np.full(len(ms), -1, np.int64)
        for m in range(len(ms)):
            match = truth.match_mask(v, ms.masks[m])
            if match.node > 0 and match.iou >= min_iou:
                node[m] = match.node
        out.append(node)
    return out


def truth_levels(levels: list[np.ndarray], matches: list[np.ndarray], truth) -> list[np.ndarray]:
    """Per view ``[M_v]`` int64: the ground-truth depth of each mask's node (`match_masks`), and the
    given level (``levels``, per view) for the masks that match no node. These are the levels a
    perfect level stage would give; the feature field and the tree trained from them measure what
    those later stages can do on their own (``lego eval segments --levels truth``)."""
    if len(levels) != len(matches):
        raise SceneError(f"{len(levels)} level arrays for {len(matches)} views")
    depth = np.array([n.depth for n in truth.nodes], np.int64)
    return [np.where(m > 0, depth[np.maximum(m, 0)], np.asarray(lv, np.int64)) for lv, m in zip(levels, matches)]


def score_levels(levels: list[np.ndarray], matches: list[np.ndarray], truth, method: str = "") -> LevelMetrics:
    """View consistency and level agreement of `levels` (per view ``[M_v]``, 0 = dropped)."""
    from sklearn.metrics import adjusted_mutual_info_score

    if len(levels) != len(matches):
        raise SceneError(f"{len(levels)} level arrays for {len(matches)} views")
    view = np.concatenate([np.full(len(m), v) for v, m in enumerate(matches)]) if matches else np.zeros(0, int)
    node = np.concatenate(matches) if matches else np.zeros(0, np.int64)
    level = np.concatenate([np.asarray(x, np.int64) for x in levels]) if levels else np.zeros(0, np.int64)
    if level.shape != node.shape:
        raise SceneError(f"{level.size} levels for {node.size} masks")
    matched = node > 0
    dropped = int((matched & (level <= 0)).sum())
    keep = matched & (level > 0)
    view, node, level = view[keep], node[keep], level[keep]
    depth = np.array([truth.nodes[n].depth for n in node], np.int64)
    shares, total, agree = [], 0, 0
    for n in np.unique(node):
        sel = node == n
        if np.unique(view[sel]).size < 2:
            continue
        modal = np.bincount(level[sel]).max()
        shares.append(modal / sel.sum())
        total += int(sel.sum())
        agree += int(modal)
    return LevelMetrics(
        method=method,
        view_consistency=float(np.mean(shares)) if shares else float("nan"),
        view_consistency_pooled=agree / total if total else float("nan"),
        level_agreement=float(adjusted_mutual_info_score(depth, level)) if level.size else float("nan"),
        depth_accuracy=float((level == depth).mean()) if level.size else float("nan"),
        n_nodes=len(shares), n_masks=int(level.size), n_dropped=dropped, n_levels=int(np.unique(level).size),
    )


def granularity_levels(masks: list) -> list[np.ndarray]:
    """Baseline: level = SAM's granularity tag + 1 (whole 1, part 2, subpart 3), as LangSplat / THGS.

    Masks without a tag (-1) are dropped (level 0).
    """
    return [np.where(m.granularity >= 0, m.granularity.astype(np.int64) + 1, 0) for m in masks]


def scale_levels(masks: list, scales: list[np.ndarray], thresholds) -> list[np.ndarray]:
    """Baseline: one set of global scale thresholds for the whole scene, as GARField / SAGA.

    thresholds: scale boundaries (linear units, any order); a mask's level is 1 + the number of
    thresholds above its scale (larger than every threshold -> level 1). Masks with a nan scale
    (dropped by `assign_levels`) get level 0. ``scales[v]`` is ``[M_v]``.
    """
    th = np.sort(np.asarray(thresholds, dtype=np.float64).reshape(-1))
    if len(scales) != len(masks):
        raise MaskError(f"{len(scales)} scale arrays for {len(masks)} mask sets")
    out = []
    for v, (m, s) in enumerate(zip(masks, scales)):
        s = np.asarray(s, dtype=np.float64)
        if s.shape != (len(m),):
            raise MaskError(f"view {v}: {s.shape[0]} scales for {len(m)} masks")
        lv = 1 + th.size - np.searchsorted(th, s, side="right")
        out.append(np.where(np.isfinite(s), lv, 0).astype(np.int64))
    return out


def global_scale_thresholds(scales: list[np.ndarray], n_levels: int, iterations: int = 100) -> np.ndarray:
    """Thresholds for `scale_levels`: 1-D k-means of ln s over the whole scene with `n_levels`
    clusters (initialised at quantiles), cut at the midpoints between consecutive centres. Given
    LEGO's L, the baseline has as many levels as LEGO and differs only in being global.
    Returns the thresholds, descending (linear units).
    """
    if isinstance(n_levels, bool) or not isinstance(n_levels, (int, np.integer)) or n_levels < 1:
        raise ConfigError(f"n_levels must be an integer >= 1, got {n_levels!r}")
    s = np.concatenate([np.asarray(x, np.float64).reshape(-1) for x in scales]) if scales else np.zeros(0)
    ls = np.log(s[np.isfinite(s) & (s > 0)])
    k = min(int(n_levels), np.unique(ls).size)
    if k <= 1:
        return np.zeros(0)
    centres = np.quantile(ls, (np.arange(k) + 0.5) / k)
    for _ in range(iterations):
        label = np.argmin(np.abs(ls[:, None] - centres[None]), 1)
        new = np.array([ls[label == c].mean() if (label == c).any() else centres[c] for c in range(k)])
        if np.allclose(new, centres):
            break
        centres = new
    centres = np.sort(centres)[::-1]
    return np.exp(0.5 * (centres[1:] + centres[:-1]))


def evaluate_levels(masks, contributions, cameras, means, truth, params=None, min_iou: float = 0.5,
                    quiet: bool = True, matches: list[np.ndarray] | None = None) -> LevelReport:
    """Assign levels with LEGO (timed) and score it and both baselines on the same masks.

    masks / contributions: per view; cameras: `Cameras`; means ``[N, 3]``; truth: `GroundTruth`.
    `matches` (from `match_masks`) may be passed to score several parameter sets without re-matching.
    """
    from lego.config import LevelParams
    from lego.levels import assign_levels

    params = LevelParams() if params is None else params
    if matches is None:
        matches = match_masks(masks, truth, min_iou)
    t0 = time.perf_counter()
    out = assign_levels(masks, contributions, cameras, means, params, quiet=quiet)
    seconds = time.perf_counter() - t0
    thresholds = global_scale_thresholds(out.scales, max(out.n_levels, 1))
    lv = {
        "lego": out.levels,
        "granularity": granularity_levels(masks),
        "scale": scale_levels(masks, out.scales, thresholds),
    }
    n_masks = sum(len(m) for m in masks)
    return LevelReport(
        metrics={k: score_levels(v, matches, truth, k) for k, v in lv.items()},
        n_views=len(masks), n_masks=n_masks, n_matched=int(sum((m > 0).sum() for m in matches)),
        n_levels=out.n_levels, seconds=seconds, masks_per_second=n_masks / max(seconds, 1e-9),
        thresholds=[float(t) for t in thresholds], params=params.to_dict(),
    )


def load_level_inputs(scene_dir: str | Path, contributions_dir: str | Path | None = None, quiet: bool = True):
    """Masks, contributions, cameras, Gaussian means and ground truth of a `lego synth` scene.

    Contributions are read from `contributions_dir` (every view's ``<stem>.npz``, `Contributions.save`;
    `SceneError` if one is missing) or, without it, from ``SCENE_DIR/contributions`` when that holds
    every view, otherwise rendered with `lego.render.rasterize.render_contributions` (top-16).
    """
    from lego.render.contributions import Contributions
    from lego.scene.loaders import load_scene
    from lego.synthetic.io import load_ground_truth, load_masks

    scene_dir = Path(scene_dir)
    record = load_scene(scene_dir)
    if record.gaussians is None:
        raise SceneError(f"{scene_dir} has no Gaussian field (gaussians.ply): level lifting needs one")
    truth = load_ground_truth(scene_dir)
    names = list(record.cameras.names)
    if names != truth.view_names:
        raise SceneError(f"{scene_dir}: the cameras ({len(names)} views) and gt.json ({len(truth.view_names)} views) "
                         f"list different views; regenerate the scene with `lego synth`")
    masks = load_masks(scene_dir)
    cdir = Path(contributions_dir) if contributions_dir is not None else scene_dir / "contributions"
    missing = [n for n in names if not (cdir / f"{n}.npz").is_file()]
    if contributions_dir is not None and missing:
        why = ("does not exist" if not cdir.exists() else "is a file, not a folder" if not cdir.is_dir()
               else f"lacks {len(missing)} of the {len(names)} views' contributions (first {missing[0]}.npz)")
        raise SceneError(f"contributions folder {cdir} {why}: give a folder with a <view>.npz per view (a build's "
                         f"RUN/contributions), or leave it out to use SCENE_DIR/contributions or render them")
    if not missing:
        contributions = [Contributions.load(cdir / f"{n}.npz") for n in names]
    else:
        from lego.render.rasterize import render_contributions

        contributions = render_contributions(record.gaussians, record.cameras, top_k=16, quiet=quiet)
    return masks, contributions, record.cameras, record.gaussians.means, truth
