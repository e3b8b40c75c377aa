"""Simulated SAM: multi-granularity masks from ground truth, with SAM's view dependence and noise.

SAM's automatic mask generator returns, per prompt, three masks (whole, part, subpart) whose meaning
depends on how big things look in the image: in a far view "whole" is the flowerpot, in a close-up
it is a flower (Fig. 2a of the paper). Sec. 3.1 exists to undo exactly this. The simulator
reproduces it from the per-pixel ground truth of each view (`GroundTruth.view_maps`):

1. For every visible object o (at least ``min_pixels`` pixels) its *apparent size* a is the square
   root of the share of the image its visible pixels' bounding box covers (the extent, not the
   pixel count, so that a sparse bouquet looks as big as it spans). Its start depth is ``s = 1`` while ``a <= whole_size`` and one
   depth deeper per further factor `level_zoom`: ``s = 1 + ceil(log(a / whole_size) / log(level_zoom))``,
   clamped so that three depths remain where the object has them (``s <= max(1, deepest - 2)``).
   With probability ``level_slip_rate`` the start slips one depth up or down (SAM is not a
   deterministic function of size).
2. Granularity g = 0, 1, 2 emits the regions of the object's map at depth ``s + g``. A branch that
   stops above that depth (the pot, a leaf at depth 2, seen at depth 3) repeats its region; a
   region already emitted at a coarser granularity is not emitted again, as SAM's generator removes
   duplicates by non-maximum suppression. Regions smaller than ``min_pixels`` are not emitted.
3. Noise (`SamNoise`, all off in `SamNoise.clean()`): a mask merges with a touching sibling of the
   same parent with probability ``merge_rate``; its boundary moves by a smooth random displacement
   field of ``jitter_px`` pixels std and ``jitter_smooth_px`` correlation length; it is dropped with
   probability ``drop_rate``; each view gets Poisson(``spurious_per_view``) small spurious masks
   (an ellipse of ``spurious_radius_px`` radii cut to the part under its centre, granularity 1 or 2).
4. Score (SAM's predicted IoU): the IoU of the emitted mask with the ground-truth region it was
   made from (for a spurious mask: with the best-matching node), plus N(0, ``score_std``), clipped
   to [0, 1]. Clean masks score exactly 1.

The output of one view is exactly a `lego.masks.maskset.MaskSet`. `granularity_shift` measures the
view dependence on any list of MaskSets (real SAM's too) against the ground truth.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Sequence

import numpy as np

from lego.errors import ConfigError
from lego.masks.maskset import MaskSet
from lego.synthetic.groundtruth import GroundTruth

__all__ = ["SamNoise", "SamModel", "simulate_sam", "simulate_view", "start_depth", "apparent_size", "granularity_shift",
           "GranularityShift"]


@dataclass(frozen=True)
class SamNoise:
    """Noise of the simulated SAM (defaults: a plausible ViT-H automatic mask generator)."""

    drop_rate: float = 0.08  # probability that a mask is not emitted
    jitter_px: float = 0.8  # std of the boundary displacement (pixels)
    jitter_smooth_px: float = 3.0  # correlation length of that displacement field (pixels)
    merge_rate: float = 0.06  # probability that a mask is merged with a touching sibling
    spurious_per_view: float = 1.5  # mean number of small spurious masks per view (Poisson)
    spurious_radius_px: tuple[float, float] = (1.5, 4.0)  # their ellipse semi-axes range (pixels)
    level_slip_rate: float = 0.05  # probability that an object's start depth slips by one in a view
    score_std: float = 0.03  # std of the noise added to a mask's IoU to make its score

    def __post_init__(self) -> None:
        for name in ("drop_rate", "merge_rate", "level_slip_rate"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ConfigError(f"SamNoise.{name} must be in [0, 1], got {getattr(self, name)}")
        for name in ("jitter_px", "jitter_smooth_px", "spurious_per_view", "score_std"):
            if not getattr(self, name) >= 0.0:
                raise ConfigError(f"SamNoise.{name} must be >= 0, got {getattr(self, name)}")
        lo, hi = self.spurious_radius_px
        if not 0 < lo <= hi:
            raise ConfigError(f"SamNoise.spurious_radius_px must be 0 < lo <= hi, got {self.spurious_radius_px}")

    @classmethod
    def clean(cls) -> "SamNoise":
        """No noise at all: masks are the ground-truth regions, scores are 1."""
        return cls(drop_rate=0.0, jitter_px=0.0, merge_rate=0.0, spurious_per_view=0.0, level_slip_rate=0.0,
                   score_std=0.0)

    @property
    def is_clean(self) -> bool:
        return self == SamNoise.clean()


@dataclass(frozen=True)
class SamModel:
    """The granularity model of the simulated SAM (applies with and without noise)."""

    whole_size: float = 0.3  # apparent size (sqrt of bbox image share) up to which "whole" is the object
    level_zoom: float = 2.0  # each further factor of apparent size starts one depth deeper
    min_pixels: int = 8  # smallest region emitted (also at least min_area_frac of the image)
    min_area_frac: float = 0.0005
    noise: SamNoise = field(default_factory=SamNoise)

    def __post_init__(self) -> None:
        if not 0 < self.whole_size <= 1 or not self.level_zoom > 1:
            raise ConfigError(f"SamModel needs 0 < whole_size <= 1 and level_zoom > 1, got {self.whole_size}, {self.level_zoom}")
        if self.min_pixels < 1 or not 0 <= self.min_area_frac < 1:
            raise ConfigError(f"SamModel needs min_pixels >= 1 and 0 <= min_area_frac < 1")

    def min_area(self, height: int, width: int) -> int:
        return max(self.min_pixels, int(math.ceil(self.min_area_frac * height * width)))

    def to_json(self) -> dict:
        return asdict(self)


def apparent_size(region: np.ndarray) -> float:
    """sqrt of the share of the image covered by the bounding box of `region` ``[H, W]`` bool."""
    ys = np.flatnonzero(region.any(1))
    xs = np.flatnonzero(region.any(0))
    if not len(ys):
        return 0.0
    return math.sqrt((ys[-1] - ys[0] + 1) * (xs[-1] - xs[0] + 1) / region.size)


def start_depth(apparent: float, deepest: int, model: SamModel) -> int:
    """The depth SAM's "whole" granularity maps to for an object of apparent size `apparent`
    (sqrt of its image share) whose deepest node is at depth `deepest` (step 1 of the module doc)."""
    s = 1 if apparent <= model.whole_size else 1 + math.ceil(math.log(apparent / model.whole_size) / math.log(model.level_zoom))
    return int(min(s, max(1, deepest - 2)))


def _jitter(mask: np.ndarray, amp: float, smooth: float, rng: np.random.Generator) -> np.ndarray:
    """`mask` with its boundary displaced by a smooth random field of std `amp` pixels."""
    from scipy.ndimage import distance_transform_edt, gaussian_filter

    ys, xs = np.nonzero(mask)
    m = int(math.ceil(3 * amp)) + 2
    y0, y1 = max(0, ys.min() - m), min(mask.shape[0], ys.max() + m + 1)
    x0, x1 = max(0, xs.min() - m), min(mask.shape[1], xs.max() + m + 1)
    crop = mask[y0:y1, x0:x1]
    signed = distance_transform_edt(~crop) - distance_transform_edt(crop)  # > 0 outside, < 0 inside
    noise = gaussian_filter(rng.standard_normal(crop.shape), smooth, mode="reflect")
    noise *= amp / max(float(noise.std()), 1e-9)
    out = np.zeros_like(mask)
    out[y0:y1, x0:x1] = signed < noise
    return out


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    union = np.logical_or(a, b).sum()
    return float(np.logical_and(a, b).sum() / union) if union else 0.0


def simulate_view(truth: GroundTruth, v: int, model: SamModel, rng: np.random.Generator) -> MaskSet:
    """The simulated SAM output of view `v` (module docstring, steps 1-4)."""
    from scipy.ndimage import binary_dilation

    noise = model.noise
    maps = truth.view_maps(v)
    D, H, W = maps.shape[0] - 1, maps.shape[1], maps.shape[2]
    min_area = model.min_area(H, W)
    areas = truth.node_areas(v)
    masks, grans, scores = [], [], []
    for obj in np.unique(maps[1][maps[1] >= 0]):
        obj = int(obj)
        if areas[obj] < min_area:
            continue
        deepest = truth.subtree_depth(obj)
        inside = maps[1] == obj
        s = start_depth(apparent_size(inside), deepest, model)
        if noise.level_slip_rate and rng.random() < noise.level_slip_rate:
            s = int(np.clip(s + rng.choice([-1, 1]), 1, max(1, deepest - 2)))
        emitted: set[int] = set()
        for g in range(3):
            d = s + g
            if d > D:
                break
            regions = [int(n) for n in np.unique(maps[d][inside]) if areas[int(n)] >= min_area and int(n) not in emitted]
            consumed: set[int] = set()
            for n in regions:
                if n in consumed:
                    continue
                emitted.add(n)
                source = maps[d] == n
                mask = source
                if noise.merge_rate and rng.random() < noise.merge_rate:
                    parent = truth.nodes[n].parent
                    touching = np.unique(maps[d][binary_dilation(source) & ~source])
                    sibs = [int(t) for t in touching if t >= 0 and int(t) in regions and int(t) not in emitted
                            and int(t) != n and truth.nodes[int(t)].parent == parent]
                    if sibs:
                        other = sibs[int(rng.integers(len(sibs)))]
                        consumed.add(other)
                        emitted.add(other)
                        mask = source | (maps[d] == other)
                if noise.jitter_px > 0:
                    mask = _jitter(mask, noise.jitter_px, noise.jitter_smooth_px, rng)
                if noise.drop_rate and rng.random() < noise.drop_rate:
                    continue
                if mask.sum() < min_area:
                    continue
                masks.append(mask)
                grans.append(g)
                scores.append(_iou(mask, source))
    fg = np.flatnonzero(maps[D].reshape(-1) >= 0)
    n_spurious = int(rng.poisson(noise.spurious_per_view)) if noise.spurious_per_view and len(fg) else 0
    yy, xx = np.mgrid[0:H, 0:W]
    for _ in range(n_spurious):
        p = int(fg[rng.integers(len(fg))])
        cy, cx = divmod(p, W)
        ry, rx = rng.uniform(*noise.spurious_radius_px, size=2)
        th = rng.uniform(0, math.pi)
        dy, dx = yy - cy, xx - cx
        u, w = dx * math.cos(th) + dy * math.sin(th), -dx * math.sin(th) + dy * math.cos(th)
        mask = ((u / rx) ** 2 + (w / ry) ** 2 <= 1.0) & (maps[D] == maps[D, cy, cx])
        if mask.sum() < min_area:
            continue
        masks.append(mask)
        grans.append(int(rng.integers(1, 3)))
        scores.append(truth.match_mask(v, mask).iou)
    if not masks:
        return MaskSet.empty(H, W)
    sc = np.asarray(scores, np.float64)
    if noise.score_std:
        sc = sc + rng.normal(0.0, noise.score_std, len(sc))
    return MaskSet(np.stack(masks), np.asarray(grans, np.int8), np.clip(sc, 0.0, 1.0).astype(np.float32))


def simulate_sam(truth: GroundTruth, seed: int = 0, model: SamModel | None = None,
                 views: Sequence[int] | None = None) -> list[MaskSet]:
    """Simulated SAM masks of every view in `views` (default: all), deterministic from `seed`."""
    model = SamModel() if model is None else model
    views = range(len(truth.view_names)) if views is None else views
    return [simulate_view(truth, v, model, np.random.default_rng(np.random.SeedSequence([seed, 4, v]))) for v in views]


@dataclass(frozen=True)
class GranularityShift:
    """How often the same GT node gets different granularity tags in different views."""

    n_masks: int  # masks looked at
    n_matched: int  # masks matched to a node with IoU >= min_iou
    n_nodes: int  # nodes matched in at least two views
    n_shifted: int  # of those, nodes with at least two distinct tags
    fraction: float  # n_shifted / n_nodes
    fraction_deep: float  # the same among nodes of objects with >= 3 levels
    monotonic: float  # of view pairs with different tags, share where the view showing the node larger has the coarser tag
    by_depth: dict  # depth -> {"nodes": n, "shifted": n, "fraction": f}

    def to_json(self) -> dict:
        out = asdict(self)
        out["by_depth"] = {str(k): v for k, v in self.by_depth.items()}
        return out


def granularity_shift(masksets: Sequence[MaskSet], truth: GroundTruth, views: Sequence[int] | None = None,
                      min_iou: float = 0.5) -> GranularityShift:
    """Match every mask to its GT node (`GroundTruth.match_mask`, IoU >= `min_iou`) and measure the
    view dependence of the tags: the share of nodes seen in >= 2 views that carry >= 2 distinct
    granularities, and whether the closer view (the node covering more pixels) gives the coarser tag."""
    views = list(range(len(masksets))) if views is None else list(views)
    if len(views) != len(masksets):
        raise ConfigError(f"{len(masksets)} mask sets for {len(views)} views")
    obs: dict[int, list[tuple[int, int, int]]] = {}  # node -> (view, tag, node area in view)
    n_masks = n_matched = 0
    for v, ms in zip(views, masksets):
        areas = truth.node_areas(v)
        for mask, g in zip(ms.masks, ms.granularity):
            n_masks += 1
            if g < 0:
                continue
            m = truth.match_mask(v, mask)
            if m.node <= 0 or m.iou < min_iou:
                continue
            n_matched += 1
            obs.setdefault(m.node, []).append((v, int(g), int(areas[m.node])))
    deep_objects = {o["id"] for o in truth.objects if o.get("levels", 0) >= 3}
    by_depth: dict[int, dict] = {}
    n_nodes = n_shifted = n_deep = n_deep_shifted = agree = pairs = 0
    for node, seen in obs.items():
        per_view = {}
        for v, g, a in seen:  # one observation per view: the coarsest tag given to the node there
            if v not in per_view or g < per_view[v][0]:
                per_view[v] = (g, a)
        if len(per_view) < 2:
            continue
        tags = {g for g, _ in per_view.values()}
        shifted = len(tags) > 1
        depth = truth.nodes[node].depth
        stats = by_depth.setdefault(depth, {"nodes": 0, "shifted": 0})
        stats["nodes"] += 1
        stats["shifted"] += shifted
        n_nodes += 1
        n_shifted += shifted
        if truth.nodes[node].object in deep_objects:
            n_deep += 1
            n_deep_shifted += shifted
        vals = list(per_view.values())
        for i in range(len(vals)):
            for j in range(i + 1, len(vals)):
                (gi, ai), (gj, aj) = vals[i], vals[j]
                if gi != gj and ai != aj:
                    pairs += 1
                    agree += (gi < gj) == (ai > aj)
    for stats in by_depth.values():
        stats["fraction"] = stats["shifted"] / stats["nodes"]
    return GranularityShift(n_masks, n_matched, n_nodes, n_shifted, n_shifted / n_nodes if n_nodes else 0.0,
                            n_deep_shifted / n_deep if n_deep else 0.0, agree / pairs if pairs else 0.0,
                            dict(sorted(by_depth.items())))
