"""Metrics of the segmentation stage (Sec 3.2) on scenes with ground truth (the synthetic world), the
end-to-end run that produces a tree from a `lego synth` scene, and the loss ablation (Table 5).

The run, reusing every stage as the pipeline does: scene -> top-K contributions -> levels
(`lego.levels.assign_levels`) -> per-view dense-indicator supervision
(`lego.indicator.ViewSupervision.build`) -> identity features (`lego.features.train_features`) ->
tree (`lego.segment.build_tree` on `segmentable_gaussians`, with the Gaussian means).

Metrics (the ground truth uses the same deepest-ancestor rule as `SegmentTree.labels`, so at every
depth both sides are partitions). Levels are scored from 1 to the deeper of the tree and the ground
truth: a tree level deeper than the ground truth is scored against its deepest level (whose cells
are carried down), a ground-truth depth the tree lacks against the tree's deepest cells.

- **3D mIoU per level k** (``miou3d``, the headline): the tree's level-k labels and the ground-truth
  nodes at depth k (`GroundTruth.gaussians_at`) are compared over **every** Gaussian; clusters are
  matched one-to-one to ground-truth nodes by the Hungarian algorithm on IoU
  (`scipy.optimize.linear_sum_assignment`), and the mean IoU over the ground-truth nodes counts an
  unmatched node as 0. The root is never a candidate cluster, so a Gaussian left without a segment
  (in the root) counts against its ground-truth node. ``miou3d_clustered`` (secondary: the figure
  before every Gaussian was counted) is the same over the Gaussians that entered clustering only
  (see `segmentable_gaussians`); ``clustered`` is their share.
- **Precision and recall at IoU >= 0.5 per level k**: with the matching above, ``precision`` is the
  share of the tree's level-k cells (root excluded) matched to a ground-truth node at IoU >= 0.5,
  ``recall`` the share of the ground-truth nodes so matched. Over-segmentation (many small
  clusters) lowers the precision; under-segmentation lowers the recall and the mIoU.
- **Rendered 2D mIoU per level k**: each pixel takes the level-k node with the largest summed
  compositing weight among its top-K contributors; with the 3D matching above (one identity across
  views), each visible ground-truth node's IoU with its matched cluster's pixels, averaged over the
  nodes of each view, then over views.
- **Depth**: the tree's deepest level versus the ground truth's, and nodes per level on both sides.

``levels="truth"`` (``lego eval segments --levels truth``) trains the same features and tree from
the ground-truth depth of every mask that matches a node, instead of the level stage's levels: the
gap between the two runs is the level stage's share of the segmentation error, and the truth run's
own figures bound what the feature field and the tree reach with perfect levels.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from lego.errors import ConfigError, SceneError

__all__ = [
    "LevelScore", "SegmentMetrics", "MATCH_IOU", "SegmentInputs", "SegmentRun", "ABLATIONS",
    "match_clusters", "score_tree", "render_labels", "load_segment_inputs", "run_segmentation",
    "evaluate_segments", "LEVEL_SOURCES",
]

# The paper's Table 5 rows: name -> FeatureConfig changes.
ABLATIONS: dict[str, dict] = {
    "full": {},
    "no_reweight": {"reweight": False},
    "no_pos": {"pos_loss": False},
    "no_norm": {"normalise": False},
    "stepwise_inheritance": {"inherit": "stepwise"},  # below l* a pixel drops one of its level-l* masks per level
    "paper_inheritance": {"inherit": "all"},  # Supp A.1's inheritance: every level-l* mask
    "sam_masks": {"min_view_support": 0.0},  # SAM's masks as they are, leaks included (lego.masks.consensus)
    "all_levels": {"level_sampling": "all"},  # every view draws from every level in use (Supp B)
}


MATCH_IOU = 0.5  # a tree cell and a ground-truth node match at this IoU or more (precision, recall)


@dataclass
class LevelScore:
    level: int
    miou3d: float  # over every Gaussian (one left in the root counts against its node)
    precision: float  # share of the tree's cells matched at IoU >= MATCH_IOU
    recall: float  # share of the ground-truth nodes matched at IoU >= MATCH_IOU
    miou3d_clustered: float  # over the clustered Gaussians only (secondary)
    miou2d: float  # rendered, over the views
    gt_nodes: int  # ground-truth partition cells at this depth
    clusters: int  # tree partition cells at this level, root excluded (leaves above carried down)


@dataclass
class SegmentMetrics:
    levels: list[LevelScore]
    tree_depth: int
    gt_depth: int
    clustered: float  # share of the Gaussians that entered clustering
    n_nodes: int  # tree nodes (root included)

    @property
    def mean_miou3d(self) -> float:
        return self._mean("miou3d")

    @property
    def mean_miou2d(self) -> float:
        return self._mean("miou2d")

    @property
    def mean_precision(self) -> float:
        return self._mean("precision")

    @property
    def mean_recall(self) -> float:
        return self._mean("recall")

    @property
    def mean_miou3d_clustered(self) -> float:
        return self._mean("miou3d_clustered")

    def _mean(self, key: str) -> float:
        return float(np.mean([getattr(s, key) for s in self.levels])) if self.levels else 0.0

    def to_json(self) -> dict:
        return {**dataclasses.asdict(self), "mean_miou3d": self.mean_miou3d, "mean_miou2d": self.mean_miou2d,
                "mean_precision": self.mean_precision, "mean_recall": self.mean_recall,
                "mean_miou3d_clustered": self.mean_miou3d_clustered}


def match_clusters(pred: np.ndarray, truth: np.ndarray, exclude: tuple[int, ...] = (0,)) -> tuple[dict[int, int], dict[int, float]]:
    """Hungarian matching of predicted clusters to ground-truth cells over the same items.

    pred, truth: ``[n]`` int labels; predicted labels in `exclude` (the root) are never matched.
    Returns ``(match, iou)``: ground-truth id -> matched predicted id (absent when unmatched), and
    ground-truth id -> IoU of the match (0.0 when unmatched), for every ground-truth id present.
    """
    from scipy.optimize import linear_sum_assignment

    g_ids, g_inv = np.unique(truth, return_inverse=True)
    p_ids, p_inv = np.unique(pred, return_inverse=True)
    inter = np.zeros((g_ids.size, p_ids.size), dtype=np.float64)
    np.add.at(inter, (g_inv, p_inv), 1.0)
    union = inter.sum(1, keepdims=True) + inter.sum(0, keepdims=True) - inter
    iou = np.where(union > 0, inter / np.maximum(union, 1), 0.0)
    iou[:, np.isin(p_ids, exclude)] = 0.0
    rows, cols = linear_sum_assignment(-iou)
    match, score = {}, {int(g): 0.0 for g in g_ids}
    for r, c in zip(rows, cols):
        if iou[r, c] > 0:
            match[int(g_ids[r])] = int(p_ids[c])
            score[int(g_ids[r])] = float(iou[r, c])
    return match, score


def render_labels(labels: np.ndarray, contributions) -> np.ndarray:
    """``[H, W]`` int64: per pixel, the label (of ``labels [N]``) with the largest summed weight among
    the pixel's top-K contributors; -1 where the pixel has none."""
    import torch

    H, W = contributions.shape
    ids = contributions.ids.reshape(H * W, -1).long()
    w = torch.where(ids >= 0, contributions.weights.reshape(H * W, -1), torch.zeros(()))
    lab = torch.where(ids >= 0, torch.from_numpy(np.asarray(labels, np.int64))[ids.clamp_min(0)], -1)  # [P, K]
    votes = ((lab[:, :, None] == lab[:, None, :]) * w[:, None, :]).sum(-1)  # [P, K] weight of each slot's label
    best = lab.gather(1, votes.argmax(1, keepdim=True))[:, 0]
    best[(ids < 0).all(1)] = -1
    return best.reshape(H, W).numpy()


