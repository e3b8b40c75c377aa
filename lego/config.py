"""Every setting of the trainer in one place: one dataclass per stage, the deviation table, the presets.

A stage's settings are a plain dataclass (settings only, no running state), each field with a
one-line comment; `BuildOptions` gathers those of a build. Two presets exist: the defaults (the
dataclasses as they are) and `paper`, the literal method of the paper (Sec 3.1-3.3, Supp A/B),
which is *derived* from `DEVIATIONS`: every row is a measured rule that the defaults add to the
paper, and `paper()` sets each row's field back to the paper's value. Settings the paper leaves
open (no row) keep their defaults in both presets.

`resolve` turns a preset name and ``STAGE.FIELD=VALUE`` overrides (the CLI's ``--paper`` and
``--set``) into settings, parsing each value by the field's type; a bad key or value is a
`ConfigError` naming what is valid. The stages a command accepts are named in `STAGES`; the query
side's settings are `lego_graph.settings.QuerySettings` (the query engine runs without torch and
without this package). ``python -m lego.config --write docs/deviations.md`` regenerates the docs'
table from `DEVIATIONS` (`deviations_markdown`).
"""

from __future__ import annotations

import dataclasses
import json
import math
import sys
import types
import typing
from dataclasses import dataclass, field, fields, replace
from typing import Any

import numpy as np

from lego.errors import ConfigError
from lego_graph.errors import LegoGraphError
from lego_graph.settings import QuerySettings

__all__ = [
    "MAX_LEVELS", "BACKGROUNDS", "ADJACENCY_MODES", "PRESETS",
    "LevelParams", "FeatureConfig", "TreeConfig", "GroundingConfig", "GraphConfig", "BuildOptions", "FitConfig",
    "QuerySettings", "Settings", "Deviation", "DEVIATIONS", "STAGES", "BUILD_STAGES",
    "paper", "preset", "resolve", "parse_override", "settable_fields", "deviations_markdown",
]

MAX_LEVELS = 8  # L of the paper (Supp B): the count of structural levels, 1 = coarsest
BACKGROUNDS = ("auto", "random", "scene")  # FitConfig.background
ADJACENCY_MODES = ("all-levels", "same-level")  # GraphConfig.adjacency


# -- levels (Sec 3.1, lego.levels) ----------------------------------------------------------------


