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
4. Failure modes of SAM's automatic mask generator (`SamNoise`, off in ``clean`` and ``mild``):
   - *straddling parts* (``straddle_rate``): beside a part mask, a mask across its border with a
     touching region (a disc on a border pixel cut to the two regions): overlapping, not nested;
   - *leaking wholes* (``leak_rate``, ``leak_px``): an object mask takes the pixels of its support
     within ``leak_px`` of it (the background below it for an object on the floor);
   - *near-duplicates* (``duplicate_rate``, ``duplicate_shift_px``): a mask gets a copy moved by up
     to ``duplicate_shift_px`` pixels and re-jittered (then, with the same probability, another,
     up to three), which NMS at SAM's thresholds does not remove: several masks for one node;
   - *stuff* (``stuff_per_view``, ``shadow_rate``): Poisson(``stuff_per_view``) background masks
     per view, the back-wall and floor regions of a random tilted horizon (also split at a random
     column), and per object standing on something a shadow mask: its lowest third in the image
     moved down and sideways, cut to the support and the background;
   - *cross-object wholes* (``cross_object_rate``): beside an object mask, a whole merging it with a
     touching object (the mug with the box it stands on, two neighbours as one);
   - *colour-driven splits* (``texture_split_rate``, ``texture_contrast``): a leaf part whose pixels
     in the render fall into two brightness classes (2-means) more than ``texture_contrast`` apart
     (stripes, checker, a printed label, a strong shading edge) is emitted as the connected pieces
     of those classes instead of as one mask; this needs the views' renders (``images``);
   - *thin parts missed* (``thin_px``): every mask is opened by a ``thin_px``-square, so spokes,
     stems and handle loops narrower than that vanish from their own masks and from their wholes';
   - *wrong tags* (``tag_error_rate``): a mask's granularity is replaced by a uniformly random one
     (SAM's three outputs are not depths);
   - *loose scores* (``score_quality``, ``score_floor``): the score mixes the true IoU with weight
     ``score_quality`` and a uniform draw in [``score_floor``, 1] (SAM is confident on bad masks).
5. Score (SAM's predicted IoU): the IoU of the emitted mask with the ground-truth region it was
   made from (for a spurious mask: with the best-matching node; stuff and shadows: 1), mixed as in
   step 4, plus N(0, ``score_std``), clipped to [0, 1]. Clean masks score exactly 1.

Profiles (`SamNoise.profile`, `lego synth --sam-profile`): ``clean`` (none of it), ``mild`` (the
`SamNoise` defaults: steps 3 and 5 only), ``realistic`` (every failure mode; about 95 masks per
view on the default tabletop scene at 128 px), ``harsh`` (all of them stronger). Everything is
seeded: a view's output is a pure function of (ground truth, render, seed, view).

The output of one view is exactly a `lego.masks.maskset.MaskSet`. `granularity_shift` measures the
view dependence, and `mask_statistics` what the masks look like (masks per view, non-nested pairs,
duplicates, cross-object and background masks, tag agreement with depth, IoU with the ground truth,
how well the scores track it), on any list of MaskSets (real SAM's too) against the ground truth.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Sequence

import numpy as np

from lego.errors import ConfigError
from lego.masks.maskset import MaskSet
from lego.synthetic.groundtruth import GroundTruth

__all__ = ["PROFILES", "SamNoise", "SamModel", "simulate_sam", "simulate_view", "start_depth", "apparent_size", "granularity_shift",
           "GranularityShift", "MaskStats", "mask_statistics"]


PROFILES = ("clean", "mild", "realistic", "harsh")


@dataclass(frozen=True)
class SamNoise:
    """Noise of the simulated SAM (defaults: the ``mild`` profile; `profile` gives the others).

    The first block is boundary noise; the second the failure modes of SAM's automatic mask
    generator (module docstring, step 4), all off by default and in `clean`."""

    drop_rate: float = 0.08  # probability that a mask is not emitted
    jitter_px: float = 0.8  # std of the boundary displacement (pixels)
    jitter_smooth_px: float = 3.0  # correlation length of that displacement field (pixels)
    merge_rate: float = 0.06  # probability that a mask is merged with a touching sibling
    spurious_per_view: float = 1.5  # mean number of small spurious masks per view (Poisson)
    spurious_radius_px: tuple[float, float] = (1.5, 4.0)  # their ellipse semi-axes range (pixels)
    level_slip_rate: float = 0.05  # probability that an object's start depth slips by one in a view
    score_std: float = 0.03  # std of the noise added to a mask's IoU to make its score
    # failure modes of the automatic mask generator
    straddle_rate: float = 0.0  # per part mask: an extra mask across its border with a touching region
    leak_rate: float = 0.0  # per object mask: it leaks into its support (the floor: the background below it)
    leak_px: int = 3  # how far a leak reaches (pixels)
    duplicate_rate: float = 0.0  # per mask: probability of a near-duplicate (and of each further one, up to 3)
    duplicate_shift_px: int = 2  # a near-duplicate is the mask moved by up to this many pixels, re-jittered
    stuff_per_view: float = 0.0  # mean number of background "stuff" masks per view (wall and floor regions)
    shadow_rate: float = 0.0  # per object standing on something: a mask of its shadow on the support
    cross_object_rate: float = 0.0  # per object mask: an extra whole merging it with a touching object
    texture_split_rate: float = 0.0  # per leaf region with two colour classes: split into their pieces
    texture_contrast: float = 0.08  # brightness gap of the two classes that counts as a pattern (0..1)
    thin_px: int = 0  # structures narrower than this (pixels) are not seen: masks are opened by it
    tag_error_rate: float = 0.0  # probability that a mask's tag is replaced by a uniformly random one
    score_quality: float = 1.0  # weight of the true IoU in the score; the rest is uniform in [score_floor, 1]
    score_floor: float = 0.75

    def __post_init__(self) -> None:
        for name in ("drop_rate", "merge_rate", "level_slip_rate", "straddle_rate", "leak_rate", "duplicate_rate",
                     "shadow_rate", "cross_object_rate", "texture_split_rate", "texture_contrast", "tag_error_rate",
                     "score_quality", "score_floor"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ConfigError(f"SamNoise.{name} must be in [0, 1], got {getattr(self, name)}")
        for name in ("jitter_px", "jitter_smooth_px", "spurious_per_view", "score_std", "stuff_per_view"):
            if not getattr(self, name) >= 0.0:
                raise ConfigError(f"SamNoise.{name} must be >= 0, got {getattr(self, name)}")
        for name in ("leak_px", "duplicate_shift_px", "thin_px"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                raise ConfigError(f"SamNoise.{name} must be an int >= 0, got {value!r}")
        lo, hi = self.spurious_radius_px
        if not 0 < lo <= hi:
            raise ConfigError(f"SamNoise.spurious_radius_px must be 0 < lo <= hi, got {self.spurious_radius_px}")

    @classmethod
    def clean(cls) -> "SamNoise":
        """No noise at all: masks are the ground-truth regions, scores are 1."""
        return cls(drop_rate=0.0, jitter_px=0.0, merge_rate=0.0, spurious_per_view=0.0, level_slip_rate=0.0,
                   score_std=0.0)

    @classmethod
    def profile(cls, name: str) -> "SamNoise":
        """The noise of profile `name` (`PROFILES`): ``clean`` (none), ``mild`` (boundary noise,
        drops, merges, a few spurious masks: the defaults), ``realistic`` (every failure mode of the
        automatic mask generator at the rates of a ViT-H generator on cluttered tabletop photos),
        ``harsh`` (all of them stronger)."""
        if name not in PROFILES:
            raise ConfigError(f"unknown SAM profile {name!r}; choose one of {', '.join(PROFILES)}")
        if name == "clean":
            return cls.clean()
        if name == "mild":
            return cls()
        if name == "realistic":
            return cls(drop_rate=0.10, jitter_px=1.0, merge_rate=0.08, spurious_per_view=4.0, level_slip_rate=0.15,
                       score_std=0.05, straddle_rate=0.25, leak_rate=0.3, leak_px=3, duplicate_rate=0.4,
                       duplicate_shift_px=2, stuff_per_view=4.0, shadow_rate=0.4, cross_object_rate=0.25,
                       texture_split_rate=0.6, thin_px=2, tag_error_rate=0.25, score_quality=0.4)
        return cls(drop_rate=0.15, jitter_px=1.5, merge_rate=0.15, spurious_per_view=8.0, level_slip_rate=0.3,
                   score_std=0.08, straddle_rate=0.45, leak_rate=0.5, leak_px=5, duplicate_rate=0.55,
                   duplicate_shift_px=3, stuff_per_view=7.0, shadow_rate=0.7, cross_object_rate=0.45,
                   texture_split_rate=0.9, thin_px=3, tag_error_rate=0.45, score_quality=0.15)

    @property
    def is_clean(self) -> bool:
        return self == SamNoise.clean()

    @property
    def needs_images(self) -> bool:
        """Whether simulating needs the rendered images (colour-driven splits)."""
        return self.texture_split_rate > 0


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


def _shift(mask: np.ndarray, dy: int, dx: int) -> np.ndarray:
    """`mask` moved by (dy, dx) pixels, nothing wrapping around."""
    out = np.zeros_like(mask)
    H, W = mask.shape
    out[max(0, dy):H + min(0, dy), max(0, dx):W + min(0, dx)] = mask[max(0, -dy):H - max(0, dy), max(0, -dx):W - max(0, dx)]
    return out


def _disc(shape: tuple[int, int], cy: float, cx: float, r: float) -> np.ndarray:
    yy, xx = np.ogrid[0:shape[0], 0:shape[1]]
    return (yy - cy) ** 2 + (xx - cx) ** 2 <= r * r


def _colour_pieces(image: np.ndarray, region: np.ndarray, contrast: float, min_area: int) -> list[np.ndarray]:
    """The connected pieces of the two brightness classes of `region` (a 2-means threshold on the
    pixels' mean RGB) when the classes differ by more than `contrast`; empty otherwise."""
    from scipy.ndimage import label

    lum = image[region].mean(1)
    t = float(lum.mean())
    for _ in range(8):
        lo, hi = lum[lum <= t], lum[lum > t]
        if not len(lo) or not len(hi):
            return []
        t = 0.5 * float(lo.mean() + hi.mean())
    lo, hi = lum[lum <= t], lum[lum > t]
    if not len(lo) or not len(hi) or hi.mean() - lo.mean() < contrast:
        return []
    dark = np.zeros_like(region)
    dark[region] = lum <= t
    pieces = []
    for cls in (dark, region & ~dark):
        lab, n = label(cls)
        pieces += [lab == i for i in range(1, n + 1) if (lab == i).sum() >= min_area]
    return pieces if len(pieces) >= 2 else []


def _stuff_regions(background: np.ndarray, rng: np.random.Generator, min_area: int) -> list[np.ndarray]:
    """Candidate "stuff" masks of a view's background: a tilted horizon at a random height splits it
    into back-wall and floor regions, each also split at a random column; connected pieces of at
    least 4 x `min_area` pixels."""
    from scipy.ndimage import label

    H, W = background.shape
    yy, xx = np.mgrid[0:H, 0:W]
    horizon = rng.uniform(0.25, 0.75) * H + math.tan(rng.uniform(-0.15, 0.15)) * (xx - W / 2)
    out = []
    for side in (background & (yy < horizon), background & (yy >= horizon)):
        col = rng.uniform(0.3, 0.7) * W
        for part in (side, side & (xx < col), side & (xx >= col)):
            lab, n = label(part)
            out += [lab == i for i in range(1, n + 1) if (lab == i).sum() >= 4 * min_area]
    return out


def simulate_view(truth: GroundTruth, v: int, model: SamModel, rng: np.random.Generator,
                  image: np.ndarray | None = None) -> MaskSet:
    """The simulated SAM output of view `v` (module docstring, steps 1-5); `image` ``[H, W, 3]`` is
    the view's render, needed by the colour-driven splits (``SamNoise.needs_images``)."""
    from scipy.ndimage import binary_dilation, binary_opening

    noise = model.noise
    maps = truth.view_maps(v)
    D, H, W = maps.shape[0] - 1, maps.shape[1], maps.shape[2]
    if noise.needs_images and (image is None or np.shape(image)[:2] != (H, W)):
        raise ConfigError(f"the SAM noise splits parts by colour: give view {v}'s {W}x{H} render (images=...)")
    min_area = model.min_area(H, W)
    areas = truth.node_areas(v)
    background = maps[0] < 0
    masks, grans, scores = [], [], []

    def emit(mask: np.ndarray, g: int, source: np.ndarray | None) -> None:
        """Keep `mask` (tag `g`, score = IoU with `source`, 1 without) and its near-duplicates."""
        masks.append(mask)
        grans.append(g)
        scores.append(_iou(mask, source) if source is not None else 1.0)
        for _ in range(3):
            if not (noise.duplicate_rate and rng.random() < noise.duplicate_rate):
                break
            k = noise.duplicate_shift_px
            dy, dx = (int(x) for x in rng.integers(-k, k + 1, 2))
            dup = _shift(mask, dy, dx)
            if noise.jitter_px > 0 and dup.any():
                dup = _jitter(dup, noise.jitter_px, noise.jitter_smooth_px, rng)
            if dup.sum() >= min_area:
                masks.append(dup)
                grans.append(g)
                scores.append(_iou(dup, source) if source is not None else 1.0)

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
                if noise.thin_px:  # what is narrower than thin_px is not seen
                    mask = binary_opening(mask, np.ones((noise.thin_px, noise.thin_px), bool))
                    if mask.sum() < min_area:
                        continue
                if d == 1 and noise.leak_rate and rng.random() < noise.leak_rate:
                    mask = mask | _leak(truth, maps, obj, mask, noise.leak_px)
                pieces = [mask]
                if (noise.texture_split_rate and truth.subtree_depth(n) == truth.nodes[n].depth
                        and rng.random() < noise.texture_split_rate):
                    pieces = _colour_pieces(image, mask, noise.texture_contrast, min_area) or pieces
                for piece in pieces:
                    if noise.jitter_px > 0:
                        piece = _jitter(piece, noise.jitter_px, noise.jitter_smooth_px, rng)
                    if noise.drop_rate and rng.random() < noise.drop_rate:
                        continue
                    if piece.sum() < min_area:
                        continue
                    emit(piece, g, source)
                if g >= 1 and noise.straddle_rate and rng.random() < noise.straddle_rate:
                    straddle = _straddle(maps[d], source, n, rng)
                    if straddle is not None and straddle.sum() >= min_area:
                        emit(straddle, g, source)
                if d == 1 and noise.cross_object_rate and rng.random() < noise.cross_object_rate:
                    ring = binary_dilation(inside, iterations=2) & ~inside
                    near = [int(o) for o in np.unique(maps[1][ring]) if o > 0 and areas[int(o)] >= min_area]
                    if near:
                        other = near[int(rng.integers(len(near)))]
                        emit(inside | (maps[1] == other), 0, source)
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
    if noise.stuff_per_view and background.any():
        stuff = _stuff_regions(background, rng, min_area)
        k = min(len(stuff), int(rng.poisson(noise.stuff_per_view)))
        for i in rng.choice(len(stuff), size=k, replace=False) if k else ():
            emit(stuff[int(i)], int(rng.integers(0, 2)), None)
    if noise.shadow_rate:
        for o in truth.objects:
            if o.get("support") is None or areas[o["id"]] < min_area or not rng.random() < noise.shadow_rate:
                continue
            shadow = _shadow(maps, o["id"], o["support"], rng)
            if shadow.sum() >= min_area:
                emit(shadow, int(rng.integers(1, 3)), None)
    if not masks:
        return MaskSet.empty(H, W)
    sc = np.asarray(scores, np.float64)
    if noise.score_quality < 1.0:
        sc = noise.score_quality * sc + (1.0 - noise.score_quality) * rng.uniform(noise.score_floor, 1.0, len(sc))
    if noise.score_std:
        sc = sc + rng.normal(0.0, noise.score_std, len(sc))
    tags = np.asarray(grans, np.int8)
    if noise.tag_error_rate:
        wrong = rng.random(len(tags)) < noise.tag_error_rate
        tags[wrong] = rng.integers(0, 3, int(wrong.sum()))
    return MaskSet(np.stack(masks), tags, np.clip(sc, 0.0, 1.0).astype(np.float32))


def _leak(truth: GroundTruth, maps: np.ndarray, obj: int, mask: np.ndarray, px: int) -> np.ndarray:
    """Pixels an object mask leaks into: its support's region within `px` of it, or for an object on
    the floor the background within `px` below its centre row."""
    from scipy.ndimage import binary_dilation

    support = next((o.get("support") for o in truth.objects if o["id"] == obj), None)
    ring = binary_dilation(mask, iterations=max(px, 1)) & ~mask
    if support is not None:
        return ring & (maps[1] == support)
    rows = np.flatnonzero(mask.any(1))
    below = np.zeros_like(mask)
    below[int(rows.mean()) + 1:] = True
    return ring & below & (maps[0] < 0)


def _straddle(region_map: np.ndarray, source: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray | None:
    """A mask across the border of region `n` and a touching region: a disc on a border pixel cut to
    the two regions, radius 0.5-1 times the equivalent radius of `n` (so it holds part of each)."""
    from scipy.ndimage import binary_dilation

    ring = binary_dilation(source) & ~source & (region_map >= 0)
    if not ring.any():
        return None
    ys, xs = np.nonzero(ring)
    i = int(rng.integers(len(ys)))
    other = region_map == region_map[ys[i], xs[i]]
    r = math.sqrt(source.sum() / math.pi) * rng.uniform(0.5, 1.0)
    return _disc(source.shape, ys[i], xs[i], max(r, 1.5)) & (source | other)


def _shadow(maps: np.ndarray, obj: int, support: int, rng: np.random.Generator) -> np.ndarray:
    """A shadow mask of object `obj` on its support: its lowest third in the image moved down by a
    sixth of its height and sideways by a quarter of its width, cut to the support and background."""
    from scipy.ndimage import binary_dilation

    inside = maps[1] == obj
    ys, xs = np.nonzero(inside)
    h, w = ys.max() - ys.min() + 1, xs.max() - xs.min() + 1
    base = inside.copy()
    base[: int(ys.max() - h / 3)] = False
    moved = _shift(base, int(round(h / 6)), int(round(rng.choice([-1, 1]) * w / 4)))
    moved = binary_dilation(moved, iterations=1)
    return moved & ((maps[1] == support) | (maps[0] < 0)) & ~inside


def simulate_sam(truth: GroundTruth, seed: int = 0, model: SamModel | None = None,
                 views: Sequence[int] | None = None, images: Sequence[np.ndarray] | None = None) -> list[MaskSet]:
    """Simulated SAM masks of every view in `views` (default: all), deterministic from `seed`;
    `images` (one ``[H, W, 3]`` render per view of `views`) are needed by profiles that split parts
    by colour (``SamNoise.needs_images``)."""
    model = SamModel() if model is None else model
    views = list(range(len(truth.view_names)) if views is None else views)
    if images is not None and len(images) != len(views):
        raise ConfigError(f"{len(images)} images for {len(views)} views")
    return [simulate_view(truth, v, model, np.random.default_rng(np.random.SeedSequence([seed, 4, v])),
                          None if images is None else images[i]) for i, v in enumerate(views)]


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


@dataclass(frozen=True)
class MaskStats:
    """What a set of masks looks like against the ground truth (`mask_statistics`)."""

    n_views: int
    n_masks: int
    masks_per_view: float  # mean
    masks_per_view_min: int
    masks_per_view_max: int
    non_nested: float  # of the mask pairs of a view sharing >= 20 % of the smaller one, share where it lies < 80 % inside
    duplicate_rate: float  # share of matched masks whose node has another matched mask in the view
    cross_object_rate: float  # share of masks covering >= half of the visible region of two objects or more
    background_rate: float  # share of masks with more than half of their pixels on the background
    tag_agreement: float  # of nested matched pairs (ancestor, descendant node), share with the ancestor's tag coarser
    mean_iou: float  # mean IoU of a mask with its best ground-truth node (`GroundTruth.match_mask`)
    score_iou_corr: float  # Pearson correlation of the masks' scores with that IoU (0 when either is constant)

    def to_json(self) -> dict:
        return {k: (round(v, 4) if isinstance(v, float) else v) for k, v in asdict(self).items()}


def mask_statistics(masksets: Sequence[MaskSet], truth: GroundTruth, views: Sequence[int] | None = None,
                    min_iou: float = 0.5) -> MaskStats:
    """Measure `masksets` (one per view of `views`, default all; any SAM's, simulated or real)
    against the ground truth: the figures of `MaskStats`. A mask is matched to a node when its IoU
    with it (`GroundTruth.match_mask`) is at least `min_iou`; the tag agreement counts, in each
    view, the pairs of matched masks whose nodes are ancestor and descendant."""
    views = list(range(len(masksets))) if views is None else list(views)
    if len(views) != len(masksets):
        raise ConfigError(f"{len(masksets)} mask sets for {len(views)} views")
    counts, ious, score_list = [], [], []
    pairs = non_nested = dups = cross = bg = agree = nested = 0
    for v, ms in zip(views, masksets):
        counts.append(len(ms))
        if not len(ms):
            continue
        maps = truth.view_maps(v)
        areas_gt = truth.node_areas(v)
        flat = ms.masks.reshape(len(ms), -1)
        m = flat.astype(np.float32)
        inter = m @ m.T
        area = np.diag(inter).copy()
        iu = np.triu_indices(len(ms), 1)
        inside = inter[iu] / np.maximum(np.minimum(area[iu[0]], area[iu[1]]), 1)
        overlap = inside >= 0.2  # not two neighbours whose jittered borders touch
        pairs += int(overlap.sum())
        non_nested += int((overlap & (inside < 0.8)).sum())
        objects = maps[1].reshape(-1)
        bg += int((flat[:, objects < 0].sum(1) > 0.5 * area).sum())
        matched = []
        for i in range(len(ms)):
            hit = np.bincount(objects[flat[i] & (objects >= 0)], minlength=len(truth.nodes))
            cover = hit / np.maximum(areas_gt, 1)
            cross += int((cover[1:] >= 0.5).sum() >= 2)
            match = truth.match_mask(v, ms.masks[i])
            ious.append(match.iou)
            score_list.append(float(ms.scores[i]))
            if match.node > 0 and match.iou >= min_iou:
                matched.append((match.node, int(ms.granularity[i])))
        per_node = np.bincount([a for a, _ in matched], minlength=len(truth.nodes))
        dups += int(sum(per_node[a] > 1 for a, _ in matched))
        for a, ga in matched:
            for b, gb in matched:
                if a != b and truth.nodes[b].depth > truth.nodes[a].depth and truth.path[b, truth.nodes[a].depth] == a:
                    nested += 1
                    agree += ga < gb
    n = sum(counts)
    ious_a, scores_a = np.asarray(ious), np.asarray(score_list)
    corr = float(np.corrcoef(ious_a, scores_a)[0, 1]) if n > 1 and ious_a.std() > 0 and scores_a.std() > 0 else 0.0
    return MaskStats(len(views), n, n / len(views) if views else 0.0, min(counts, default=0), max(counts, default=0),
                     non_nested / pairs if pairs else 0.0, dups / n if n else 0.0, cross / n if n else 0.0,
                     bg / n if n else 0.0, agree / nested if nested else 0.0,
                     float(ious_a.mean()) if n else 0.0, corr)
