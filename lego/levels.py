"""Leveled masks: 3D scale, co-visible neighbours and local peak-based level assignment (Sec 3.1).

Level convention (used everywhere in the project, the database included): levels are 1-based,
1 = coarsest, at most L = ``MAX_LEVELS`` = 8 (Supp B); level 0 is the root of the segment tree (the
whole scene) and is never a mask level. In a `LevelAssignment` a mask with level 0 was *dropped*
(too few liftable pixels), and every consumer ignores it.

The stage as the paper describes it; the `paper` preset (`lego.config`) is its literal reading, the
defaults (`lego.config.LevelParams`) add the measured *deviations* listed after it.

1. **Mask lifting** (Sec 3.1, "Mask Lifting and 3D Scale Estimation"). Each mask's pixels are lifted
   to 3D and its scale is ``s_i = 2 * sqrt(sum_d std_d(P_i)^2)`` (population std of the lifted
   points). The paper's map F comes from MASt3R-SfM; here (``lift``) it is the rendered expected
   depth through the camera (``"depth"``, default) or the centre of the pixel's heaviest Gaussian (``"gaussian"``). Boundary pixels must not
   inflate the std: with ``boundary="core"`` (default) the mask eroded by ``erosion_radius`` px only
   fixes the camera-depth range (widened by ``depth_margin``), and the full mask's pixels in it are
   lifted; ``"erode"`` lifts the eroded mask. A mask with fewer than ``min_points`` liftable pixels
   (``alpha >= min_alpha``) is dropped.
2. **Co-visible neighbours** N(m_i): masks of every view sharing 3D region with m_i, through the
   Gaussians each mask sees (``hits``: heaviest Gaussian per pixel; ``support``: weight >=
   ``support_min_weight`` in the top K at one of its pixels; with ``support_share > 0``, also at
   least that share of the Gaussian's weight in the view on the mask's pixels, so a Gaussian that
   only bleeds into a mask's edge is not the mask's: off by default, docs/levels.md). The
   containment ``c(i -> j)`` is the share of m_i's hits on Gaussians m_j sees; ``m_j in N(m_i)``
   iff ``max(c(i -> j), c(j -> i)) >= overlap_threshold`` (a part neighbours its whole, not its
   siblings). The *mutual group* of m_i: the masks with both containments ``>=
   mutual_threshold``, i.e. the same 3D region seen from other views.
3. **Local peaks** (Sec 3.1, "Local Peak-based Mask Level Assignment"). A histogram of ``ln s`` over
   ``N(m_i) U {m_i}`` (log bins of ``bin_width``, smoothed by ``smoothing`` bins), peaks by
   ``scipy.signal.find_peaks`` with prominence ``>= max(min_prominence, rel_prominence * max)``, at
   most ``max_levels`` of them, coarse to fine, and ``l_i = argmin_l |ln s_i - ln p_l|``
   (``log_assignment=False``: the paper's literal ``|s_i - p_l|``).

Deviations (defaults; all off in the `paper` preset, rows of `lego.config.DEVIATIONS`):

- **Cut masks do not vote** (``cut_masks_vote=False``): a mask touching the image border sees part
  of its region, so its s_i is a lower bound. It stays out of the other masks' histograms and
  still gets a level.
- **Framed overlap for cut masks** (``framed_overlap="cut"``): against a cut m_j, c(i -> j) counts
  only m_i's hits on Gaussians m_j's view sees. Unframed, a cut view of a whole is never mutual with
  an uncut one and keeps its own, too small, scale.
- **Consensus scale** (``consensus_scale=True``): histograms and argmin use the median s over m_i's
  uncut mutual group, a view-independent estimate of a region whose visible extent changes with the
  viewpoint. `LevelAssignment.scales` keeps each mask's own s_i.
- **Consensus level** (``consensus_level=True``): each mask takes its mutual group's most common
  level, "the collective consensus of its co-visible neighbours" (Sec 3.1) applied to the level; a
  tie goes to the best-observed member. The vote repeats on its own output until no level changes
  (``consensus_rounds``, at most 10), since mutual groups are not transitive.
- **Containment nesting** (``nest_containers=True``): scale alone cannot tell a part from a whole
  of nearly its size (a bouquet is 0.83 of its flowerpot's scale, so both get level 1). Between
  the argmin and the vote, each mask is put at least one level below each of its *containers*
  (`containers`: masks of any view that hold it, ``c(i -> j) >= nest_containment``, are not mutual
  with it, not cut, and larger, by ``nest_margin`` in ln s with a coarser SAM tag or by
  ``nest_margin_untagged`` whatever the tags), to a fixed point (`nest_levels`). The vote then
  leaves out every mutual pair that links a mask to a container or to a container's mutual
  partner (`apart_from_containers`), so it cannot carry the nesting onto whole objects nor pull a
  part back through its container's group. It trades view consistency for levels nearer the true
  depths.
- **Nesting after the vote** (``nest_after_vote=True``): the vote can move a container deeper,
  so the nesting is applied once more to its output and no mask ends at or above a container's
  level. Without it, a flower mask graded 2 that its group votes to 3 leaves its blossom, nested
  below the 2, at the flower's own level.
- **Stacking within a view** (``view_stacking=True``, ``stack_containment`` = 0.8):
  masks of one level can nest in one view (from above a flower is mostly its blossom, so their
  masks are mutual and share a level; from the side a box, its walls and one wall are nearly the
  same pixels), and what they hold would be graded just below the stack, a level the stack's own
  masks also fill. Last in the stage, every
  mask is put at least one level below each larger mask of its own view that holds
  ``stack_containment`` of its pixels and that it does not hold back (a near-copy, SAM's one
  region twice, is no stack; `view_holders`, `nest_levels`).

`lego.eval.levels` scores the stage against two baselines on the same masks: SAM's granularity tags
(as LangSplat / THGS) and one set of scale thresholds for the whole scene (as GARField / SAGA).

``docs/levels.md`` explains each choice with its figure and the command that measures it
(``lego eval levels``, ``bench/bench_levels.py --sweep``); ``docs/deviations.md`` gives each
deviation's figure.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import scipy.sparse as sp
from scipy.ndimage import binary_erosion, gaussian_filter1d
from scipy.signal import find_peaks
from torch import Tensor

from lego.config import MAX_LEVELS, LevelParams
from lego.errors import ConfigError, MaskError
from lego.masks.maskset import MaskSet
from lego.render.contributions import Contributions
from lego.scene.cameras import Cameras

__all__ = [
    "LevelDiagnostics",
    "LevelAssignment",
    "MaskLift",
    "assign_levels",
    "lift_masks",
    "mask_incidence",
    "view_support",
    "covisibility",
    "mutual_groups",
    "consensus_scales",
    "local_peaks",
    "consensus_levels",
    "containers",
    "nest_levels",
    "apart_from_containers",
    "view_holders",
    "save_histogram_png",
]

# peak memory of `assign_levels` per containment kept by `covisibility`: 0.49 GB over its inputs for
# 7.05 M pairs (36,117 masks, `python bench/bench_levels.py --quick --mask-counts 1000`), rounded up
BYTES_PER_PAIR = 80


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
    cut: np.ndarray  # [T] bool the mask touches the image border
    n_neighbours: np.ndarray  # [T] int64 |N(m_i)| (without m_i)
    n_mutual: np.ndarray  # [T] int64 size of the mutual group (without m_i)
    peaks: list[np.ndarray]  # [T] peak scales p_1 > ... > p_L (linear units), empty for dropped masks
    argmin_levels: np.ndarray  # [T] int64 l_i of the peaks, before the nesting and the consensus-level step
    nested: np.ndarray  # [T] bool the containment nesting graded the mask below its argmin or its voted level
    neighbours: sp.csr_matrix  # [T, T] bool co-visibility, no diagonal
    log_scales: np.ndarray  # [T] ln of the scale used in histograms and argmin (nan = dropped)
    voters: np.ndarray  # [T] bool the mask counts in the other masks' histograms
    bin_edges: np.ndarray  # [B + 1] ln-scale histogram edges shared by all regions
    mutual: sp.csr_matrix  # [T, T] bool the mutual groups (no diagonal)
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
        nb = self.neighbours.indices[self.neighbours.indptr[t]:self.neighbours.indptr[t + 1]]
        region = np.append(nb[self.voters[nb]], t)
        ls = self.log_scales[region]
        raw, _ = np.histogram(ls[np.isfinite(ls)], bins=self.bin_edges)
        raw = raw.astype(np.float64)
        return 0.5 * (self.bin_edges[1:] + self.bin_edges[:-1]), raw, _smooth(raw, self.params.smoothing)


@dataclass
class LevelAssignment:
    """Levels of every mask of every view (see the level convention in the module docstring)."""

    levels: list[np.ndarray]  # per view, [M_v] int64 level 1..L (0 = mask dropped)
    scales: list[np.ndarray]  # per view, [M_v] float64 s_i of the mask itself (nan for dropped masks)
    n_levels: int  # L actually used (max level present; 0 if every mask was dropped)
    diagnostics: LevelDiagnostics


@dataclass
class MaskLift:
    """One view's masks lifted to 3D (output of `lift_masks`)."""

    pixels: sp.csr_matrix  # [M, H*W] bool: the pixels each mask was lifted from
    n_points: np.ndarray  # [M] int64 (0 = dropped)
    scales: np.ndarray  # [M] float64 s_i = 2 sqrt(sum_d std_d^2), nan for dropped masks
    centroids: np.ndarray  # [M, 3] float64 mean lifted point, nan for dropped masks
    cut: np.ndarray  # [M] bool the mask touches the image border