@dataclass
class LevelParams:
    """Every knob of the level stage (`lego.levels`; defaults measured on the synthetic world)."""

    lift: str = "depth"  # "depth" (expected depth through the camera) | "gaussian" (heaviest Gaussian's centre)
    erosion_radius: int = 2  # px, disk radius of the mask erosion before lifting (0 = none)
    boundary: str = "core"  # "core": drop pixels outside the eroded core's depth range | "erode": lift the eroded mask
    depth_margin: float = 0.05  # "core": the core's depth range widened by this share of its far end
    min_alpha: float = 0.5  # a pixel is liftable when its rendered opacity is at least this
    min_points: int = 8  # fewer liftable pixels -> the mask is dropped (level 0)
    support_min_weight: float = 0.01  # a Gaussian is "seen" by a mask if its weight w at one mask pixel >= this
    support_share: float = 0.0  # ... and this share of its weight in the view is on the mask's pixels (0 = off)
    overlap_threshold: float = 0.5  # m_j in N(m_i) iff max(c(i->j), c(j->i)) >= this
    mutual_threshold: float = 0.5  # mutual group: c(i->j) >= this and c(j->i) >= this
    framed_overlap: str = "cut"  # c(i -> j) over what m_j's view sees: "cut" (m_j cut by the border; deviation) | "all" | "none"
    cut_masks_vote: bool = False  # masks touching the image border vote in other masks' histograms (deviation: off)
    consensus_scale: bool = True  # use the median scale of the mutual group (deviation)
    consensus_level: bool = True  # each mask takes its mutual group's most common level (deviation)
    consensus_rounds: int = 10  # the vote repeated on its output until no level changes, at most this often (deviation)
    bin_width: float = 0.1  # width of a histogram bin in ln(scale) (0.1 = 10.5 % steps)
    smoothing: float = 1.0  # std of the Gaussian smoothing of the histogram, in bins (0 = raw histogram)
    min_prominence: float = 0.5  # a peak's prominence must be >= this many masks ...
    rel_prominence: float = 0.2  # ... and >= this share of the histogram's maximum
    max_levels: int = MAX_LEVELS  # at most this many peaks (levels) per region
    log_assignment: bool = True  # l_i = argmin |ln s_i - ln p_l| (True, deviation) or |s_i - p_l| (False, literal)
    nest_containers: bool = True  # a mask held by a larger, coarser mask is graded below it (deviation)
    nest_containment: float = 0.7  # container m_j: c(i -> j) >= this, not mutual with m_i, not cut
    nest_margin: float = 0.1  # ... and ln s_j > ln s_i + this, with a coarser SAM tag than m_i's
    nest_margin_untagged: float = 0.7  # ... or ln s_j > ln s_i + this, whatever the tags
    nest_after_vote: bool = True  # the nesting applied once more to the vote's output (deviation)
    view_stacking: bool = True  # a mask is graded below every larger mask of its view that holds it (deviation)
    stack_containment: float = 0.8  # ... m_j of m_i's view holds m_i: this share of m_i's pixels, and m_j larger

    def validate(self) -> None:
        """Raise `ConfigError` naming the first invalid field."""
        if self.lift not in ("depth", "gaussian"):
            raise ConfigError(f"LevelParams.lift must be 'depth' or 'gaussian', got {self.lift!r}")
        if self.framed_overlap not in ("cut", "all", "none"):
            raise ConfigError(f"LevelParams.framed_overlap must be 'cut', 'all' or 'none', got {self.framed_overlap!r}")
        if self.boundary not in ("core", "erode"):
            raise ConfigError(f"LevelParams.boundary must be 'core' or 'erode', got {self.boundary!r}")
        for name, lo in (("erosion_radius", 0), ("min_points", 2), ("max_levels", 1), ("consensus_rounds", 1)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < lo:
                raise ConfigError(f"LevelParams.{name} must be an integer >= {lo}, got {v!r}")
        if self.max_levels > MAX_LEVELS:
            raise ConfigError(f"LevelParams.max_levels must be at most {MAX_LEVELS}, got {self.max_levels}")
        for name in ("min_alpha", "support_min_weight", "support_share", "overlap_threshold", "mutual_threshold",
                     "rel_prominence", "nest_containment", "stack_containment"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ConfigError(f"LevelParams.{name} must be in [0, 1], got {v!r}")
        for name in ("depth_margin", "smoothing", "min_prominence", "nest_margin", "nest_margin_untagged"):
            if not getattr(self, name) >= 0:
                raise ConfigError(f"LevelParams.{name} must be >= 0, got {getattr(self, name)!r}")
        if not self.bin_width > 0:
            raise ConfigError(f"LevelParams.bin_width must be > 0, got {self.bin_width!r}")

    def to_dict(self) -> dict:
        return {f.name: getattr(self, f.name) for f in fields(self)}


# -- supervision and features (Sec 3.2, Supp A, lego.indicator, lego.features) --------------------


@dataclass
class FeatureConfig:
    """Settings of the supervision and of the feature field's training (`lego.indicator`, `lego.features`)."""

    n_levels: int = MAX_LEVELS  # L, rows of the composite feature (Supp B)
    dim: int = 8  # d, dimensions per level (Supp B)
    iterations: int = 10_000  # Supp B
    levels_per_iter: int = 4  # sampled levels per iteration (Supp B)
    level_sampling: str = "own"  # levels a view draws from: "own" (those of its masks; deviation) | "all" (Supp B)
    pixels_per_iter: int = 1500  # sampled pixels per iteration (Supp B)
    uniform_fraction: float = 0.25  # share of uniformly sampled pixels, rest by p(i) (Supp A.2; lego.features)
    lr: float = 0.01  # Adam learning rate (not given by the paper; lego.features)
    beta1: float = 0.9  # Adam's first-moment decay
    beta2: float = 0.999  # Adam's second-moment decay
    eps: float = 1e-8  # Adam's epsilon
    w_contrast: float = 1.0  # weight of L_contrast (Eq. 3)
    w_pos: float = 1.0  # weight of L_pos (Eq. 4; not given by the paper, lego.features)
    w_3d: float = 1.0  # weight of L_3d (Eq. 5; not given by the paper, lego.features)
    w_2d: float = 1.0  # weight of L_2d (Eq. 5; not given by the paper, lego.features)
    l2d_min_weight: float = 0.9  # L_2d only on pixels whose gathered weight reaches this (opaque)
    reweight: bool = True  # area re-weighting W; False = uniform 1/|B| per level (ablation)
    pos_loss: bool = True  # L_pos; False = ablation
    normalise: bool = True  # L_3d and L_2d; False = ablation
    inherit: str = "finest"  # inheritance (lego.indicator): "finest" | "stepwise" (deviations) | "all" (Supp A.1)
    min_inherit_pixels: int = 0  # > 0: no contrastive positive through a smaller inherited mask (lego.indicator)
    min_view_support: float = 0.25  # mask pixels fewer mutual partners confirm leave the supervision (deviation; 0 = off)
    tau_max: float = 1e5  # cap of the pair weight 1 / (A_i A_j), areas as fractions of the view (lego.indicator)
    sparse_adam: bool = True  # lazy Adam on gathered entries only (lego.features)
    seed: int = 0  # seed of the initial features and of the sampling
    checkpoint_every: int = 1000  # iterations between checkpoints (0 = only at the end)
    verify_every: int = 0  # debug: compare gathered with rasterised features every n iterations

    def validate(self) -> None:
        positive = ("n_levels", "dim", "iterations", "levels_per_iter", "pixels_per_iter")
        for name in positive:
            if getattr(self, name) < 1:
                raise ConfigError(f"FeatureConfig.{name} must be >= 1, got {getattr(self, name)}")
        reals = ("uniform_fraction", "lr", "beta1", "beta2", "eps", "w_contrast", "w_pos", "w_3d", "w_2d",
                 "l2d_min_weight", "min_view_support", "tau_max")
        for name in reals:  # NaN and infinity pass every comparison below
            if not math.isfinite(getattr(self, name)):
                raise ConfigError(f"FeatureConfig.{name} must be a finite number, got {getattr(self, name)}")
        if not 0.0 <= self.l2d_min_weight <= 1.0:
            raise ConfigError(f"FeatureConfig.l2d_min_weight must be in [0, 1], got {self.l2d_min_weight}")
        if not 0.0 <= self.uniform_fraction <= 1.0:
            raise ConfigError(f"FeatureConfig.uniform_fraction must be in [0, 1], got {self.uniform_fraction}")
        if not (self.lr > 0 and 0 <= self.beta1 < 1 and 0 <= self.beta2 < 1 and self.eps > 0):
            raise ConfigError(
                f"Adam settings out of range: lr={self.lr}, betas=({self.beta1}, {self.beta2}), eps={self.eps}"
            )
        for name in ("w_contrast", "w_pos", "w_3d", "w_2d"):
            if getattr(self, name) < 0:
                raise ConfigError(f"FeatureConfig.{name} must be >= 0, got {getattr(self, name)}")
        if self.level_sampling not in ("own", "all"):
            raise ConfigError(f"FeatureConfig.level_sampling must be 'own' or 'all', got {self.level_sampling!r}")
        if self.inherit not in ("stepwise", "finest", "all"):
            raise ConfigError(f"FeatureConfig.inherit must be 'stepwise', 'finest' or 'all', got {self.inherit!r}")
        if self.min_inherit_pixels < 0:
            raise ConfigError(f"FeatureConfig.min_inherit_pixels must be >= 0, got {self.min_inherit_pixels}")
        if not 0.0 <= self.min_view_support <= 1.0:
            raise ConfigError(f"FeatureConfig.min_view_support must be in [0, 1], got {self.min_view_support}")
        if not self.tau_max > 0:
            raise ConfigError(f"FeatureConfig.tau_max must be > 0, got {self.tau_max}")
        if self.checkpoint_every < 0 or self.verify_every < 0:
            raise ConfigError("FeatureConfig.checkpoint_every and verify_every must be >= 0")
        if not 0 <= self.seed < 2**63:
            raise ConfigError(f"FeatureConfig.seed must be in [0, 2^63), got {self.seed}")


# -- tree (Sec 3.2, lego.segment) ------------------------------------------------------------------


@dataclass
class TreeConfig:
    """Settings of `lego.segment.build_tree` (its module docstring says what each choice means)."""

    min_cluster_fraction: float = 0.02  # minimum cluster size, relative to the clustered parent
    root_cluster_fraction: float = 0.005  # the same for the root's split (the scene into its objects)
    min_cluster_size: int = 10  # absolute floor of the minimum cluster size
    min_samples: int | None = 25  # HDBSCAN's density smoothing (None = the minimum cluster size)
    cluster_selection_epsilon: float = 0.1  # merge clusters closer than this on the unit sphere
    allow_single_cluster: bool = True  # HDBSCAN may keep a node whole instead of splitting it into density fragments
    max_points: int = 5_000  # parents larger than this cluster a random sample of this size (bench_tree)
    carry_unsplit: bool = True  # an unsplit node is tried again on deeper levels (deviation)
    carry_lift: int | None = 1  # ... and a split found on f_m has level >= m - this (None: just below its node)
    stray_fragment: float = 0.05  # with means: a child's fragments under this share rejoin a sibling (0 = off; deviation)
    stray_typical: float = 0.25  # ... unless as typical of the child as this quantile of its body (0 = all move; deviation)
    small_part_min: int = 5  # with means: distinct groups this large, under the minimum cluster size, get a node (deviation)
    small_part_cosine: float = 0.5  # ... made of members whose cosine to their cluster's mean is under this
    small_part_link: float = 0.8  # ... linked to spatial neighbours whose unit features have at least this cosine
    deeper_share: float = 0.05  # with means: a next-level piece's fragment under this share of its cluster moves (deviation)
    deeper_cosine: float = 0.9  # ... pieces link spatial neighbours whose next-level features have this cosine
    carried_mixing: float = 0.4  # with means: a late split's clusters mixing at least this much in space merge (deviation)
    mixing_min_size: int = 30  # ... clusters this large are checked for mixing (smaller ones touch mostly at a border)
    link_factor: float = 2.0  # body connectivity: members closer than this times the median NN spacing link
    neighbours: int = 8  # bodies, pieces of the next level, mixing, assign_rest: a member may link to this many nearest
    assign_rest: bool = True  # with means: every Gaussian left out of clustering is assigned down the tree (deviation)
    seed: int = 0  # seed of the samples of large parents

    def validate(self) -> None:
        for name in ("min_cluster_fraction", "root_cluster_fraction"):
            if not 0.0 <= getattr(self, name) < 0.5:
                raise ConfigError(f"TreeConfig.{name} must be in [0, 0.5), got {getattr(self, name)}")
        if self.min_cluster_size < 2:
            raise ConfigError(f"TreeConfig.min_cluster_size must be >= 2, got {self.min_cluster_size}")
        if self.min_samples is not None and self.min_samples < 1:
            raise ConfigError(f"TreeConfig.min_samples must be >= 1 or None, got {self.min_samples}")
        if not self.cluster_selection_epsilon >= 0:  # (NaN too)
            raise ConfigError(f"TreeConfig.cluster_selection_epsilon must be >= 0, got {self.cluster_selection_epsilon}")
        if not 0.0 <= self.stray_fragment < 1.0:
            raise ConfigError(f"TreeConfig.stray_fragment must be in [0, 1), got {self.stray_fragment}")
        if not 0.0 <= self.stray_typical <= 1.0:
            raise ConfigError(f"TreeConfig.stray_typical must be in [0, 1], got {self.stray_typical}")
        if self.carry_lift is not None and self.carry_lift < 0:
            raise ConfigError(f"TreeConfig.carry_lift must be >= 0 or None, got {self.carry_lift}")
        if self.small_part_min < 0:
            raise ConfigError(f"TreeConfig.small_part_min must be >= 0 (0 = off), got {self.small_part_min}")
        for name in ("small_part_cosine", "small_part_link", "deeper_cosine"):
            if not -1.0 <= getattr(self, name) <= 1.0:
                raise ConfigError(f"TreeConfig.{name} must be in [-1, 1], got {getattr(self, name)}")
        if not 0.0 <= self.deeper_share <= 1.0:
            raise ConfigError(f"TreeConfig.deeper_share must be in [0, 1] (0 = off), got {self.deeper_share}")
        if not self.carried_mixing >= 0:  # (NaN too)
            raise ConfigError(f"TreeConfig.carried_mixing must be >= 0 (0 = off), got {self.carried_mixing}")
        if not (math.isfinite(self.link_factor) and self.link_factor > 0):
            raise ConfigError(f"TreeConfig.link_factor must be a finite number > 0, got {self.link_factor}")
        for name in ("neighbours", "mixing_min_size"):
            if getattr(self, name) < 1:
                raise ConfigError(f"TreeConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.max_points < 2 * self.min_cluster_size:
            raise ConfigError(f"TreeConfig.max_points must be >= 2 * min_cluster_size, got {self.max_points}")
        if self.seed < 0:
            raise ConfigError(f"TreeConfig.seed must be >= 0, got {self.seed}")


# -- grounding and graph (Sec 3.3, Supp A.3, lego.language.grounding, lego.graph) -----------------


@dataclass
class GroundingConfig:
    """Settings of the optimal views and crops of each segment (`lego.language.grounding`)."""

    tau: int = 3  # optimal views per segment (Sec 3.3)
    complete_views_first: bool = True  # rank views where the segment is cut by the border last (deviation)
    crop_background: tuple[float, float, float] = (1.0, 1.0, 1.0)  # RGB filling a crop outside its mask
    min_crop_iou: float = 0.2  # a view grounds a segment only if IoU(m_c^v, m*) >= this (deviation)

    def validate(self) -> None:
        if isinstance(self.tau, bool) or not isinstance(self.tau, int) or self.tau < 1:
            raise ConfigError(f"tau must be >= 1, got {self.tau}")
        if not 0 <= self.min_crop_iou <= 1:
            raise ConfigError(f"min_crop_iou must be in 0..1, got {self.min_crop_iou}")
        if len(self.crop_background) != 3 or not all(0 <= c <= 1 for c in self.crop_background):
            raise ConfigError(f"crop_background must be three values in 0..1, got {self.crop_background}")


@dataclass
class GraphConfig:
    """Settings of the graph's geometry and edges (`lego.graph`)."""

    min_fragment: float = 0.05  # the graph's spheres enclose the segment's body (lego.graph)
    adjacency: str = "all-levels"  # E_adj between nodes of any levels | "same-level" only
    sphere_margin: float = 0.2  # E_adj when the spheres, radii grown by this share, intersect (deviation)
    relations: bool = True  # typed rel edges (on / above / beside / inside) from the boxes (deviation)
    up: tuple[float, float, float] | None = None  # the scene's up for them; None: the cameras' mean up

    def validate(self) -> None:
        if self.up is not None and (len(self.up) != 3 or not all(math.isfinite(float(x)) for x in self.up)
                                    or not any(float(x) for x in self.up)):
            raise ConfigError(f"graph.up must be 3 finite numbers, not all zero, got {self.up}")
        if not 0 <= self.min_fragment < 1:
            raise ConfigError(f"min_fragment must be in [0, 1), got {self.min_fragment}")
        if self.adjacency not in ADJACENCY_MODES:
            raise ConfigError(f"adjacency must be one of {ADJACENCY_MODES}, got {self.adjacency!r}")
        if not 0 <= self.sphere_margin <= 1:
            raise ConfigError(f"sphere_margin must be in 0..1, got {self.sphere_margin}")


# -- a build (lego.pipeline) -----------------------------------------------------------------------


@dataclass
class BuildOptions:
    """Every setting of a build (saved with the version's parameters and in ``<run>/settings.json``)."""

    masks: str = "files"  # files | files:DIR | synthetic | sam-onnx:DIR | classical
    encoder: str = "synthetic"  # synthetic | clip-onnx:DIR | none | NAME[:ARG] (lego.language.registry)
    gaussians: str | None = None  # a PLY to use instead of the scene's own field
    downscale: int = 1  # integer image downscale factor
    top_k: int = 16  # contributors kept per pixel
    min_opacity: float = 0.05  # Gaussians below this opacity do not enter clustering
    vocabulary: list[str] | None = None  # zero-shot labels for the nodes
    levels: LevelParams = field(default_factory=LevelParams)  # the level stage (Sec 3.1)
    features: FeatureConfig = field(default_factory=FeatureConfig)  # supervision and feature field (Sec 3.2)
    tree: TreeConfig = field(default_factory=TreeConfig)  # the segment tree (Sec 3.2)
    grounding: GroundingConfig = field(default_factory=GroundingConfig)  # optimal views and embeddings (Sec 3.3)
    graph: GraphConfig = field(default_factory=GraphConfig)  # nodes and edges (Sec 3.3, Supp A.3)
    preset: str = "default"  # the preset these settings started from (`PRESETS`; recorded, not read by any stage)
    overrides: list[str] = field(default_factory=list)  # the STAGE.FIELD=VALUE changes made on top of it (recorded)

    def with_train_seed(self, seed: int) -> "BuildOptions":
        """These options with `seed` for feature training and for the tree's samples (``--train-seed``:
        one seed of one scene moves the per-level figures by a few points)."""
        return replace(self, features=replace(self.features, seed=seed), tree=replace(self.tree, seed=seed))

    def validate(self) -> None:
        """`ConfigError` naming the first invalid setting of any stage."""
        for stage in (self.levels, self.features, self.tree, self.grounding, self.graph):
            stage.validate()
        if self.levels.max_levels > self.features.n_levels:  # one count of levels L for both stages
            raise ConfigError(f"levels.max_levels ({self.levels.max_levels}) must be at most features.n_levels "
                              f"({self.features.n_levels}), the feature field's rows: lower one or raise the other")
        if isinstance(self.downscale, bool) or not isinstance(self.downscale, int) or self.downscale < 1:
            raise ConfigError(f"downscale must be an integer >= 1, got {self.downscale!r}")
        if isinstance(self.top_k, bool) or not isinstance(self.top_k, int) or self.top_k < 1:
            raise ConfigError(f"top_k must be an integer >= 1, got {self.top_k!r}")
        if not 0 <= self.min_opacity <= 1:
            raise ConfigError(f"min_opacity must be in 0..1, got {self.min_opacity}")
        if self.preset not in PRESETS:
            raise ConfigError(f"preset must be one of {', '.join(PRESETS)}, got {self.preset!r}")

    def record(self) -> dict:
        """Which preset and which overrides made these settings (what runs and reports record)."""
        return {"preset": self.preset, "overrides": list(self.overrides)}


# -- fitting a Gaussian field (lego.fit; not a stage of the build) --------------------------------


@dataclass
class FitConfig:
    """Settings of `lego.fit.fit_gaussians` (its module docstring gives the paper's values)."""

    iterations: int = 3000  # paper 30,000 (CPU budget)
    sh_degree: int = 3  # spherical-harmonic degree reached
    sh_every: int = 1000  # iterations per added SH band
    lambda_dssim: float = 0.2  # Eq. 7
    lr_means: float = 1.6e-4  # x scene extent, at the first iteration
    lr_means_final: float = 1.6e-6  # x scene extent, at the last iteration (exponential decay)
    lr_sh_dc: float = 2.5e-3  # learning rate of the DC colour coefficients
    lr_sh_rest: float = 2.5e-3 / 20  # learning rate of the higher SH bands
    lr_opacity: float = 0.05  # learning rate of the opacity logits
    lr_scales: float = 5e-3  # learning rate of the log scales
    lr_quats: float = 1e-3  # learning rate of the rotations
    densify_from: int = 500  # first iteration that densifies
    densify_until: int | None = None  # None: iterations // 2 (paper 15,000 of 30,000)
    densify_every: int = 100  # iterations between densifications
    grad_threshold: float = 2e-4  # mean view-space positional gradient, NDC units
    percent_dense: float = 0.01  # x extent: clone below, split above
    split_scale: float = 1.6  # a split child's scales are the parent's divided by this
    prune_opacity: float = 0.005  # Gaussians below this opacity are pruned
    prune_scale: float = 0.1  # x extent: larger Gaussians are pruned after the first opacity reset
    opacity_reset_every: int = 3000  # iterations between opacity resets
    reset_opacity_to: float = 0.01  # the opacity a reset sets
    max_gaussians: int = 50_000  # CPU cap on densification (the paper has none)
    init_points: int = 10_000  # random initialisation (paper 100,000 in a cube; CPU budget)
    init_min_views: float = 0.5  # share of the cameras that must see a random initial point
    init_opacity: float = 0.1  # opacity of the initial Gaussians
    background: str = "auto"  # auto | random | scene
    backend: str = "auto"  # auto | torch | gsplat (lego.render.rasterize)
    device: str = "cpu"  # where the field is optimised ("cuda" for gsplat)
    seed: int = 0  # seed of the initialisation and of the view order
    holdout: int = 8  # every holdout-th view (0, 8, 16, ...) is held out of training for evaluation; 0 = none
    eval_views: int = 4  # held-out views rendered per evaluation, evenly spaced among them; 0 = no evaluation
    eval_every: int = 0  # iterations between held-out evaluations during training (the PSNR curve); 0 = at the end only
    eval_train: bool = False  # also render every training view at the end (train loss and PSNR)
    max_seconds: float | None = None  # stop the optimisation after this many seconds of it; None = every iteration

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        """`ConfigError` naming the first setting that is out of range."""
        from lego.render.rasterize import BACKENDS

        ints = {"iterations": 1, "sh_degree": 0, "sh_every": 1, "densify_from": 0, "densify_every": 1,
                "opacity_reset_every": 1, "max_gaussians": 1, "init_points": 1, "seed": 0, "holdout": 0,
                "eval_views": 0, "eval_every": 0}
        for name, low in ints.items():
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < low:
                raise ConfigError(f"FitConfig.{name} must be an int >= {low}, got {value!r}")
        if self.sh_degree > 3:
            raise ConfigError(f"FitConfig.sh_degree must be 0..3, got {self.sh_degree}")
        if self.densify_until is not None and (
                isinstance(self.densify_until, bool) or not isinstance(self.densify_until, int) or self.densify_until < 0):
            raise ConfigError(f"FitConfig.densify_until must be an int >= 0 or None, got {self.densify_until!r}")
        positive = ("lr_means", "lr_means_final", "lr_sh_dc", "lr_sh_rest", "lr_opacity", "lr_scales", "lr_quats",
                    "grad_threshold", "percent_dense", "prune_scale", "init_opacity", "reset_opacity_to")
        for name in positive:
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not (math.isfinite(value) and value > 0):
                raise ConfigError(f"FitConfig.{name} must be a finite number > 0, got {value!r}")
        for name in ("lambda_dssim", "prune_opacity", "init_min_views"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0.0 <= value <= 1.0:
                raise ConfigError(f"FitConfig.{name} must be in [0, 1], got {value!r}")
        if not (isinstance(self.split_scale, (int, float)) and math.isfinite(self.split_scale) and self.split_scale > 1):
            raise ConfigError(f"FitConfig.split_scale must be a finite number > 1, got {self.split_scale!r}")
        if not self.init_opacity < 1 or not self.reset_opacity_to < 1:
            raise ConfigError(f"FitConfig.init_opacity and reset_opacity_to must be < 1, got "
                              f"{self.init_opacity} and {self.reset_opacity_to}")
        if self.background not in BACKGROUNDS:
            raise ConfigError(f"FitConfig.background must be one of {', '.join(BACKGROUNDS)}, got {self.background!r}")
        if self.backend not in BACKENDS:
            raise ConfigError(f"FitConfig.backend must be one of {', '.join(BACKENDS)}, got {self.backend!r}")
        if self.seed >= 2**63:
            raise ConfigError(f"FitConfig.seed must be < 2^63, got {self.seed}")
        if self.holdout == 1:
            raise ConfigError("FitConfig.holdout 1 would hold out every view; use 0 (none) or >= 2")
        if not isinstance(self.eval_train, bool):
            raise ConfigError(f"FitConfig.eval_train must be a bool, got {self.eval_train!r}")
        if self.max_seconds is not None and (
                isinstance(self.max_seconds, bool) or not isinstance(self.max_seconds, (int, float))
                or not (math.isfinite(self.max_seconds) and self.max_seconds > 0)):
            raise ConfigError(f"FitConfig.max_seconds must be a finite number > 0 or None, got {self.max_seconds!r}")

    @property
    def densify_stop(self) -> int:
        """The last iteration that may densify (``densify_until``, or half the run)."""
        return self.iterations // 2 if self.densify_until is None else self.densify_until


# -- the settings of a command, the stages and the presets -----------------------------------------


@dataclass
class Settings:
    """What a command runs with: a build's settings and the query engine's."""

    build: BuildOptions = field(default_factory=BuildOptions)  # every stage of a build
    query: QuerySettings = field(default_factory=QuerySettings)  # flat retrieval and Chain-of-Retrieval

    def validate(self) -> None:
        self.build.validate()
        self.query.validate()

    def record(self) -> dict:
        """Which preset and which overrides made these settings (`BuildOptions.record`)."""
        return self.build.record()


# stage name of ``--set STAGE.FIELD=VALUE`` -> (attribute path from `Settings`, its dataclass)
STAGES: dict[str, tuple[tuple[str, ...], type]] = {
    "build": (("build",), BuildOptions),
    "levels": (("build", "levels"), LevelParams),
    "features": (("build", "features"), FeatureConfig),
    "tree": (("build", "tree"), TreeConfig),
    "grounding": (("build", "grounding"), GroundingConfig),
    "graph": (("build", "graph"), GraphConfig),
    "query": (("query",), QuerySettings),
}
BUILD_STAGES = ("build", "levels", "features", "tree", "grounding", "graph")  # what `lego build` runs
PRESETS = ("default", "paper")
_RECORDS = ("preset", "overrides")  # BuildOptions fields that record, not set: no --set reaches them


@dataclass(frozen=True)
class Deviation:
    """One measured rule the defaults add to the paper: `paper()` sets ``STAGE.FIELD`` to `paper`."""

    stage: str  # a `STAGES` name
    field: str  # a field of that stage's dataclass (its default is the rule's value)
    paper: Any  # the value that gives the paper's method
    principle: str  # why, in one sentence
    figure: str  # the measurement that justifies it
    doc: str  # where the measurement is described


DEVIATIONS: tuple[Deviation, ...] = (
    Deviation("levels", "cut_masks_vote", True,
              "A mask cut by the image border sees only part of its region, so its scale is a lower bound and "
              "must not shape the other masks' histograms.",
              "median ln error of a cut mask's scale against its node's 3D scale -0.37 (uncut -0.00)",
              "docs/levels.md, Deviation: cut masks do not vote"),
    Deviation("levels", "framed_overlap", "none",
              "Containment against a mask cut by the border counts only what that mask's view can see.",
              "level AMI 0.112-0.135 -> 0.139-0.158, up on all seven bench scenes (tabletop 0-2, room 0-3)",
              "docs/levels.md, Deviation: framed overlap for cut masks"),
    Deviation("levels", "consensus_scale", False,
              "A region's scale is a 3D, view-independent quantity: the median over the views that see it whole.",
              "downstream mean 3D mIoU 0.885 with it, 0.873 without",
              "docs/levels.md, Deviation: consensus scale"),
    Deviation("levels", "consensus_level", False,
              "The masks of one region seen from several views share one level (Sec 3.1's collective consensus "
              "applied to the level).",
              "view consistency up on every bench scene (room 0 0.952, above the granularity baseline's 0.946)",
              "docs/levels.md, Deviation: consensus level"),
    Deviation("levels", "consensus_rounds", 1,
              "Mutual groups are not transitive, so the vote repeats until no level changes.",
              "view consistency one round -> repeated: tabletop 0 0.954 -> 0.971, room 0 0.935 -> 0.952",
              "docs/levels.md, Deviation: repeated vote"),
    Deviation("levels", "log_assignment", False,
              "Scales compare by ratio, so a mask takes the peak nearest in ln s.",
              "no figure of its own recorded; between peaks 0.1 and 1.0 a mask of scale 0.4 (4x the one, 1/2.5 "
              "the other) goes to 0.1 by |s_i - p_l|, to 1.0 by ratio",
              "docs/levels.md, Deviation: log assignment"),
    Deviation("levels", "nest_containers", False,
              "A mask held by a larger, coarser mask is a part of it and is graded below it.",
              "compound-query mIoU up over eleven scenes; view consistency 0.971 -> 0.923 on the default scene",
              "docs/levels.md, Deviation: containment nesting"),
    Deviation("levels", "nest_after_vote", False,
              "No vote may leave a mask at or above the level of a mask that contains it.",
              "eleven scenes: compound-query mIoU 0.747 -> 0.777, 3D mIoU 0.828 -> 0.832",
              "docs/levels.md, Deviation: nesting after the vote"),
    Deviation("levels", "view_stacking", False,
              "Within one view, a mask held by a larger mask of that view is a part of it.",
              "default scene, three seeds: mean 3D mIoU 0.890 -> 0.901; eight runs 0.8636 -> 0.8699",
              "docs/levels.md, Deviation: stacking within a view"),
    Deviation("features", "level_sampling", "all",
              "A view supervises only the levels at which it has masks; elsewhere it repeats coarser pairs.",
              "eleven scenes: mean 3D mIoU 0.803 -> 0.828; the default scene's level 5 0.775 -> 0.891",
              "docs/features.md, Deviation: a view trains the levels of its own masks"),
    Deviation("features", "inherit", "all",
              "A pixel that inherits a coarser level keeps only its most specific mask, so nested masks of one "
              "level still separate.",
              "tabletop seed 0 mean 3D mIoU 0.659 (all) -> 0.789; default scene levels 1-5 0.988 / 0.902 / 0.881 / "
              "0.859 / 0.885 (finest)",
              "docs/features.md, Deviation: the most specific inherited mask"),
    Deviation("features", "min_view_support", 0.0,
              "A mask pixel that the other views of the same region do not confirm is a leak and does not "
              "supervise.",
              "default scene: box and mug at level-1 cosine 0.92 -> 0.08; mean 3D mIoU 0.830 -> 0.847",
              "docs/features.md, Deviation: multi-view mask consensus"),
    Deviation("tree", "carry_unsplit", False,
              "Levels are graded per region, so a node that does not split on f_k may split on a deeper level.",
              "tabletop level-4 3D mIoU 0.24 literal, 0.34 carried",
              "docs/tree.md, Deviation: a node that does not split is tried again deeper"),
    Deviation("tree", "stray_fragment", 0.0,
              "Feature clustering knows nothing of space: a child's small fragments far from its body belong to "
              "a sibling.",
              "room seed 0 3D mIoU 0.372 -> 0.457",
              "docs/tree.md, Deviation: strays rejoin a sibling"),
    Deviation("tree", "stray_typical", 0.0,
              "A stray whose feature is typical of its child is the object's own sparse surface, not a blend.",
              "tabletop mean 3D mIoU 0.801 -> 0.814",
              "docs/tree.md, Deviation: typical strays stay"),
    Deviation("tree", "small_part_min", 0,
              "A distinct part smaller than the minimum cluster size still gets a node of its own.",
              "default scene, three seeds: mean 3D mIoU 0.864 -> 0.877",
              "docs/tree.md, Deviation: small parts get a node"),
    Deviation("tree", "deeper_share", 0.0,
              "Identity at a finer level implies identity at the coarser ones (Supp A.1), so a split must not "
              "cut a piece the next level holds together.",
              "eight runs: mean 3D mIoU 0.853 -> 0.862, level 1 up on all eight",
              "docs/tree.md, Deviation: a piece of the next level stays whole"),
    Deviation("tree", "carried_mixing", 0.0,
              "Parts occupy space: clusters of a late split spread through one another are one part.",
              "eight runs: mean 3D mIoU 0.862 -> 0.864, no run lower; default scene level 4 0.823 -> 0.831",
              "docs/tree.md, Deviation: a late split must not interleave"),
    Deviation("tree", "assign_rest", False,
              "A Gaussian no view shows still belongs to the object around it, so extracting an object must "
              "return its inside too.",
              "coverage of the Gaussians from the clustered share to 1.0 (tests/test_pipeline.py); its 3D mIoU "
              "effect is not yet measured on the dev split",
              "docs/tree.md, Deviation: every Gaussian gets a segment"),
    Deviation("grounding", "complete_views_first", False,
              "A view that cuts the segment at the border shows a part of it, so it names the part.",
              "tabletop seed 0: the plush bear named 'plush bear' instead of 'head'; CoR accuracy 0.554 -> 0.576",
              "docs/graph.md, Deviation: complete views first"),
    Deviation("grounding", "min_crop_iou", 0.0,
              "A crop cut by a mask that barely overlaps the segment shows something else.",
              "tabletop seeds 0-3 CoR mIoU 0.655 / 0.751 / 0.534 / 0.534 -> 0.685 / 0.782 / 0.549 / 0.534",
              "docs/graph.md, Deviation: the crop must show the segment"),
    Deviation("graph", "sphere_margin", 0.0,
              "Spheres enclose only the surface some view shows, so objects a few centimetres apart, 'beside' "
              "to a person, must still touch.",
              "tabletop seeds 0-3 CoR mIoU 0.620 / 0.764 / 0.400 / 0.468 -> 0.685 / 0.782 / 0.549 / 0.534",
              "docs/graph.md, Deviation: a margin on the spheres"),
    Deviation("graph", "relations", False,
              "'On', 'under' and 'beside' are directions along the scene's up, so an undirected adjacency cannot "
              "tell 'the mug on the box' from 'the box under the mug'.",
              "typed edges for agents and for chains that ask for them (query.rel); CoR's answers at the defaults are "
              "the paper's: chains stepping through them lose on dev at realistic, relation-query accuracy "
              "0.517 / 0.645 against 0.690 / 0.968 (tabletop 0 / 1, bench/bench_answers.py)",
              "docs/graph.md, Deviation: directed relations"),
)


def _stage_object(settings: Settings, stage: str):
    obj = settings
    for name in STAGES[stage][0]:
        obj = getattr(obj, name)
    return obj


def _replace_stage(settings: Settings, stage: str, **changes) -> Settings:
    """A copy of `settings` with fields of `stage` changed (the nested dataclasses are replaced, not mutated)."""
    path = STAGES[stage][0]
    objs = [settings]
    for name in path:
        objs.append(getattr(objs[-1], name))
    new = replace(objs[-1], **changes)
    for parent, name in zip(reversed(objs[:-1]), reversed(path)):
        new = replace(parent, **{name: new})
    return new


def settable_fields(stage: str) -> dict[str, Any]:
    """``{field: type}`` of the fields ``--set STAGE.FIELD`` reaches (not nested stages, not records)."""
    cls = STAGES[stage][1]
    hints = typing.get_type_hints(cls)
    return {f.name: hints[f.name] for f in fields(cls)
            if f.name not in _RECORDS and not dataclasses.is_dataclass(hints[f.name])}


def paper() -> Settings:
    """The paper's method: the defaults with every `DEVIATIONS` row's field set to its paper value."""
    settings = Settings()
    for row in DEVIATIONS:
        settings = _replace_stage(settings, row.stage, **{row.field: row.paper})
    return replace(settings, build=replace(settings.build, preset="paper"))


def preset(name: str) -> Settings:
    """The settings of a named preset (`PRESETS`)."""
    if name not in PRESETS:
        raise ConfigError(f"unknown preset {name!r}: choose one of {', '.join(PRESETS)}")
    return paper() if name == "paper" else Settings()


_TRUE, _FALSE = ("true", "1", "yes", "on"), ("false", "0", "no", "off")


def _parse_value(text: str, kind) -> Any:
    """`text` as a value of the annotated type `kind`; ValueError naming the type when it is not one."""
    args = typing.get_args(kind)
    if typing.get_origin(kind) in (types.UnionType, typing.Union):
        if text.strip().lower() in ("none", "null"):
            return None
        (inner,) = [a for a in args if a is not type(None)]
        return _parse_value(text, inner)
    if typing.get_origin(kind) in (tuple, list):
        parts = [p.strip() for p in text.split(",") if p.strip()]
        values = [_parse_value(p, args[0]) for p in parts]
        if typing.get_origin(kind) is tuple and Ellipsis not in args and len(values) != len(args):
            raise ValueError(f"{len(args)} comma-separated values")
        return tuple(values) if typing.get_origin(kind) is tuple else values
    if kind is bool:
        if text.strip().lower() not in _TRUE + _FALSE:
            raise ValueError("true or false")
        return text.strip().lower() in _TRUE
    if kind is int:
        try:
            return int(text)
        except ValueError:
            raise ValueError("an integer") from None
    if kind is float:
        try:
            value = float(text)
        except ValueError:
            raise ValueError("a number") from None
        if not math.isfinite(value):
            raise ValueError("a finite number")
        return value
    return text


def _type_name(kind) -> str:
    return getattr(kind, "__name__", None) or str(kind).replace("typing.", "")


def parse_override(item: str, stages=tuple(STAGES)) -> tuple[str, str, Any]:
    """``"STAGE.FIELD=VALUE"`` -> (stage, field, typed value); `ConfigError` naming what is valid."""
    key, sep, text = item.partition("=")
    stage, dot, name = key.strip().partition(".")
    name = name.replace("-", "_")
    if not sep or not dot:
        raise ConfigError(f"--set {item!r}: expected STAGE.FIELD=VALUE with STAGE one of {', '.join(stages)}")
    if stage not in stages:
        raise ConfigError(f"--set {item!r}: unknown stage {stage!r} here; valid stages: {', '.join(stages)}")
    known = settable_fields(stage)
    if name not in known:
        raise ConfigError(f"--set {item!r}: {stage} has no field {name!r}; valid fields: {', '.join(known)}")
    try:
        value = _parse_value(text, known[name])
    except ValueError as exc:
        raise ConfigError(f"--set {item!r}: {stage}.{name} takes {exc} ({_type_name(known[name])}), "
                          f"got {text!r}") from None
    return stage, name, value


def resolve(paper_preset: bool = False, items=(), stages=tuple(STAGES), adjust=None) -> Settings:
    """The settings of ``--paper`` (or the defaults), changed by `adjust` (a function of the
    `BuildOptions`, for a command's own options such as ``--train-seed``), then by the ``--set`` `items`
    in order, recorded in ``build.overrides`` and validated. `stages`: those the command runs."""
    settings = preset("paper" if paper_preset else "default")
    if adjust is not None:
        settings = replace(settings, build=adjust(settings.build))
    items = list(items or ())
    for item in items:
        stage, name, value = parse_override(item, stages)
        settings = _replace_stage(settings, stage, **{name: value})
    settings = replace(settings, build=replace(settings.build, overrides=[i.strip() for i in items]))
    try:
        settings.validate()
    except (ConfigError, LegoGraphError) as exc:
        raise ConfigError(f"{exc} (from {'--paper and ' if paper_preset else ''}"
                          f"{', '.join('--set ' + i for i in items) or 'the defaults'})") from None
    return settings


def _cell(value: Any) -> str:
    return f"`{json.dumps(value)}`"


def _text(text: str) -> str:
    return text.replace("|", "\\|")  # a table cell's own bars


def deviations_markdown() -> str:
    """`DEVIATIONS` as the markdown page ``docs/deviations.md`` (defaults read from the dataclasses)."""
    defaults = Settings()
    lines = [
        "# Deviations from the paper",
        "",
        "Generated from `lego.config.DEVIATIONS` by `python -m lego.config --write docs/deviations.md`; do not",
        "edit by hand. Each row is a rule the defaults add to the paper's method. `--paper` (on `lego build`,",
        "`lego demo` and every `lego eval` command) sets every row's field to the paper's value; the",
        "settings the paper leaves open keep their defaults. `--set STAGE.FIELD=VALUE` changes any one. A",
        "figure that names no sensor profile was measured on the synthetic world at the mild profiles with",
        "the clustered-only metrics (docs/metrics.md). `where`: the section of the stage's page that",
        "describes the rule.",
        "",
        "| stage | field | paper | default | principle | figure | where |",
        "|---|---|---|---|---|---|---|",
    ]
    for row in DEVIATIONS:
        default = getattr(_stage_object(defaults, row.stage), row.field)
        lines.append(f"| {row.stage} | `{row.field}` | {_cell(row.paper)} | {_cell(default)} | {_text(row.principle)} | "
                     f"{_text(row.figure)} | {_text(row.doc)} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    """``python -m lego.config [--write PATH]``: print (or write) the deviation table."""
    argv = sys.argv[1:] if argv is None else argv
    text = deviations_markdown()
    if argv[:1] == ["--write"] and len(argv) == 2:
        with open(argv[1], "w") as fh:
            fh.write(text)
        return 0
    if argv:
        print("usage: python -m lego.config [--write PATH]", file=sys.stderr)
        return 2
    sys.stdout.write(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