def score_tree(tree, truth, include: np.ndarray, contributions: list, views: list[int] | None = None) -> SegmentMetrics:
    """Per-level 3D mIoU, precision and recall, and rendered 2D mIoU of `tree` against `truth` (see
    the module docstring), levels 1 to the deeper of the two.

    include: ``[N]`` bool, the Gaussians that entered clustering (for ``miou3d_clustered``);
    contributions: per view of `truth` (its view order); views: those scored in 2D (default all).
    """
    if tree.n_gaussians != truth.n_gaussians:
        raise SceneError(f"the tree has {tree.n_gaussians} Gaussians, the ground truth {truth.n_gaussians}")
    views = list(range(len(contributions))) if views is None else views
    scores = []
    for k in range(1, max(truth.max_depth, tree.depth) + 1):
        pred, gt = tree.labels(k), truth.gaussians_at(k)
        match, iou_all = match_clusters(pred, gt)
        _, iou_in = match_clusters(pred[include], gt[include])
        hits = sum(iou_all[g] >= MATCH_IOU for g in match)
        cells = int(np.unique(pred[pred != 0]).size)
        per_view = []
        for v in views:
            gt_map = truth.view_map(v, k)
            pr_map = render_labels(pred, contributions[v])
            visible = [int(g) for g in np.unique(gt_map) if g >= 0]
            ious = []
            for g in visible:
                a = gt_map == g
                b = pr_map == match[g] if g in match else np.zeros_like(a)
                ious.append((a & b).sum() / max((a | b).sum(), 1))
            if ious:
                per_view.append(float(np.mean(ious)))
        scores.append(LevelScore(
            level=k, miou3d=float(np.mean(list(iou_all.values()))), precision=hits / cells if cells else 0.0,
            recall=hits / len(iou_all), miou3d_clustered=float(np.mean(list(iou_in.values()))) if iou_in else 0.0,
            miou2d=float(np.mean(per_view)) if per_view else 0.0, gt_nodes=int(np.unique(gt).size), clusters=cells,
        ))
    return SegmentMetrics(scores, tree.depth, truth.max_depth, float(include.mean()), len(tree))


