"""Leveled masks: 3D scale, co-visible neighbours and local peak-based level assignment (Sec 3.1).

Level convention (used everywhere in the project, the database included): levels are 1-based,
1 = coarsest, at most L = ``MAX_LEVELS`` = 8 (Supp B); level 0 is the root of the segment tree (the
whole scene) and is never a mask level. In a `LevelAssignment` a mask with level 0 was *dropped*
(too few liftable pixels), and every consumer ignores it.

The stage, as the paper describes it, with the choices it leaves open (each measured on the
synthetic world by ``bench/bench_levels.py``; the figures are in the issue note):

1. **Mask lifting** (Sec 3.1, "Mask Lifting and 3D Scale Estimation"). Each mask's pixels are lifted
   to 3D and its scale is ``s_i = 2 * sqrt(sum_d std_d(P_i)^2)`` (population std over the lifted
   points). The paper's pixel-to-point map F comes from MASt3R-SfM; here it is one of
   (``LevelParams.lift``):

   - ``"depth"`` (default): the rendered expected depth through the camera,
     ``X = R^T (depth * K^-1 [u + 0.5, v + 0.5, 1] - t)``: one point per pixel, on the rendered
     surface, continuous — the closest analogue of a per-pixel point map;
   - ``"gaussian"``: the centre of the pixel's heaviest Gaussian: never a "flying" point between a
     foreground and a background surface, but quantised to the Gaussians and offset from the surface
     by large Gaussians.

   Before lifting, masks are eroded by a disk of ``erosion_radius`` pixels (the image border does not
   erode), so boundary pixels, whose expected depth mixes foreground and background and whose SAM
   boundary is jittered, do not inflate the std. A mask whose erosion leaves fewer than
   ``min_points`` liftable pixels is lifted un-eroded (thin and far-away parts would otherwise
   vanish); one with fewer than ``min_points`` liftable pixels even then is dropped (level 0).
   Liftable pixels have rendered opacity ``alpha >= min_alpha``.

2. **Co-visible neighbours** N(m_i): masks of every view that share 3D region with m_i, through the
   Gaussians each mask sees. Two sparse mask x Gaussian incidence matrices are built from the top-K
   contributions of the (eroded) mask pixels: ``hits[i, g]`` = number of m_i's pixels whose heaviest
   Gaussian is g, and ``support[i, g]`` = 1 if g carries weight >= ``support_min_weight`` at one of
   m_i's pixels (top-K, not only the heaviest, so that a far view whose pixel spans several Gaussians
   still "sees" all of them). The directed containment ``c(i -> j)`` is the share of m_i's pixels
   that land on a Gaussian m_j sees, one sparse product ``(hits / rowsum) @ support.T``; the overlap
   is normalised by the *smaller* side, ``overlap = max(c(i -> j), c(j -> i))``, so a part is a
   neighbour of the whole that contains it (and of the same part seen from another view), but
   siblings side by side are not. ``m_j in N(m_i)`` iff ``overlap >= overlap_threshold``.

3. **Local peaks** (Sec 3.1, "Local Peak-based Mask Level Assignment"). The histogram of
   ``ln s`` over ``N(m_i) U {m_i}`` (log bins of width ``bin_width``: hierarchy levels are scale
   *ratios*, so log bins give every level the same resolution), smoothed by a Gaussian of
   ``smoothing`` bins (the paper says "histogram"; with tens of masks a raw histogram has spurious
   one-count peaks; the kernel is scaled so that an isolated mask still counts 1), then ``scipy.signal.find_peaks`` with prominence
   ``>= max(min_prominence, rel_prominence * max)``: the number of peaks adapts to the region. At
   most ``max_levels`` peaks are kept (the most prominent), sorted coarse to fine, and
   ``l_i = argmin_l |ln s_i - ln p_l|`` (in log scale by default: a mask between two peaks goes to
   the one it is closer to in *ratio*; ``log_assignment=False`` uses the paper's literal linear
   ``|s_i - p_l|``).

Two baselines on the same masks, for measurement (`lego.eval.levels`): `granularity_levels`
(level = SAM's tag + 1, as LangSplat / THGS) and `scale_levels` with `global_scale_thresholds`
(one set of scale thresholds for the whole scene, as GARField / SAGA).
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from pathlib import Path

import numpy as np
import scipy.sparse as sp
import torch
from scipy.ndimage import binary_erosion, gaussian_filter1d
from scipy.signal import find_peaks
from torch import Tensor

from lego.errors import ConfigError, MaskError
from lego.masks.maskset import MaskSet
from lego.render.contributions import Contributions
from lego.scene.cameras import Cameras

__all__ = [
    "MAX_LEVELS",
    "LevelParams",
    "LevelDiagnostics",
    "LevelAssignment",
    "MaskLift",
    "assign_levels",
    "lift_masks",
    "mask_incidence",
    "covisibility",
    "local_peaks",
    "granularity_levels",
    "scale_levels",
    "global_scale_thresholds",
    "save_histogram_png",
]

MAX_LEVELS = 8  # L of the paper (Supp B)


@dataclass
class LevelParams:
    """Every knob of the level stage (defaults measured on the synthetic world, see the module doc)."""

    lift: str = "depth"  # "depth" (expected depth through the camera) | "gaussian" (heaviest Gaussian's centre)
    erosion_radius: int = 2  # px, disk radius of the mask erosion before lifting (0 = none)
    boundary: str = "core"  # "core": drop pixels outside the eroded core's depth range | "erode": lift the eroded mask
    depth_margin: float = 0.05  # "core": the core's depth range widened by this share of its far end
    min_alpha: float = 0.5  # a pixel is liftable when its rendered opacity is at least this
    min_points: int = 8  # fewer liftable pixels (even un-eroded) -> the mask is dropped (level 0)
    support_min_weight: float = 0.05  # a Gaussian is "seen" by a mask if its weight w at one mask pixel >= this
    overlap_threshold: float = 0.5  # m_j in N(m_i) iff max(c(i->j), c(j->i)) >= this
    bin_width: float = 0.1  # width of a histogram bin in ln(scale) (0.1 = 10.5% steps)
    smoothing: float = 1.0  # std of the Gaussian smoothing of the histogram, in bins (0 = raw histogram)
    min_prominence: float = 0.5  # a peak's prominence must be >= this many masks ...
    rel_prominence: float = 0.1  # ... and >= this share of the histogram's maximum
    max_levels: int = MAX_LEVELS  # at most this many peaks (levels) per region
    log_assignment: bool = True  # l_i = argmin |ln s_i - ln p_l| (True) or |s_i - p_l| (False, literal)

    def validate(self) -> None:
        """Raise `ConfigError` naming the first invalid field."""
        if self.lift not in ("depth", "gaussian"):
            raise ConfigError(f"LevelParams.lift must be 'depth' or 'gaussian', got {self.lift!r}")
        if self.boundary not in ("core", "erode"):
            raise ConfigError(f"LevelParams.boundary must be 'core' or 'erode', got {self.boundary!r}")
        if not self.depth_margin >= 0:
            raise ConfigError(f"LevelParams.depth_margin must be >= 0, got {self.depth_margin!r}")
        if not isinstance(self.erosion_radius, (int, np.integer)) or self.erosion_radius < 0:
            raise ConfigError(f"LevelParams.erosion_radius must be an integer >= 0, got {self.erosion_radius!r}")
        if not isinstance(self.min_points, (int, np.integer)) or self.min_points < 2:
            raise ConfigError(f"LevelParams.min_points must be an integer >= 2, got {self.min_points!r}")
        if not isinstance(self.max_levels, (int, np.integer)) or not 1 <= self.max_levels <= MAX_LEVELS:
            raise ConfigError(f"LevelParams.max_levels must be an integer in 1..{MAX_LEVELS}, got {self.max_levels!r}")
        for name, lo, hi in (
            ("min_alpha", 0.0, 1.0), ("support_min_weight", 0.0, 1.0), ("overlap_threshold", 0.0, 1.0),
            ("rel_prominence", 0.0, 1.0),
        ):
            v = getattr(self, name)
            if not lo <= v <= hi:
                raise ConfigError(f"LevelParams.{name} must be in [{lo}, {hi}], got {v!r}")
        if not self.bin_width > 0:
            raise ConfigError(f"LevelParams.bin_width must be > 0, got {self.bin_width!r}")
        if not self.smoothing >= 0 or not self.min_prominence >= 0:
            raise ConfigError("LevelParams.smoothing and min_prominence must be >= 0")

    def to_dict(self) -> dict:
        return {f.name: getattr(self, f.name) for f in fields(self)}


@dataclass
class LevelDiagnostics:
    """Per-mask diagnostics of `assign_levels`, over the pool of all views' masks.

    Pooled mask t is mask ``index[t]`` of view ``view[t]``; view v's masks are
    ``offsets[v]:offsets[v + 1]``.
    """

    view: np.ndarray  # [T] int64
    index: np.ndarray  # [T] int64
    offsets: np.ndarray  # [V + 1] int64
    n_points: np.ndarray  # [T] int64 lifted points behind s_i (0 = dropped)
    n_neighbours: np.ndarray  # [T] int64 |N(m_i)| (without m_i)
    peaks: list[np.ndarray]  # [T] peak scales p_1 > ... > p_L (linear units), empty for dropped masks
    neighbours: sp.csr_matrix  # [T, T] bool co-visibility, no diagonal
    log_scales: np.ndarray  # [T] ln s_i (nan for dropped masks)
    bin_edges: np.ndarray  # [B + 1] ln-scale histogram edges shared by all regions
    params: LevelParams = field(default_factory=LevelParams)

    def pooled(self, view: int, mask: int) -> int:
        """Pool index of mask `mask` of view `view`."""
        if not 0 <= view < len(self.offsets) - 1:
            raise ConfigError(f"view {view} out of range 0..{len(self.offsets) - 2}")
        n = int(self.offsets[view + 1] - self.offsets[view])
        if not 0 <= mask < n:
            raise ConfigError(f"mask {mask} out of range for view {view}, which has {n} masks")
        return int(self.offsets[view] + mask)

    def histogram(self, t: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Region histogram of pooled mask t: (bin centres ln s [B], raw counts [B], smoothed [B])."""
        region = np.append(self.neighbours.indices[self.neighbours.indptr[t]:self.neighbours.indptr[t + 1]], t)
        ls = self.log_scales[region]
        raw, _ = np.histogram(ls[np.isfinite(ls)], bins=self.bin_edges)
        raw = raw.astype(np.float64)
        smooth = _smooth(raw, self.params.smoothing)
        return 0.5 * (self.bin_edges[1:] + self.bin_edges[:-1]), raw, smooth