# -- 1. lifting ------------------------------------------------------------------------------------


def _disk(radius: int) -> np.ndarray:
    r = np.arange(-radius, radius + 1)
    return (r[:, None] ** 2 + r[None, :] ** 2) <= radius * radius


def _pixel_points(contrib: Contributions, viewmat: Tensor, K: Tensor, means: Tensor, lift: str):
    """World points [H*W, 3] float64 of every pixel, and which pixels have one [H*W] bool."""
    H, W = contrib.shape
    if lift == "depth":
        depth = contrib.depth.reshape(-1).double().numpy()
        Kd = K.double().numpy()
        v, u = np.mgrid[0:H, 0:W]
        x = (u.reshape(-1) + 0.5 - Kd[0, 2]) / Kd[0, 0]
        y = (v.reshape(-1) + 0.5 - Kd[1, 2]) / Kd[1, 1]
        cam = np.stack([x, y, np.ones_like(x)], 1) * depth[:, None]
        Vm = viewmat.double().numpy()
        points = (cam - Vm[:3, 3]) @ Vm[:3, :3]  # R^T (x - t) for row vectors
        return points, depth > 0
    top = contrib.ids[..., 0].reshape(-1).numpy()
    return means.detach().double().cpu().numpy()[np.maximum(top, 0)], top >= 0