@dataclass
class SegmentInputs:
    """What the feature stage consumes for one scene, with the ground truth to score it."""

    record: object  # lego.scene.record.SceneRecord (cameras, Gaussians, images)
    contributions: list  # [V] Contributions
    masks: list  # [V] MaskSet
    levels: list  # [V] [M_v] int64 mask levels (lego.levels.assign_levels)
    n_levels: int  # levels in use (from the level stage)
    mutual: object  # [T, T] bool the level stage's mutual groups (lego.levels.LevelDiagnostics.mutual)
    truth: object  # lego.synthetic.groundtruth.GroundTruth
    seconds: dict = field(default_factory=dict)
    _supervision: dict = field(default_factory=dict, repr=False)

    def supervision(self, config) -> list:
        """``[V]`` `ViewSupervision` of the views as `config` (a `FeatureConfig`: ``inherit``,
        ``min_inherit_pixels``, ``min_view_support``, ``tau_max``) asks (`lego.indicator.supervise`; built once each)."""
        from lego.indicator import supervise

        key = (config.inherit, config.min_inherit_pixels, config.min_view_support, config.tau_max)
        if key not in self._supervision:
            self._supervision[key] = supervise(self.masks, self.levels, self.n_levels, config, self.contributions,
                                               self.mutual)
        return self._supervision[key]


LEVEL_SOURCES = ("lego", "truth")  # the level stage's levels, or `lego.eval.levels.truth_levels`


def load_segment_inputs(scene_dir: str | Path, quiet: bool = True, levels: str = "lego",
                        level_params=None) -> SegmentInputs:
    """Contributions, levels and supervision of a `lego synth` scene (the level stage's own loader,
    `lego.eval.levels.load_level_inputs`, then `assign_levels` with `level_params`, default
    `LevelParams()`, and `ViewSupervision.build`).

    ``levels="truth"`` replaces the level of every mask that matches a ground-truth node by that
    node's depth (`truth_levels`): the features and the tree then show what they reach with a perfect
    level stage, which separates the two stages' shares of the segmentation error."""
    from lego.eval.levels import load_level_inputs, match_masks, truth_levels
    from lego.config import LevelParams
    from lego.levels import assign_levels
    from lego.scene.loaders import load_scene

    if levels not in LEVEL_SOURCES:
        raise ConfigError(f"levels must be one of {', '.join(LEVEL_SOURCES)}, got {levels!r}")
    t0 = time.perf_counter()
    masks, contributions, cameras, means, truth = load_level_inputs(scene_dir, quiet=quiet)
    t1 = time.perf_counter()
    assignment = assign_levels(masks, contributions, cameras, means, level_params or LevelParams(), quiet=quiet)
    per_view, n_levels = assignment.levels, assignment.n_levels
    if levels == "truth":
        per_view = truth_levels(per_view, match_masks(masks, truth), truth)
        n_levels = max((int(lv.max()) for lv in per_view if lv.size), default=0)
    if n_levels < 1:
        raise SceneError(f"{scene_dir}: the level stage kept no mask, so there is nothing to supervise features with")
    t2 = time.perf_counter()
    record = load_scene(scene_dir)
    return SegmentInputs(record, contributions, masks, per_view, n_levels, assignment.diagnostics.mutual, truth,
                         {"contributions": round(t1 - t0, 2), "levels": round(t2 - t1, 2)})