@dataclass
class LevelAssignment:
    """Levels of every mask of every view (see the level convention in the module docstring)."""

    levels: list[np.ndarray]  # per view, [M_v] int64 level 1..L (0 = mask dropped)
    scales: list[np.ndarray]  # per view, [M_v] float64 s_i (nan for dropped masks)
    n_levels: int  # L actually used (max level present; 0 if every mask was dropped)
    diagnostics: LevelDiagnostics


@dataclass
class MaskLift:
    """One view's masks lifted to 3D (output of `lift_masks`)."""

    pixels: sp.csr_matrix  # [M, H*W] bool: the pixels each mask was lifted from (eroded, liftable)
    n_points: np.ndarray  # [M] int64 (0 = dropped)
    scales: np.ndarray  # [M] float64 s_i = 2 sqrt(sum_d std_d^2), nan for dropped masks
    centroids: np.ndarray  # [M, 3] float64 mean lifted point, nan for dropped masks


# -- 1. lifting ------------------------------------------------------------------------------------


def _disk(radius: int) -> np.ndarray:
    r = np.arange(-radius, radius + 1)
    return (r[:, None] ** 2 + r[None, :] ** 2) <= radius * radius


def _pixel_points(contrib: Contributions, viewmat: Tensor, K: Tensor, means: Tensor, lift: str):
    """World points [H*W, 3] float64 of every pixel, and which pixels are usable [H*W] bool."""
    H, W = contrib.shape
    if lift == "depth":
        depth = contrib.depth.reshape(-1).double().numpy()
        Kd = K.double().numpy()
        v, u = np.mgrid[0:H, 0:W]
        x = (u.reshape(-1) + 0.5 - Kd[0, 2]) / Kd[0, 0]
        y = (v.reshape(-1) + 0.5 - Kd[1, 2]) / Kd[1, 1]
        cam = np.stack([x, y, np.ones_like(x)], 1) * depth[:, None]
        Vm = viewmat.double().numpy()
        R, t = Vm[:3, :3], Vm[:3, 3]
        points = (cam - t) @ R  # R^T (x - t) for row vectors
        ok = depth > 0
    else:
        top = contrib.ids[..., 0].reshape(-1).long()
        ok = (top >= 0).numpy()
        points = means.detach().double()[top.clamp_min(0)].cpu().numpy()
    return points, ok