def _row_range(rows: np.ndarray, values: np.ndarray, M: int) -> tuple[np.ndarray, np.ndarray]:
    """Min and max of `values` per row id in `rows` (both ``[n]``) over ``M`` rows (inf, -inf if none)."""
    lo, hi = np.full(M, np.inf), np.full(M, -np.inf)
    np.minimum.at(lo, rows, values)
    np.maximum.at(hi, rows, values)
    return lo, hi


def lift_masks(masks: MaskSet, contrib: Contributions, viewmat: Tensor, K: Tensor, means: Tensor,
               params: LevelParams) -> MaskLift:
    """Lift one view's masks to 3D and measure ``s_i`` (module doc, step 1).

    masks: ``[M, H, W]``; contrib: the view's contributions ``[H, W, K]``; viewmat ``[4, 4]``
    world-to-camera (OpenCV); K ``[3, 3]``; means ``[N, 3]`` Gaussian centres (``lift="gaussian"``).
    """
    M = len(masks)
    H, W = masks.shape
    points, ok = _pixel_points(contrib, viewmat, K, means, params.lift)
    ok &= contrib.alpha.reshape(-1).numpy() >= params.min_alpha
    fr, fc = np.nonzero(masks.masks.reshape(M, H * W) & ok[None])  # liftable pixels of each mask
    rows, cols = fr, fc
    if params.erosion_radius > 0 and M:
        eroded = binary_erosion(masks.masks, structure=_disk(params.erosion_radius)[None], border_value=1)
        er, ec = np.nonzero(eroded.reshape(M, H * W) & ok[None])
        enough = np.bincount(er, minlength=M) >= params.min_points
        cr = np.concatenate([er[enough[er]], fr[~enough[fr]]])  # the core: eroded, or whole if too small
        cc = np.concatenate([ec[enough[er]], fc[~enough[fr]]])
        if params.boundary == "erode":
            rows, cols = cr, cc
        else:  # "core": keep the mask's pixels whose camera depth lies in the core's depth range
            Vm = viewmat.double().numpy()
            z = points @ Vm[2, :3] + Vm[2, 3]  # [H*W] camera depth of the lifted points
            lo, hi = _row_range(cr, z[cc], M)
            pad = params.depth_margin * hi
            inside = (z[fc] >= (lo - pad)[fr]) & (z[fc] <= (hi + pad)[fr])
            rows, cols = fr[inside], fc[inside]
    n = np.bincount(rows, minlength=M).astype(np.int64)
    keep = n >= params.min_points
    sel = keep[rows]
    rows, cols = rows[sel], cols[sel]
    n = np.where(keep, n, 0)
    E = sp.csr_matrix((np.ones(rows.size), (rows, cols)), shape=(M, H * W))
    centre = points[ok].mean(0) if ok.any() else np.zeros(3)
    P = points - centre  # centred in the view for a stable E[x^2] - E[x]^2
    nn = np.maximum(n, 1)[:, None]
    mean = (E @ P) / nn
    var = np.clip((E @ (P * P)) / nn - mean * mean, 0.0, None)
    m = masks.masks
    cut = m[:, 0].any(1) | m[:, -1].any(1) | m[:, :, 0].any(1) | m[:, :, -1].any(1) if M else np.zeros(0, bool)
    return MaskLift(E.astype(bool), n, np.where(keep, 2.0 * np.sqrt(var.sum(1)), np.nan),
                    np.where(keep[:, None], mean + centre, np.nan), cut)