@dataclass
class SegmentRun:
    state: object  # lego.features.FeatureState
    tree: object  # lego.segment.SegmentTree
    include: np.ndarray  # [N] bool
    seconds: dict


def run_segmentation(inputs: SegmentInputs, feature_config=None, tree_config=None, *, run_dir: str | Path | None = None,
                     quiet: bool = True) -> SegmentRun:
    """Features then tree for one scene; with `run_dir`, the checkpoint and the tree are saved there."""
    from lego.config import FeatureConfig
    from lego.features import train_features
    from lego.segment import TREE_FILE, build_tree, segmentable_gaussians

    t0 = time.perf_counter()
    gaussians = inputs.record.gaussians
    feature_config = feature_config or FeatureConfig()
    state = train_features(inputs.contributions, inputs.supervision(feature_config), len(gaussians),
                           inputs.n_levels, feature_config, run_dir=run_dir, quiet=quiet)
    t1 = time.perf_counter()
    include = segmentable_gaussians(gaussians.opacities.numpy(), inputs.contributions)
    tree = build_tree(state.features, max_level=inputs.n_levels, include=include, means=gaussians.means,
                      config=tree_config, quiet=quiet)
    t2 = time.perf_counter()
    if run_dir is not None:
        tree.save(Path(run_dir) / TREE_FILE)
    return SegmentRun(state, tree, include, {"features": round(t1 - t0, 2), "tree": round(t2 - t1, 2)})


def evaluate_segments(scene_dir: str | Path, *, feature_config=None, tree_config=None, ablations: bool = False,
                      run_dir: str | Path | None = None, views: list[int] | None = None, levels: str = "lego",
                      level_params=None, quiet: bool = True) -> dict:
    """Run and score the segmentation of a synthetic scene; with `ablations`, every `ABLATIONS` row.

    Returns a JSON-able report: per row the metrics and timings, plus the scene's level source
    (`load_segment_inputs`), the level stage's `level_params`, level count and input timings. With `run_dir`,
    each row's checkpoint, tree and per-level renders go to ``run_dir/<row>/``.
    """
    from lego.config import FeatureConfig, LevelParams
    from lego.viz import save_segment_renders

    base = feature_config or FeatureConfig()
    level_params = level_params or LevelParams()
    if run_dir is not None and Path(run_dir).exists() and not Path(run_dir).is_dir():
        raise ConfigError(f"run directory {run_dir} is a file; give a folder (created if absent)")
    inputs = load_segment_inputs(scene_dir, quiet=quiet, levels=levels, level_params=level_params)
    rows = ABLATIONS if ablations else {"full": {}}
    report = {"scene": str(scene_dir), "n_gaussians": len(inputs.record.gaussians), "views": len(inputs.contributions),
              "levels": levels, "level_params": dataclasses.asdict(level_params), "n_levels": inputs.n_levels,
              "gt_depth": inputs.truth.max_depth,
              "seconds": inputs.seconds, "rows": {}}
    for name, changes in rows.items():
        row_dir = Path(run_dir) / name if run_dir is not None else None
        run = run_segmentation(inputs, dataclasses.replace(base, **changes), tree_config, run_dir=row_dir, quiet=quiet)
        metrics = score_tree(run.tree, inputs.truth, run.include, inputs.contributions, views)
        entry = {"metrics": metrics.to_json(), "coverage": run.tree.coverage(inputs.record.gaussians.opacities.numpy()),
                 "seconds": run.seconds, "last_losses": run.state.last}
        if row_dir is not None:
            shown = _spread(views or list(range(len(inputs.contributions))), 4)
            entry["renders"] = str(save_segment_renders(
                row_dir / "segments.png", run.tree, [inputs.contributions[v] for v in shown],
                images=[inputs.record.image(v) for v in shown], max_level=inputs.n_levels))
        report["rows"][name] = entry
    return report


def _spread(items: list[int], n: int) -> list[int]:
    """`n` items evenly spread over `items` (all of them when there are fewer)."""
    if len(items) <= n:
        return list(items)
    return [items[int(round(i * (len(items) - 1) / (n - 1)))] for i in range(n)]