def _row_range(rows_mask: np.ndarray, values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Min and max of `values` ``[n]`` over the set entries of each row of ``[M, n]`` (inf, -inf if none)."""
    M = rows_mask.shape[0]
    rows, cols = np.nonzero(rows_mask)
    lo, hi = np.full(M, np.inf), np.full(M, -np.inf)
    if rows.size:
        first = np.flatnonzero(np.r_[True, rows[1:] != rows[:-1]])
        v = values[cols]
        lo[rows[first]] = np.minimum.reduceat(v, first)
        hi[rows[first]] = np.maximum.reduceat(v, first)
    return lo, hi


def lift_masks(masks: MaskSet, contrib: Contributions, viewmat: Tensor, K: Tensor, means: Tensor,
               params: LevelParams) -> MaskLift:
    """Lift one view's masks to 3D and measure ``s_i`` (module doc, step 1).

    masks: ``[M, H, W]``; contrib: the view's contributions ``[H, W, K]``; viewmat ``[4, 4]``
    world-to-camera (OpenCV); K ``[3, 3]``; means ``[N, 3]`` Gaussian centres (``lift="gaussian"``).
    """
    M = len(masks)
    points, ok = _pixel_points(contrib, viewmat, K, means, params.lift)
    ok &= contrib.alpha.reshape(-1).numpy() >= params.min_alpha
    full = masks.masks.reshape(M, -1) & ok[None]
    use = full
    if params.erosion_radius > 0 and M:
        eroded = binary_erosion(masks.masks, structure=_disk(params.erosion_radius)[None], border_value=1)
        eroded = eroded.reshape(M, -1) & ok[None]
        enough = eroded.sum(1) >= params.min_points
        if params.boundary == "erode":
            use = np.where(enough[:, None], eroded, full)
        else:  # "core": keep the full mask's pixels whose camera depth lies in the eroded core's range
            Vm = viewmat.double().numpy()
            z = points @ Vm[2, :3] + Vm[2, 3]  # [H*W] camera depth of the lifted points
            core = np.where(enough[:, None], eroded, full)
            lo, hi = _row_range(core, z)  # [M] depth range of each core
            pad = params.depth_margin * hi
            rows, cols = np.nonzero(full)
            inside = (z[cols] >= (lo - pad)[rows]) & (z[cols] <= (hi + pad)[rows])
            use = np.zeros_like(full)
            use[rows[inside], cols[inside]] = True
    n = use.sum(1).astype(np.int64)
    keep = n >= params.min_points
    use &= keep[:, None]
    n = np.where(keep, n, 0)
    E = sp.csr_matrix(use, dtype=np.float64)
    centre = points[ok].mean(0) if ok.any() else np.zeros(3)
    P = points - centre  # centred in the view for a stable E[x^2] - E[x]^2
    nn = np.maximum(n, 1)[:, None]
    mean = (E @ P) / nn
    var = np.clip((E @ (P * P)) / nn - mean * mean, 0.0, None)
    scales = np.where(keep, 2.0 * np.sqrt(var.sum(1)), np.nan)
    centroids = np.where(keep[:, None], mean + centre, np.nan)
    return MaskLift(E.astype(bool), n, scales, centroids)


# -- 2. co-visible neighbours ----------------------------------------------------------------------


def mask_incidence(pixels: sp.csr_matrix, contrib: Contributions, n_gaussians: int,
                   min_weight: float) -> tuple[sp.csr_matrix, sp.csr_matrix]:
    """Sparse mask x Gaussian incidence of one view (module doc, step 2).

    pixels: ``[M, H*W]`` bool (from `lift_masks`). Returns ``hits [M, N]`` float64 (pixels of the
    mask whose heaviest Gaussian is g) and ``support [M, N]`` bool (g has weight >= `min_weight` at
    one of the mask's pixels, among the top-K contributors).
    """
    HW = pixels.shape[1]
    ids = contrib.ids.reshape(HW, -1).long().numpy()
    w = contrib.weights.reshape(HW, -1).float().numpy()
    top = ids[:, 0]
    r = np.flatnonzero(top >= 0)
    heaviest = sp.csr_matrix((np.ones(r.size), (r, top[r])), shape=(HW, n_gaussians))
    rr, kk = np.nonzero((ids >= 0) & (w >= min_weight))
    seen = sp.csr_matrix((np.ones(rr.size), (rr, ids[rr, kk])), shape=(HW, n_gaussians))
    seen.sum_duplicates()
    E = pixels.astype(np.float64)
    hits = (E @ heaviest).tocsr()
    support = (E @ seen).tocsr()
    support.data[:] = 1.0
    return hits, support.astype(bool)


def covisibility(hits: sp.csr_matrix, support: sp.csr_matrix, threshold: float) -> tuple[sp.csr_matrix, sp.csr_matrix]:
    """Overlaps and co-visible neighbours of pooled masks, by one sparse product (module doc, step 2).

    hits ``[T, N]``, support ``[T, N]`` (pooled over views). Returns ``overlap [T, T]`` float64 with
    ``overlap[i, j] = max(c(i -> j), c(j -> i))``, ``c(i -> j)`` = share of m_i's hits on Gaussians
    m_j supports, and ``neighbours [T, T]`` bool (``overlap >= threshold``, diagonal removed).
    """
    rows = np.asarray(hits.sum(1)).reshape(-1)
    inv = np.divide(1.0, rows, out=np.zeros_like(rows), where=rows > 0)
    contain = (sp.diags(inv) @ hits @ support.astype(np.float64).T).tocsr()  # [T, T] c(i -> j)
    overlap = contain.maximum(contain.T).tocsr()
    overlap.setdiag(0.0)
    overlap.eliminate_zeros()
    nb = overlap >= threshold if threshold > 0 else overlap > 0
    return overlap, sp.csr_matrix(nb, dtype=bool)


# -- 3. local peaks --------------------------------------------------------------------------------


def _smooth(counts: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian smoothing along the last axis, scaled so that one isolated mask peaks at 1: the
    smoothed histogram and the prominences stay in units of masks."""
    if sigma <= 0:
        return counts
    impulse = np.zeros(int(8 * sigma) + 3)
    impulse[impulse.size // 2] = 1.0
    peak = gaussian_filter1d(impulse, sigma, mode="constant").max()
    return gaussian_filter1d(counts, sigma, axis=-1, mode="constant") / peak


def _bin_edges(log_scales: np.ndarray, bin_width: float, smoothing: float) -> np.ndarray:
    finite = log_scales[np.isfinite(log_scales)]
    pad = (3.0 * smoothing + 2.0) * bin_width  # room for a peak at the extremes to rise and fall
    lo, hi = (finite.min(), finite.max()) if finite.size else (0.0, 0.0)
    n = int(np.ceil((hi - lo + 2 * pad) / bin_width)) + 1
    return lo - pad + bin_width * np.arange(n + 1)


def local_peaks(log_scales: np.ndarray, neighbours: sp.csr_matrix, params: LevelParams,
                bin_edges: np.ndarray | None = None) -> tuple[np.ndarray, list[np.ndarray]]:
    """Peaks of every mask's region histogram and its level (module doc, step 3).

    log_scales: ``[T]`` ln s_i (nan = dropped); neighbours ``[T, T]`` bool. Returns
    ``levels [T]`` int64 (0 for dropped masks) and, per mask, the peak scales in ln, coarse to fine.
    """
    T = log_scales.shape[0]
    if bin_edges is None:
        bin_edges = _bin_edges(log_scales, params.bin_width, params.smoothing)
    nb = bin_edges.size - 1
    alive = np.isfinite(log_scales)
    idx = np.flatnonzero(alive)
    b = np.clip(((log_scales[idx] - bin_edges[0]) / params.bin_width).astype(np.int64), 0, nb - 1)
    onehot = sp.csr_matrix((np.ones(idx.size), (idx, b)), shape=(T, nb))
    region = (neighbours.astype(np.float64) + sp.identity(T, format="csr")).tocsr()
    counts = (region[idx] @ onehot).toarray()  # [T_alive, B]: scales of N(m_i) U {m_i}
    counts = _smooth(counts, params.smoothing)
    centres = 0.5 * (bin_edges[1:] + bin_edges[:-1])
    levels = np.zeros(T, np.int64)
    peaks: list[np.ndarray] = [np.zeros(0)] * T
    for row, t in zip(counts, idx):
        top = row.max()
        pk, props = find_peaks(row, prominence=max(params.min_prominence, params.rel_prominence * top))
        if pk.size == 0:  # a flat-topped region (all masks in one bin, no smoothing): its maximum
            pk, prom = np.array([int(np.argmax(row))]), np.array([top])
        else:
            prom = props["prominences"]
        if pk.size > params.max_levels:
            pk = pk[np.sort(np.argsort(-prom, kind="stable")[: params.max_levels])]
        p = centres[pk][::-1]  # coarse (large scale) to fine
        peaks[t] = p
        if params.log_assignment:
            d = np.abs(log_scales[t] - p)
        else:
            d = np.abs(np.exp(log_scales[t]) - np.exp(p))
        levels[t] = int(np.argmin(d)) + 1
    return levels, peaks


# -- the stage ---------------------------------------------------------------------------------------


def _check_inputs(masks: list[MaskSet], contributions: list[Contributions], cameras: Cameras, means: Tensor) -> None:
    V = len(cameras)
    if len(masks) != V or len(contributions) != V:
        raise MaskError(f"need one MaskSet and one Contributions per camera: {V} cameras, "
                        f"{len(masks)} mask sets, {len(contributions)} contributions")
    if not isinstance(means, Tensor) or means.ndim != 2 or means.shape[1] != 3:
        raise MaskError(f"means must be a [N, 3] tensor, got {getattr(means, 'shape', type(means))}")
    N = means.shape[0]
    for v in range(V):
        w, h = cameras.size(v)
        if masks[v].shape != (h, w):
            raise MaskError(f"view {v} ({cameras.names[v]}): masks are {masks[v].shape} (H, W) but the camera is "
                            f"{h}x{w}; masks must be made at the camera's resolution")
        if contributions[v].shape != (h, w):
            raise MaskError(f"view {v} ({cameras.names[v]}): contributions are {contributions[v].shape} (H, W) "
                            f"but the camera is {h}x{w}; render them with the same cameras")
        top_id = int(contributions[v].ids.max()) if contributions[v].ids.numel() else -1
        if top_id >= N:
            raise MaskError(f"view {v} ({cameras.names[v]}): contributions name Gaussian "
                            f"{top_id} but only {N} means were given")


def _progress(quiet: bool):
    from rich.console import Console
    from rich.progress import Progress

    return Progress(console=Console(stderr=True), disable=quiet, transient=True)


def assign_levels(masks: list[MaskSet], contributions: list[Contributions], cameras: Cameras,
                  means: Tensor, params: LevelParams = LevelParams(), quiet: bool = False) -> LevelAssignment:
    """Assign every mask of every view a 3D-consistent structural level (Sec 3.1; module doc).

    masks: per view a `MaskSet` ``[M_v, H, W]``; contributions: per view ``[H, W, K]``; cameras: the
    V views (OpenCV); means: ``[N, 3]`` Gaussian centres (the ids in `contributions` index them).
    """
    params.validate()
    _check_inputs(masks, contributions, cameras, means)
    V = len(cameras)
    N = int(means.shape[0])
    lifts, hits, support = [], [], []
    with _progress(quiet) as progress:
        task = progress.add_task("levels: lifting masks", total=V)
        for v in range(V):
            lift = lift_masks(masks[v], contributions[v], cameras.viewmats[v], cameras.Ks[v], means, params)
            h, s = mask_incidence(lift.pixels, contributions[v], N, params.support_min_weight)
            lifts.append(lift)
            hits.append(h)
            support.append(s)
            progress.advance(task)
        counts = np.array([len(m) for m in masks], np.int64)
        offsets = np.concatenate([[0], np.cumsum(counts)])
        T = int(offsets[-1])
        H = sp.vstack(hits, format="csr") if T else sp.csr_matrix((0, N))
        S = sp.vstack(support, format="csr") if T else sp.csr_matrix((0, N), dtype=bool)
        _, nbrs = covisibility(H, S, params.overlap_threshold)
        scales = np.concatenate([lf.scales for lf in lifts]) if T else np.zeros(0)
        log_scales = np.log(np.where(scales > 0, scales, np.nan)) if T else np.zeros(0)
        # A zero scale (every lifted point identical) is a point: it joins the smallest bin.
        finite = log_scales[np.isfinite(log_scales)]
        floor = finite.min() if finite.size else 0.0
        log_scales = np.where(np.isfinite(scales) & (scales <= 0), floor, log_scales)
        edges = _bin_edges(log_scales, params.bin_width, params.smoothing)
        progress.add_task("levels: local peaks", total=None)
        pooled, peaks = local_peaks(log_scales, nbrs, params, edges)
    n_points = np.concatenate([lf.n_points for lf in lifts]) if T else np.zeros(0, np.int64)
    diag = LevelDiagnostics(
        view=np.repeat(np.arange(V), counts), index=np.concatenate([np.arange(c) for c in counts]) if T else np.zeros(0, np.int64),
        offsets=offsets, n_points=n_points, n_neighbours=np.diff(nbrs.indptr).astype(np.int64),
        peaks=[np.exp(p) for p in peaks], neighbours=nbrs, log_scales=log_scales, bin_edges=edges, params=params,
    )
    return LevelAssignment(
        levels=[pooled[offsets[v]:offsets[v + 1]] for v in range(V)],
        scales=[lf.scales for lf in lifts],
        n_levels=int(pooled.max()) if T else 0,
        diagnostics=diag,
    )


# -- baselines ---------------------------------------------------------------------------------------


def granularity_levels(masks: list[MaskSet]) -> list[np.ndarray]:
    """Baseline: level = SAM's granularity tag + 1 (whole 1, part 2, subpart 3), as LangSplat / THGS.

    Masks without a tag (-1) are dropped (level 0).
    """
    return [np.where(m.granularity >= 0, m.granularity.astype(np.int64) + 1, 0) for m in masks]


def scale_levels(masks: list[MaskSet], scales: list[np.ndarray], thresholds) -> list[np.ndarray]:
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


def global_scale_thresholds(scales: list[np.ndarray], params: LevelParams = LevelParams()) -> np.ndarray:
    """Thresholds for `scale_levels`: the peaks of the *scene-wide* ln-scale histogram (same bins,
    smoothing and prominence rule as the local one, at most ``max_levels`` peaks), cut at the
    geometric midpoints between consecutive peaks. The baseline thus differs from LEGO only by being
    global instead of local. Returns the thresholds, descending (linear units).
    """
    params.validate()
    s = np.concatenate([np.asarray(x, np.float64) for x in scales]) if scales else np.zeros(0)
    s = s[np.isfinite(s) & (s > 0)]
    if s.size == 0:
        return np.zeros(0)
    ls = np.log(s)
    T = ls.size
    everyone = sp.csr_matrix(np.ones((1, T), bool))  # one region holding every mask
    nb = sp.vstack([everyone, sp.csr_matrix((T - 1, T), dtype=bool)]).tocsr()
    _, peaks = local_peaks(ls, nb, params)
    p = peaks[0]
    return np.exp(0.5 * (p[1:] + p[:-1]))


# -- picture -----------------------------------------------------------------------------------------


def save_histogram_png(assignment: LevelAssignment, view: int, mask: int, path: str | Path) -> Path:
    """Save the region histogram of one mask (`view`, `mask`), its peaks and its level as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    d = assignment.diagnostics
    t = d.pooled(view, mask)
    if not np.isfinite(d.log_scales[t]):
        raise ConfigError(f"mask {mask} of view {view} was dropped (no liftable pixels): it has no histogram")
    centres, raw, smooth = d.histogram(t)
    x = np.exp(centres)
    fig, ax = plt.subplots(figsize=(7, 3.2), dpi=110)
    ax.bar(x, raw, width=x * (np.exp(d.params.bin_width) - 1), align="center", color="#9bb7d4", label="masks")
    ax.plot(x, smooth, color="#1f4e79", lw=1.5, label="smoothed")
    for lvl, p in enumerate(d.peaks[t], start=1):
        ax.axvline(p, color="#c0392b", ls="--", lw=1)
        ax.text(p, ax.get_ylim()[1] * 0.95, f"p{lvl}", color="#c0392b", ha="center", va="top", fontsize=8)
    s = np.exp(d.log_scales[t])
    ax.axvline(s, color="#27ae60", lw=2, label=f"s_i = {s:.3g} -> level {assignment.levels[view][mask]}")
    ax.set_xscale("log")
    ax.set_xlabel("3D scale s (scene units, log axis)")
    ax.set_ylabel("masks in N(m_i) U {m_i}")
    ax.set_title(f"view {view}, mask {mask}: {int(d.n_neighbours[t])} co-visible neighbours, {len(d.peaks[t])} peaks")
    ax.legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path)
    plt.close(fig)
    return path