# -- 2. co-visible neighbours ----------------------------------------------------------------------


def _contributions(contrib: Contributions) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(pixel, Gaussian, weight) of every top-K contribution of weight > 0 (weights as stored)."""
    H, W = contrib.shape
    ids = contrib.ids.reshape(H * W, -1).numpy()
    w = contrib.weights.reshape(H * W, -1).numpy()
    rr, kk = np.nonzero((ids >= 0) & (w > 0))
    return rr, ids[rr, kk], w[rr, kk]


def mask_incidence(pixels: sp.csr_matrix, contrib: Contributions, n_gaussians: int,
                   min_weight: float, share: float = 0.0) -> tuple[sp.csr_matrix, sp.csr_matrix]:
    """Sparse mask x Gaussian incidence of one view (module doc, step 2).

    pixels: ``[M, H*W]`` bool (from `lift_masks`). Returns ``hits [M, N]`` float64 (pixels of the
    mask whose heaviest Gaussian is g) and ``support [M, N]`` bool: g has weight >= `min_weight` at
    one of the mask's pixels, among the top-K contributors, and the mask's pixels hold at least
    `share` of g's summed weight over the view's pixels.
    """
    HW = pixels.shape[1]
    top = contrib.ids.reshape(HW, -1)[:, 0].numpy()
    r = np.flatnonzero(top >= 0)
    heaviest = sp.csr_matrix((np.ones(r.size), (r, top[r])), shape=(HW, n_gaussians))
    rr, g, w = _contributions(contrib)
    seen = w >= min_weight
    E = pixels.astype(np.float64)
    hits = (E @ heaviest).tocsr()
    support = (E @ sp.csr_matrix((np.ones(seen.sum()), (rr[seen], g[seen])), shape=(HW, n_gaussians))).tocsr()
    if share > 0:
        weights = sp.csr_matrix((w.astype(np.float64), (rr, g)), shape=(HW, n_gaussians))
        total = np.bincount(g, weights=w, minlength=n_gaussians)  # [N] g's weight over the whole view
        held = (E @ weights).tocsr()
        held.data /= total[held.indices]
        support = support.multiply(held >= share).tocsr()
    return hits, support.astype(bool)


def view_support(contrib: Contributions, n_gaussians: int, min_weight: float) -> sp.csr_matrix:
    """``[1, N]`` bool: the Gaussians the view sees, weight >= `min_weight` at one of its pixels (the
    view-wide `mask_incidence` support)."""
    _, g, w = _contributions(contrib)
    g = np.unique(g[w >= min_weight])
    return sp.csr_matrix((np.ones(g.size, bool), (np.zeros(g.size, np.int64), g)), shape=(1, n_gaussians))


def covisibility(hits: sp.csr_matrix, support: sp.csr_matrix, threshold: float,
                 framed: tuple[sp.csr_matrix, np.ndarray, np.ndarray] | None = None, keep: float = 0.0,
                 block_rows: int = 2048, max_pairs: int | None = None) -> tuple[sp.csr_matrix, sp.csr_matrix]:
    """Containments and co-visible neighbours of pooled masks, by a sparse product (module doc, step 2).

    hits ``[T, N]``, support ``[T, N]`` (pooled over views). Returns ``contain [T, T]`` float64,
    ``contain[i, j] = c(i -> j)`` = share of m_i's hits on Gaussians m_j supports (diagonal 0), and
    ``neighbours [T, T]`` bool: ``max(c(i -> j), c(j -> i)) >= threshold``.

    framed = ``(seen [V, N] bool, view [T] int64, target [T] bool)``: for a target m_j, c(i -> j)
    counts only m_i's hits on Gaussians that m_j's view sees (``seen[view[j]]``).

    keep: containments under it are left out of ``contain`` (0: every non-zero one). The product is
    formed ``block_rows`` rows at a time and each block is pruned before the next, so the memory is
    that of the kept containments, not of every overlapping pair, which grows with the square of the
    masks per region. Pruning is exact for every use whose threshold is ``>= keep``
    (`assign_levels` keeps the smallest of the neighbour, mutual and container thresholds).

    max_pairs: a `MaskError` as soon as more containments than this are kept (`assign_levels`
    sets it from the free memory), instead of the stage running the machine out of memory later.
    """
    if not threshold >= keep >= 0:
        raise ConfigError(f"covisibility needs threshold >= keep >= 0, got threshold={threshold}, keep={keep}")
    T = hits.shape[0]
    rows = np.asarray(hits.sum(1)).reshape(-1)
    inv = np.divide(1.0, rows, out=np.zeros_like(rows), where=rows > 0)
    scaled = (sp.diags(inv) @ hits).tocsr()
    support_t = support.astype(np.float64).T.tocsr()  # [N, T]
    if framed is not None:
        seen, view, target = framed
        in_view = np.asarray((hits @ seen.astype(np.float64).T).todense())  # [T, V] m_i's hits that view v sees
    blocks, kept = [sp.csr_matrix((0, T))], 0
    for start in range(0, T, block_rows):
        block = (scaled[start:start + block_rows] @ support_t).tocoo()  # c(i -> j) of rows start..
        r, c, x = block.row.astype(np.int64) + start, block.col.astype(np.int64), block.data  # r: pooled row
        if framed is not None:
            sel = target[c]
            denom = in_view[r[sel], view[c[sel]]]
            x[sel] = np.minimum(x[sel] * rows[r[sel]] / np.maximum(denom, 1e-12), 1.0)
        ok = (r != c) & ((x >= keep) if keep > 0 else (x != 0))
        blocks.append(sp.csr_matrix((x[ok], (block.row[ok], c[ok])), shape=block.shape))
        kept += int(ok.sum())
        if max_pairs is not None and kept > max_pairs:
            done = min(start + block_rows, T)
            raise MaskError(
                f"too many overlapping masks for the free memory: {kept:,} overlapping pairs among the first "
                f"{done:,} of {T:,} masks, and the level stage needs about {BYTES_PER_PAIR} bytes per pair "
                f"(limit {max_pairs:,} pairs); give fewer masks per view (SAM: a smaller points_per_side, a higher "
                f"pred_iou_thresh or stability_score_thresh) or fewer views, or free memory")
    contain = sp.vstack(blocks, format="csr")
    overlap = contain.maximum(contain.T).tocsr()
    nb = overlap >= threshold if threshold > 0 else overlap > 0
    return contain, sp.csr_matrix(nb, dtype=bool)


def mutual_groups(contain: sp.csr_matrix, threshold: float) -> sp.csr_matrix:
    """``[T, T]`` bool: both ``c(i -> j)`` and ``c(j -> i) >= threshold`` (no diagonal)."""
    big = contain >= threshold if threshold > 0 else contain > 0
    return sp.csr_matrix(big.multiply(big.T), dtype=bool)


def consensus_scales(log_scales: np.ndarray, mutual: sp.csr_matrix, voters: np.ndarray) -> np.ndarray:
    """``[T]`` median ln s over each mask's mutual group, voters only (module doc, deviations).

    The group is the mask's voting mutual partners plus the mask itself when it votes; a mask with
    no voting member keeps its own scale. Dropped masks (nan) stay nan.
    """
    out = log_scales.copy()
    for t in np.flatnonzero(np.isfinite(log_scales)):
        g = mutual.indices[mutual.indptr[t]:mutual.indptr[t + 1]]
        g = g[voters[g]]
        if voters[t]:
            g = np.append(g, t)
        if g.size:
            out[t] = np.median(log_scales[g])
    return out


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
                bin_edges: np.ndarray | None = None, voters: np.ndarray | None = None) -> tuple[np.ndarray, list[np.ndarray]]:
    """Peaks of every mask's region histogram and its level (module doc, step 3).

    log_scales: ``[T]`` ln s (nan = dropped); neighbours ``[T, T]`` bool; voters ``[T]`` bool masks
    that count in the *other* masks' histograms (default all). Returns ``levels [T]`` int64 (0 for
    dropped masks) and, per mask, the peak scales in ln, coarse to fine.
    """
    T = log_scales.shape[0]
    if bin_edges is None:
        bin_edges = _bin_edges(log_scales, params.bin_width, params.smoothing)
    voters = np.ones(T, bool) if voters is None else voters
    nb = bin_edges.size - 1
    idx = np.flatnonzero(np.isfinite(log_scales))
    b = np.clip(((log_scales[idx] - bin_edges[0]) / params.bin_width).astype(np.int64), 0, nb - 1)
    onehot = sp.csr_matrix((np.ones(idx.size), (idx, b)), shape=(T, nb))
    region = (neighbours.astype(np.float64) @ sp.diags(voters.astype(np.float64)) + sp.identity(T, format="csr")).tocsr()
    counts = _smooth((region[idx] @ onehot).toarray(), params.smoothing)  # [T_alive, B]: N(m_i) U {m_i}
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


def consensus_levels(levels: np.ndarray, mutual: sp.csr_matrix, strength: np.ndarray, rounds: int = 1) -> np.ndarray:
    """``[T]`` the most common level over each mask's mutual group and itself; on a tie, the level of
    the tied member of largest ``strength [T]`` (then lowest index), so that the members of a group
    agree (a mask keeping its own level would leave every two-view tie split). The vote is repeated
    on its own output until no level changes (or the levels return to those of two rounds before: a
    few masks can flip back and forth), at most `rounds` times."""
    out, before = levels, None
    for _ in range(rounds):
        new = _vote(out, mutual, strength)
        if np.array_equal(new, out) or (before is not None and np.array_equal(new, before)):
            break
        before, out = out, new
    return out


def _vote(levels: np.ndarray, mutual: sp.csr_matrix, strength: np.ndarray) -> np.ndarray:
    """One round of `consensus_levels`, vectorised over the (mask, member) pairs of every group."""
    T = levels.size
    alive = levels > 0
    group = (mutual + sp.identity(T, format="csr", dtype=bool)).tocoo()
    keep = alive[group.row] & alive[group.col]
    row, col = group.row[keep], group.col[keep]
    counts = np.zeros((T, int(levels.max(initial=0)) + 1), np.int64)
    np.add.at(counts, (row, levels[col]), 1)
    tied = counts[row, levels[col]] == counts.max(1)[row]
    row, col = row[tied], col[tied]
    first = np.lexsort((col, -strength[col], row))  # per mask: the strongest tied member, then lowest index
    row, col = row[first], col[first]
    head = np.ones(row.size, bool)
    head[1:] = row[1:] != row[:-1]
    out = levels.copy()
    out[row[head]] = levels[col[head]]
    return out


# -- 4. containment nesting ------------------------------------------------------------------------


def containers(contain: sp.csr_matrix, mutual: sp.csr_matrix, log_scales: np.ndarray, granularity: np.ndarray,
               cut: np.ndarray, params: LevelParams) -> tuple[np.ndarray, np.ndarray]:
    """The (mask, container) pairs ``(i [P], j [P])`` of the containment nesting (module doc).

    contain ``[T, T]`` c(i -> j) (`covisibility`); mutual ``[T, T]`` the mutual groups
    (`mutual_groups`); log_scales ``[T]`` the ln s of the histograms (nan = dropped); granularity
    ``[T]`` SAM's tags (0 = coarsest, -1 = none); cut ``[T]`` bool. m_j contains m_i when ``c(i -> j)
    >= nest_containment``, the two are not mutual (not the same region seen twice), m_j is not cut
    by the border (its region may go on outside the frame), and m_j is larger: ``ln s_j > ln s_i +
    nest_margin`` with a coarser SAM tag than m_i's, or ``ln s_j > ln s_i + nest_margin_untagged``
    whatever the tags.
    """
    inside = sp.csr_matrix(contain >= params.nest_containment, dtype=np.int8)
    pairs = (inside - inside.multiply(mutual)).tocoo()
    i, j = pairs.row[pairs.data > 0], pairs.col[pairs.data > 0]
    gap = log_scales[j] - log_scales[i]  # nan (never above a margin) where either mask was dropped
    coarser = (granularity[j] >= 0) & (granularity[i] >= 0) & (granularity[j] < granularity[i])
    larger = ((gap > params.nest_margin) & coarser) | (gap > params.nest_margin_untagged)
    ok = ~cut[j] & larger
    return i[ok].astype(np.int64), j[ok].astype(np.int64)


def nest_levels(levels: np.ndarray, pairs: tuple[np.ndarray, np.ndarray], max_levels: int = MAX_LEVELS) -> np.ndarray:
    """``[T]`` levels with every mask at least one level below each of its containers: ``l_i <-
    max(l_i, l_j + 1)`` over the pairs ``(i, j)`` of `containers`, repeated to a fixed point (levels
    only grow and are capped at `max_levels`, so it ends). Dropped masks (0) stay dropped and
    contain nothing."""
    i, j = pairs
    out = levels.copy()
    for _ in range(max_levels + 1):
        bound = np.zeros_like(out)
        live = (out[j] > 0) & (out[i] > 0)
        np.maximum.at(bound, i[live], out[j[live]] + 1)
        new = np.where(out > 0, np.minimum(np.maximum(out, bound), max_levels), 0)
        if np.array_equal(new, out):
            break
        out = new
    return out


def view_holders(masks: list[MaskSet], containment: float) -> tuple[np.ndarray, np.ndarray]:
    """The (mask, holder) pairs ``(i [P], j [P])``, pool indices, of the stacking within a view
    (module doc): m_j holds m_i when both are masks of one view, at least `containment` of m_i's
    pixels are m_j's, m_j has more pixels, and less than `containment` of m_j's pixels are m_i's.
    The last condition leaves out near-copies (SAM gives one region twice, a few pixels apart):
    each is nearly all of the other, so neither is a level below the other."""
    rows, cols, start = [], [], 0
    for ms in masks:
        M = len(ms)
        if M < 2:  # nothing to hold or be held
            start += M
            continue
        pix = sp.csr_matrix(ms.masks.reshape(M, -1), dtype=np.int32)  # [M, H*W]
        area = np.asarray(pix.sum(axis=1)).ravel()
        shared = (pix @ pix.T).tocoo()  # pixels in both, for the pairs that share one
        ok = ((shared.data >= containment * area[shared.row]) & (area[shared.col] > area[shared.row])
              & (shared.data < containment * area[shared.col]))
        rows.append(shared.row[ok] + start)
        cols.append(shared.col[ok] + start)
        start += M
    if not rows:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    return np.concatenate(rows).astype(np.int64), np.concatenate(cols).astype(np.int64)


def apart_from_containers(mutual: sp.csr_matrix, pairs: tuple[np.ndarray, np.ndarray],
                          block_rows: int = 2048) -> sp.csr_matrix:
    """``[T, T]`` bool: the mutual groups less every pair that links a mask to one of its containers
    or to a member of a container's mutual group (both ways), so the consensus vote can neither pull
    a nested part back to its whole's level nor the whole down to the part's.

    The links are boolean products (a count of paths would wrap in a small integer type once a mask
    has over 127 containers) formed ``block_rows`` rows at a time and kept only where the pair is
    mutual, so the memory is that of the mutual groups.
    """
    i, j = pairs
    T = mutual.shape[0]
    mutual = sp.csr_matrix(mutual, dtype=bool)
    held = sp.csr_matrix((np.ones(i.size, bool), (i, j)), shape=(T, T))
    reach = sp.csr_matrix(mutual + sp.identity(T, dtype=bool, format="csr"), dtype=bool)  # m_j and its group
    cut = [sp.csr_matrix((0, T), dtype=bool)]
    for start in range(0, T, block_rows):
        cut.append(sp.csr_matrix((held[start:start + block_rows] @ reach).multiply(mutual[start:start + block_rows]),
                                 dtype=bool))
    cut = sp.vstack(cut, format="csr")
    keep = mutual.astype(np.int8) - sp.csr_matrix(cut.maximum(cut.T), dtype=np.int8)  # mutual is symmetric
    return sp.csr_matrix(keep > 0)


# -- the stage ---------------------------------------------------------------------------------------


def _free_memory() -> int | None:
    """Bytes of memory available to new allocations (Linux ``MemAvailable``); None where unknown."""
    try:
        line = next(x for x in Path("/proc/meminfo").read_text().splitlines() if x.startswith("MemAvailable:"))
        return int(line.split()[1]) * 1024
    except (OSError, StopIteration, ValueError, IndexError):
        return None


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
        top_id = int(contributions[v].ids.numpy().max()) if contributions[v].ids.numel() else -1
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
    counts = np.array([len(m) for m in masks], np.int64)
    offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    T = int(offsets[-1])
    pool_view = np.repeat(np.arange(V), counts).astype(np.int64)
    lifts, hits, support, seen = [], [], [], []
    with _progress(quiet) as progress:
        task = progress.add_task("levels: lifting masks", total=V)
        for v in range(V):
            lift = lift_masks(masks[v], contributions[v], cameras.viewmats[v], cameras.Ks[v], means, params)
            h, s = mask_incidence(lift.pixels, contributions[v], N, params.support_min_weight, params.support_share)
            lifts.append(lift)
            hits.append(h)
            support.append(s)
            if params.framed_overlap != "none":
                seen.append(view_support(contributions[v], N, params.support_min_weight))
            progress.advance(task)
        progress.add_task("levels: neighbours and local peaks", total=None)
        H = sp.vstack(hits, format="csr") if T else sp.csr_matrix((0, N))
        S = sp.vstack(support, format="csr") if T else sp.csr_matrix((0, N), dtype=bool)
        cut = np.concatenate([lf.cut for lf in lifts]) if T else np.zeros(0, bool)
        framed = None
        if params.framed_overlap != "none" and T:
            target = cut if params.framed_overlap == "cut" else np.ones(T, bool)
            framed = (sp.vstack(seen, format="csr"), pool_view, target)
        used_thresholds = [params.overlap_threshold, params.mutual_threshold]
        if params.nest_containers:
            used_thresholds.append(params.nest_containment)
        free = _free_memory()
        contain, nbrs = covisibility(H, S, params.overlap_threshold, framed, keep=min(used_thresholds),
                                     max_pairs=None if free is None else free // BYTES_PER_PAIR)
        mutual = mutual_groups(contain, params.mutual_threshold)
        scales = np.concatenate([lf.scales for lf in lifts]) if T else np.zeros(0)
        # ln s; a zero scale (all lifted points identical) joins the smallest finite one
        with np.errstate(divide="ignore"):
            own = np.log(scales)
        finite = own[np.isfinite(own)]
        own = np.where(np.isfinite(scales) & ~np.isfinite(own), finite.min() if finite.size else 0.0, own)
        voters = np.isfinite(own) & (params.cut_masks_vote | ~cut)
        used = consensus_scales(own, mutual, voters) if params.consensus_scale else own
        edges = _bin_edges(used, params.bin_width, params.smoothing)
        argmin, peaks = local_peaks(used, nbrs, params, edges, voters)
        n_points = np.concatenate([lf.n_points for lf in lifts]) if T else np.zeros(0, np.int64)
        graded, electorate = argmin, mutual
        if params.nest_containers and T:
            granularity = np.concatenate([m.granularity for m in masks]).astype(np.int64)
            pairs = containers(contain, mutual, used, granularity, cut, params)
            graded, electorate = nest_levels(argmin, pairs, params.max_levels), apart_from_containers(mutual, pairs)
        voted = consensus_levels(graded, electorate, n_points, params.consensus_rounds) if params.consensus_level else graded
        again = params.nest_containers and params.nest_after_vote and T
        nested = nest_levels(voted, pairs, params.max_levels) if again else voted
        stacked = params.view_stacking and T
        pooled = nest_levels(nested, view_holders(masks, params.stack_containment), params.max_levels) if stacked else nested
    diag = LevelDiagnostics(
        view=pool_view,
        index=np.concatenate([np.arange(c) for c in counts]).astype(np.int64) if T else np.zeros(0, np.int64),
        offsets=offsets, n_points=n_points,
        cut=cut, n_neighbours=np.diff(nbrs.indptr).astype(np.int64), n_mutual=np.diff(mutual.indptr).astype(np.int64),
        peaks=[np.exp(p) for p in peaks], argmin_levels=argmin, nested=(graded > argmin) | (pooled > voted), neighbours=nbrs, log_scales=used, voters=voters,
        bin_edges=edges, mutual=mutual, params=params,
    )
    return LevelAssignment(
        levels=[pooled[offsets[v]:offsets[v + 1]] for v in range(V)],
        scales=[lf.scales for lf in lifts],
        n_levels=int(pooled.max()) if T else 0,
        diagnostics=diag,
    )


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
    top = max(smooth.max(), raw.max(), 1.0)
    for lvl, p in enumerate(d.peaks[t], start=1):
        ax.axvline(p, color="#c0392b", ls="--", lw=1)
        ax.text(p, top * 1.05, f"p{lvl}", color="#c0392b", ha="center", va="bottom", fontsize=8)
    s = np.exp(d.log_scales[t])
    what = "consensus s" if d.params.consensus_scale else "s_i"
    ax.axvline(s, color="#27ae60", lw=2, label=f"{what} = {s:.3g} -> level {assignment.levels[view][mask]}")
    used = np.flatnonzero(smooth > 1e-3 * top)
    ax.set_xlim(x[max(used[0] - 2, 0)], x[min(used[-1] + 2, x.size - 1)])
    ax.set_ylim(0, top * 1.18)
    ax.set_xscale("log")
    ax.set_xlabel("3D scale s (scene units, log axis)")
    ax.set_ylabel("masks in N(m_i) U {m_i}")
    ax.set_title(f"view {view}, mask {mask}: {int(d.n_neighbours[t])} co-visible neighbours, "
                 f"{len(d.peaks[t])} peaks", fontsize=10)
    ax.legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path)
    plt.close(fig)
    return path
