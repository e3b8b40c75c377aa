"""Level-wise dense indicator and pixel-pair supervision of one view (Sec 3.1, Supp A.1, Supp A.2).

Levels follow `lego.levels` (1-based, 1 = coarsest). For a pixel i, ``M(i)`` is the set of the
view's masks covering it (masks of level 0, i.e. dropped, are ignored). For a target level k
(Supp A.1):

- recursive inclusion: ``M_inc^k(i) = {m in M(i) | l(m) > k}``;
- structural inheritance: ``l*(i, k) = max{l(m) | m in M(i), l(m) <= k}`` and
  ``M_inh^k(i) = {m in M(i) | l(m) = l*(i, k)}`` (empty when no mask of level <= k covers i);
- ``M_k(i) = M_inh^k(i) U M_inc^k(i)`` and ``I_k(i, j) = [M_k(i) ∩ M_k(j) != ∅]``.

``M_k(i)`` depends on i only through ``M(i)``, so `ViewSupervision.build` finds the distinct
covering sets ("patterns") of the view once and computes every pattern's active sets for all L
levels as bitsets (``words`` int64 per level, bit ``b`` of word ``w`` = kept mask ``64 w + b``).
A batch then only compares the patterns of its sampled pixels and gathers.

Since ``M_{k+1}(i) ⊆ M_k(i)`` for every pixel, monotonicity and recursive inclusion hold exactly;
for ``k`` above the finest level present, ``M_k(i) = M_L(i)`` (nothing finer, same inheritance), so
any level ``1..MAX_LEVELS`` may be asked for.

One deviation (``inherit``, set by ``FeatureConfig.inherit``; ``"all"`` is the set above, Supp
A.1's literal reading): **a pixel that inherits does not keep every mask of level l***. The level
stage can grade a part at its whole's level, so a view can hold nested masks of one level; with all
of them inherited, the parts never separate. At ``k = l*(i, k)`` every mask of that level stays
active, as in the paper; below it:

- ``"finest"`` (default): the pixel keeps only the smallest of them (all of them on
  a tie).
- ``"stepwise"``: at ``k = l* + t`` the pixel drops the t largest of its level-l* masks (it keeps
  at least the smallest; equal areas in mask order), so nested masks of one level act as a
  hierarchy of their own, one step per level.

Both keep the axioms above. With the level stage's stacking within a view (`lego.levels`,
``view_stacking``) most nested masks of one level are already graded a level apart, and
``"finest"`` keeps the one mask that is left.

An option, off by default (``min_inherit_pixels``, set by ``FeatureConfig.min_inherit_pixels``; 0 is
the paper's rule): **no contrastive positive through a small inherited mask**. A pair positive at a
level k below its inherited level ``l*`` (``l* < k``, no mask finer than k covering the pixel) gets
weight 0 in L_contrast at k when the governing inherited mask (the smallest of level ``l*`` covering
it) has fewer than ``min_inherit_pixels`` pixels; its own level, every negative pair and L_pos are
untouched. Why: a view too coarse to resolve a region's parts (petals of 2-20 px) gives no finer
mask, and inheritance then makes the parts positives; but the same inherited positives hold large
parts together in far views, so it stays off.

Choices where the paper is silent:

- **Valid pixels** (the paper's V) are the pixels covered by at least one kept mask. Pixel sampling
  (both the uniform and the scale-weighted part) draws only valid pixels; a pixel covered by no mask
  has empty active sets, so it would be a negative of *every* pixel, itself included — no
  supervision is better than that contradictory one (SAGA also ignores unmasked pixels). If a
  caller passes such pixels to `batch` anyway, their pairs get weight 0.
- **Area rule** ``A_k^i``: the area of "the active mask governing pixel i at level k" is the area
  of the masks at the level nearest k: the inherited level ``l*(i, k)`` when it exists, otherwise
  the coarsest finer level present at i; when several masks of that level cover i, the smallest
  (the most specific). Areas are fractions of the view's pixels, so ``tau_max`` does not depend on
  resolution.
- ``tau_max`` (``FeatureConfig.tau_max``) = 1e5 caps ``1 / (A_i A_j)`` at the value of a pair of masks that each
  cover ~0.32 % of the view (~200 px of a 256x256 view), the smallest parts the simulated SAM emits.
- **Pair sets over the sampled levels** (default, ``q_levels="sampled"``): Q_in / Q_pos / Q_neg
  (Supp A.2) quantify over the S levels of the batch, the ones the loss is computed on, so that
  |Q_pos| and |Q_neg| are balanced for *these* levels; ``q_levels="all"`` quantifies over all
  ``n_levels``, the literal reading.
- **Empty Q_in**: when no pair is inconsistent (e.g. every sampled level lies below the finest mask
  of the view), the batch takes ``P`` pairs (the number of sampled pixels) from each of Q_pos and
  Q_neg, so the view still contributes a balanced signal.
- Pair sampling from Q_pos / Q_neg is without replacement; all of a set is taken when it holds
  fewer pairs than asked.

`supervise` builds a scene's supervision as a `lego.config.FeatureConfig` asks; by default the masks
first lose the pixels their other views do not confirm (`lego.masks.consensus`, a deviation).

``docs/features.md`` explains these choices with their figures and the commands that measure them.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import torch
from torch import Tensor

from lego.config import MAX_LEVELS, FeatureConfig
from lego.errors import ConfigError, MaskError
from lego.masks.consensus import confirmed_masks
from lego.masks.maskset import MaskSet
from lego.kernels import expand_pairs

__all__ = ["PairBatch", "PairSets", "ViewSupervision", "supervise"]

_CHUNK = 2048  # patterns processed at once in `build` (bounds memory at [chunk, L, M] bools)


@dataclass
class PairBatch:
    """The pixel pairs of one view and iteration, with their supervision (Supp A.2).

    Pairs come in groups (from `ViewSupervision.batch`: the pairs of one pair of covering patterns)
    whose members share ``I_k`` and ``w_k``; the supervision is stored per group and gathered per
    pair on demand (`same`, `weight`). `of_pairs` builds a batch with one group per pair.

    The pairs are stored set by set, ``sets = (n_mixed, n_positive, n_negative)`` of them, each run
    sorted by i: first pairs of any supervision (from Q_in), then pairs with ``I_k = 1`` at every
    sampled level (from Q_pos), then pairs with ``I_k = 0`` at every sampled level (from Q_neg). The
    loss is the same for any split; knowing a run's sign spares it the cosines it does not need
    (`lego.feature_losses`).
    """

    pixels: Tensor  # [P] int64 flat pixel indices y * W + x
    levels: Tensor  # [S] int64 sampled levels (1-based)
    i: Tensor  # [B] int64 index into `pixels`; sorted by i within each run of `sets`
    j: Tensor  # [B] int64 index into `pixels` (i < j)
    group: Tensor  # [B] int64 group of each pair
    group_same: Tensor  # [S, G] bool, I_k(i, j) of the pairs of each group at each sampled level k
    group_weight: Tensor  # [S, G] float32 w_k^{ij} = min(1 / (A_i A_j), tau_max) of one pair of each
    # group, normalised so that the weights of the B pairs sum to 1 per level
    n_in: int = 0  # |Q_in| among all unique pairs
    n_pos: int = 0  # |Q_pos|
    n_neg: int = 0  # |Q_neg|
    sets: tuple[int, int, int] | None = None  # pairs of B per run: mixed, positive, negative (None: all mixed)

    @property
    def runs(self) -> tuple[int, int, int]:
        """``(n_mixed, n_positive, n_negative)``, the lengths of the runs of pairs (class doc)."""
        return self.sets if self.sets is not None else (int(self.i.shape[0]), 0, 0)

    @classmethod
    def of_pairs(cls, pixels: Tensor, levels: Tensor, i: Tensor, j: Tensor, same: Tensor, weight: Tensor,
                 **counts: int) -> "PairBatch":
        """A batch with the supervision given per pair: ``same [S, B]`` bool, ``weight [S, B]`` (the
        pairs are put in (i, j) order, one mixed run)."""
        i, j = torch.minimum(i, j).long(), torch.maximum(i, j).long()
        order = torch.argsort(i * max(int(pixels.shape[0]), 1) + j, stable=True)
        return cls(pixels, levels, i[order], j[order], torch.arange(i.shape[0]), same[:, order], weight[:, order],
                   **counts)

    @property
    def same(self) -> Tensor:
        """``[S, B]`` bool I_k(i, j) of each pair."""
        return self.group_same.index_select(1, self.group)

    @property
    def weight(self) -> Tensor:
        """``[S, B]`` float32 w_k^{ij} of each pair (summing to 1 per level)."""
        return self.group_weight.index_select(1, self.group)


@dataclass
class PairSets:
    """All ``P (P - 1) / 2`` unique pairs of sampled pixels and their partition (Supp A.2)."""

    i: Tensor  # [Q] int64 index into the pixels
    j: Tensor  # [Q] int64, i < j
    code: Tensor  # [Q] int64, bit k - 1 set iff I_k(i, j) = 1 (k = 1..n_levels)
    q_in: Tensor  # [Q] bool: I_k differs between two of the quantified levels
    q_pos: Tensor  # [Q] bool: I_k = 1 at every quantified level
    q_neg: Tensor  # [Q] bool: I_k = 0 at every quantified level


@lru_cache(maxsize=4)
def _unique_pairs(P: int) -> tuple[Tensor, Tensor]:
    ij = torch.triu_indices(P, P, offset=1)
    return ij[0].contiguous(), ij[1].contiguous()


def _pack(bits: np.ndarray, words: int) -> np.ndarray:
    """bool ``[..., M]`` -> int64 ``[..., words]`` (bit b of word w = column 64 w + b)."""
    lead = bits.shape[:-1]
    pad = np.zeros((*lead, words * 64), bool)
    pad[..., : bits.shape[-1]] = bits
    return np.packbits(pad, axis=-1, bitorder="little").view("<i8").reshape(*lead, words)


class ViewSupervision:
    """Everything needed to supervise one view: per-pixel bitsets of covering masks, mask levels and areas."""

    def __init__(self, *, height: int, width: int, n_levels: int, pixel_pattern: np.ndarray,
                 pattern_cover: np.ndarray, pattern_active: np.ndarray, pattern_area: np.ndarray,
                 pattern_unresolved: np.ndarray, mask_index: np.ndarray, mask_levels: np.ndarray,
                 mask_areas: np.ndarray, tau_max: float):
        self.height, self.width, self.n_levels = int(height), int(width), int(n_levels)
        self.tau_max = float(tau_max)
        self.mask_index = mask_index  # [M'] int64 index in the MaskSet of each kept mask (bit order)
        self.mask_levels = mask_levels  # [M'] int64 1..n_levels
        self.own_levels = torch.unique(torch.from_numpy(mask_levels))  # [C] int64 sorted: the levels with a mask
        self.mask_areas = mask_areas  # [M'] float64 area as a fraction of the view
        self.pixel_pattern = torch.from_numpy(pixel_pattern)  # [H*W] int64 pattern of each pixel
        self.pattern_cover = torch.from_numpy(pattern_cover)  # [U, words] int64 M(i) of each pattern
        self.pattern_active = torch.from_numpy(pattern_active)  # [U, L, words] int64 M_k(i)
        self.pattern_area = torch.from_numpy(pattern_area)  # [U, L] float64 A_k^i (inf: no mask)
        self.pattern_unresolved = pattern_unresolved  # [U, L] bool: inherits a mask under min_inherit_pixels
        inv_area = np.where(np.isfinite(pattern_area), 1.0 / pattern_area, 0.0).sum(1)  # [U]
        prob = inv_area[pixel_pattern]
        self.valid = torch.from_numpy(np.flatnonzero(prob > 0))  # [V] int64 valid pixels
        self._prob_valid = torch.from_numpy(prob[self.valid.numpy()])  # [V] float64 sum_k 1 / A_k^i

    @property
    def words(self) -> int:
        return int(self.pattern_cover.shape[1])

    @classmethod
    def build(cls, masks: MaskSet, levels: np.ndarray, n_levels: int, tau_max: float = FeatureConfig.tau_max,
              inherit: str = "finest", min_inherit_pixels: int = 0) -> "ViewSupervision":
        """Precompute the view's covering patterns and their active sets / areas at every level.

        masks: ``[M, H, W]``; levels: ``[M]`` int level of each mask, 1..n_levels (0 = ignore);
        n_levels: L of the assignment (1..MAX_LEVELS); inherit: which masks of level ``l*(i, k)`` a
        pixel keeps below ``l*``: ``"stepwise"`` (one nesting step fewer per level), ``"finest"`` (the
        smallest) or ``"all"`` (Supp A.1; module doc); min_inherit_pixels: an inherited mask smaller than
        this gives no contrastive positive below its level (`batch`; 0 = the paper's rule; module doc).
        """
        if not isinstance(n_levels, (int, np.integer)) or not 1 <= n_levels <= MAX_LEVELS:
            raise ConfigError(f"n_levels must be an integer in 1..{MAX_LEVELS}, got {n_levels!r}")
        if not tau_max > 0:
            raise ConfigError(f"tau_max must be > 0, got {tau_max!r}")
        if inherit not in ("stepwise", "finest", "all"):
            raise ConfigError(f"inherit must be 'stepwise', 'finest' or 'all', got {inherit!r}")
        if not isinstance(min_inherit_pixels, (int, np.integer)) or min_inherit_pixels < 0:
            raise ConfigError(f"min_inherit_pixels must be an integer >= 0, got {min_inherit_pixels!r}")
        levels = np.asarray(levels)
        if levels.shape != (len(masks),) or not np.issubdtype(levels.dtype, np.integer):
            raise MaskError(f"levels must be an integer array [{len(masks)}], one per mask; got "
                            f"{levels.dtype} {levels.shape}")
        if levels.size and (levels.min() < 0 or levels.max() > n_levels):
            raise MaskError(f"mask levels must be in 0..{n_levels} (0 = dropped); found "
                            f"{int(levels.min())}..{int(levels.max())}")
        H, W = masks.shape
        keep = np.flatnonzero(levels > 0)
        lv = levels[keep].astype(np.int64)
        Mk = keep.size
        words = max(1, -(-Mk // 64))
        cover = masks.masks[keep].reshape(Mk, H * W)
        areas = cover.sum(1) / float(H * W)
        pix_words = _pack(cover.T, words)  # [H*W, words]
        patterns, pixel_pattern = np.unique(pix_words, axis=0, return_inverse=True)
        pixel_pattern = pixel_pattern.reshape(-1).astype(np.int64)
        U, L = patterns.shape[0], int(n_levels)
        member_all = np.unpackbits(patterns.view(np.uint8).reshape(U, -1), axis=1, bitorder="little")[:, :Mk].astype(bool)
        k = np.arange(1, L + 1)
        by_area = np.argsort(-areas, kind="stable")  # kept masks, largest first
        active = np.zeros((U, L, words), np.int64)
        area = np.full((U, L), np.inf)
        unresolved = np.zeros((U, L), bool)
        for a in range(0, U, _CHUNK):
            member = member_all[a:a + _CHUNK]  # [u, M']
            has = np.stack([(member & (lv == l)).any(1) for l in k], 1)  # [u, L] a mask of level l covers
            lstar = np.maximum.accumulate(np.where(has, k, 0), axis=1)  # [u, L] l*(i, k), 0 = none
            nxt = np.where(has, k, L + 1)
            finer = np.concatenate([np.minimum.accumulate(nxt[:, ::-1], axis=1)[:, ::-1][:, 1:],
                                    np.full((member.shape[0], 1), L + 1)], 1)  # [u, L] min{l > k present}
            lvm = lv[None, None, :]  # [1, 1, M']
            inh = member[:, None, :] & (lvm == lstar[:, :, None])  # [u, L, M'] the masks of level l*
            if inherit == "finest" and Mk:  # below l*, only the smallest of them (module doc)
                smallest = np.where(inh, areas[None, None, :], np.inf).min(-1, keepdims=True)
                below = (lstar < k[None, :])[:, :, None]
                inh &= ~below | (areas[None, None, :] == smallest)
            if inherit == "stepwise" and Mk:  # l* + t drops the t largest of them, keeps one (module doc)
                rank = np.zeros(member.shape, np.int64)  # [u, M'] covering masks of its level larger than it
                for l in np.unique(lv):
                    cols = by_area[lv[by_area] == l]
                    sub = member[:, cols].astype(np.int64)
                    rank[:, cols] = np.cumsum(sub, axis=1) - sub
                drop = np.minimum(k[None, :] - lstar, inh.sum(-1) - 1)  # [u, L]
                inh &= rank[:, None, :] >= drop[:, :, None]
            act = inh | (member[:, None, :] & (lvm > k[None, :, None]))  # [u, L, M']
            active[a:a + _CHUNK] = _pack(act, words)
            gov = np.where(lstar > 0, lstar, finer)  # [u, L] governing level (L + 1: none)
            sel = member[:, None, :] & (lvm == gov[:, :, None])
            area[a:a + _CHUNK] = gov_area = np.where(sel, areas[None, None, :], np.inf).min(-1) if Mk else np.inf
            unresolved[a:a + _CHUNK] = ((lstar > 0) & (lstar < k[None, :]) & (finer > L)
                                        & (gov_area * (H * W) < min_inherit_pixels))
        return cls(height=H, width=W, n_levels=L, pixel_pattern=pixel_pattern, pattern_cover=patterns,
                   pattern_active=active, pattern_area=area, pattern_unresolved=unresolved,
                   mask_index=keep.astype(np.int64),
                   mask_levels=lv, mask_areas=areas, tau_max=tau_max)

    # -- checks --------------------------------------------------------------------------------------
    def _check_pixels(self, pixels: Tensor) -> Tensor:
        if not isinstance(pixels, Tensor) or pixels.ndim != 1 or pixels.dtype not in (torch.int64, torch.int32):
            raise ConfigError(f"pixels must be a [P] int64 tensor of flat indices y * W + x, got "
                              f"{getattr(pixels, 'dtype', type(pixels))} {tuple(getattr(pixels, 'shape', ()))}")
        n = self.height * self.width
        if pixels.numel() and (int(pixels.min()) < 0 or int(pixels.max()) >= n):
            raise ConfigError(f"pixel indices must be in 0..{n - 1} for a {self.height}x{self.width} view")
        return pixels.long()

    def _level_index(self, levels: Tensor) -> Tensor:
        levels = torch.as_tensor(levels)
        if levels.ndim != 1 or levels.numel() == 0 or levels.is_floating_point():
            raise ConfigError(f"levels must be a non-empty [S] integer tensor, got {levels.dtype} {tuple(levels.shape)}")
        if int(levels.min()) < 1 or int(levels.max()) > MAX_LEVELS:
            raise ConfigError(f"levels must be in 1..{MAX_LEVELS} (1 = coarsest), got {levels.tolist()}")
        return levels.long().clamp_max(self.n_levels) - 1  # levels above n_levels equal level n_levels

    # -- per-pixel queries ---------------------------------------------------------------------------
    def active_sets(self, pixels: Tensor) -> Tensor:
        """``[P, L, words]`` int64 bitsets: M_k(i) for every pixel and level k = 1..n_levels."""
        return self.pattern_active[self.pixel_pattern[self._check_pixels(pixels)]]

    def areas(self, pixels: Tensor) -> Tensor:
        """``[P, L]`` float64 A_k^i, fraction of the view (inf for a pixel no mask covers)."""
        return self.pattern_area[self.pixel_pattern[self._check_pixels(pixels)]]

    def indicator(self, pixels: Tensor) -> Tensor:
        """``[L, P, P]`` bool I_k(i, j), dense (for tests and small P)."""
        act = self.active_sets(pixels)
        return ((act[:, None] & act[None, :]) != 0).any(-1).permute(2, 0, 1)

    def sample_pixels(self, n: int, generator: torch.Generator, uniform_fraction: float = 0.25) -> Tensor:
        """``[P]`` int64 distinct valid pixels: ``round(n * uniform_fraction)`` uniform, the rest with
        ``p(i) ∝ sum_k 1 / A_k^i`` (Supp A.2; the default mix is `FeatureConfig`'s, measured in
        `lego.features`). All valid pixels when there are at most n."""
        if not isinstance(n, (int, np.integer)) or n < 0:
            raise ConfigError(f"number of pixels must be an integer >= 0, got {n!r}")
        if not 0.0 <= uniform_fraction <= 1.0:
            raise ConfigError(f"uniform_fraction must be in [0, 1], got {uniform_fraction!r}")
        nv = self.valid.numel()
        if n >= nv:
            return self.valid.clone()
        n_u = int(round(n * uniform_fraction))
        order = torch.randperm(nv, generator=generator)
        uniform = order[:n_u]
        if n == n_u:
            return self.valid[uniform]
        p = self._prob_valid.clone()
        p[uniform] = 0.0
        weighted = torch.multinomial(p, n - n_u, replacement=False, generator=generator)
        return self.valid[torch.cat([uniform, weighted])]

    # -- pairs ---------------------------------------------------------------------------------------
    def _pattern_table(self, pixels: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Distinct patterns of `pixels` and their pairwise codes.

        Returns ``ug [U]`` pattern ids, ``inv [P]`` index of each pixel's pattern in ``ug``, and
        ``table [U, U]`` int64 with bit k - 1 set iff ``M_k(a) ∩ M_k(b) != ∅`` (one batched matmul
        of the active-set memberships per level).
        """
        ug, inv = torch.unique(self.pixel_pattern[pixels], return_inverse=True)
        act = self.pattern_active[ug]  # [U, L, words]
        bits = (act.unsqueeze(-1) >> torch.arange(64)) & 1  # [U, L, words, 64]
        n_bits = 64 * act.shape[2]  # (stated, not -1: a batch of no pixels has U = 0)
        member = bits.reshape(act.shape[0], self.n_levels, n_bits).transpose(0, 1).float()  # [L, U, 64 words]
        inter = torch.bmm(member, member.transpose(1, 2)) > 0.5  # [L, U, U]
        shifts = torch.arange(self.n_levels, dtype=torch.int64)[:, None, None]
        return ug, inv, (inter.long() << shifts).sum(0)

    def _quantified(self, levels: Tensor | None, q_levels: str) -> int:
        if q_levels not in ("sampled", "all"):
            raise ConfigError(f"q_levels must be 'sampled' or 'all', got {q_levels!r}")
        if levels is None or q_levels == "all":
            return (1 << self.n_levels) - 1
        return int((torch.ones(1, dtype=torch.int64) << self._level_index(levels)).unique().sum())

    def pair_sets(self, pixels: Tensor, levels: Tensor | None = None, q_levels: str = "sampled") -> PairSets:
        """Partition *all* unique pairs of `pixels` into Q_in / Q_pos / Q_neg (Supp A.2).

        The reference enumeration (``P (P - 1) / 2`` pairs): `batch` draws the same sets without
        enumerating them. The quantifier runs over `levels` (``q_levels="sampled"``) or over all
        n_levels (``q_levels="all"``, also used when `levels` is None).
        """
        pixels = self._check_pixels(pixels)
        qmask = self._quantified(levels, q_levels)
        _, inv, table = self._pattern_table(pixels)
        pi, pj = _unique_pairs(int(pixels.numel()))
        code = table.reshape(-1)[inv[pi] * table.shape[0] + inv[pj]]
        m = code & qmask
        pos = m == qmask
        neg = m == 0
        return PairSets(pi, pj, code, ~(pos | neg), pos, neg)

    def batch(self, pixels: Tensor, levels: Tensor, generator: torch.Generator, q_levels: str = "sampled") -> PairBatch:
        """The batch B of Supp A.2 for sampled `pixels` ``[P]`` and sampled `levels` ``[S]`` (1-based):
        all of Q_in plus ``|Q_in| / 2`` pairs drawn without replacement from each of Q_pos and Q_neg
        (module doc for the empty-Q_in rule), with ``I_k`` and the normalised area weights of every
        sampled level.

        Pixels sharing a covering pattern are interchangeable: the sets are counted per pair of
        patterns (``U x U``), only the pairs that enter B are materialised, and ``I_k`` and the
        weights are kept per pattern pair (`PairBatch.group`; the per-level normalisation too: the
        sum over B of a level's raw weights is the pattern-pair weights times how often each pattern
        pair occurs in B). The per-pair work is one compiled pass (`lego.kernels.expand_pairs`);
        the random stream is the generator's alone.
        """
        pixels = self._check_pixels(pixels)
        kidx = self._level_index(levels)
        qmask = self._quantified(levels, q_levels)
        P = int(pixels.numel())
        ug, inv, table = self._pattern_table(pixels)
        U = int(ug.numel())
        inv_np = inv.numpy()
        order = np.argsort(inv_np, kind="stable")  # pixels grouped by pattern
        size = np.bincount(inv_np, minlength=U)  # [U]
        start = np.cumsum(size) - size
        ga, gb = np.triu_indices(U)  # pattern pairs a <= b, row-major
        count = np.where(ga == gb, size[ga] * (size[ga] - 1) // 2, size[ga] * size[gb])  # pixel pairs each
        code = table.numpy()[ga, gb]  # [G]
        m = code & qmask
        kind = np.where(m == qmask, 1, np.where(m == 0, 2, 0))  # 0 in, 1 pos, 2 neg
        n_set = [int(count[kind == c].sum()) for c in range(3)]
        take = n_set[0] // 2 if n_set[0] else P

        parts = []
        for c, k in ((0, None), (1, take), (2, take)):
            groups = np.flatnonzero((kind == c) & (count > 0))
            n = int(count[groups].sum())
            parts.append((groups, None if k is None or k >= n else _sample_distinct(n, k, generator)))
        i, j, gp, runs = expand_pairs(parts, count, ga, gb, start.astype(np.int64), size.astype(np.int64),
                                      order.astype(np.int64), P)  # each set's run sorted by i
        area = self.pattern_area.numpy()[ug.numpy()][:, kidx.numpy()]  # [U, S]
        same_gp = ((code[None, :] >> kidx.numpy()[:, None]) & 1).astype(bool)  # [S, G]
        w_gp = np.minimum(1.0 / (area[ga] * area[gb]), self.tau_max).T  # [S, G], 0 if uncovered
        if self.pattern_unresolved.any():  # min_inherit_pixels: no positive through a small inherited mask
            unres = self.pattern_unresolved[ug.numpy()][:, kidx.numpy()]  # [U, S]
            w_gp[same_gp & (unres[ga] | unres[gb]).T] = 0.0
        total = w_gp @ np.bincount(gp, minlength=ga.size).astype(np.float64)  # [S] sum of the raw weights over B
        w_gp = np.where(total[:, None] > 0, w_gp / np.maximum(total, 1e-300)[:, None], 0.0).astype(np.float32)
        return PairBatch(pixels=pixels, levels=torch.as_tensor(levels).long(), i=torch.from_numpy(i),
                         j=torch.from_numpy(j), group=torch.from_numpy(gp),
                         group_same=torch.from_numpy(same_gp), group_weight=torch.from_numpy(w_gp),
                         n_in=n_set[0], n_pos=n_set[1], n_neg=n_set[2], sets=runs)


def supervise(masks: list[MaskSet], levels: list[np.ndarray], n_levels: int, config, contributions: list,
              mutual) -> list[ViewSupervision]:
    """Per view, the `ViewSupervision` that `config` (a `lego.config.FeatureConfig`) asks for: its
    inheritance and, with ``min_view_support > 0``, only the mask pixels that the masks' mutual
    partners confirm (`lego.masks.consensus.confirmed_masks`; mutual: the level stage's
    `LevelDiagnostics.mutual`). The levels stay those assigned on the masks as given."""
    if config.min_view_support > 0:
        masks = confirmed_masks(masks, contributions, mutual, config.min_view_support)
    return [ViewSupervision.build(m, lv, n_levels, tau_max=config.tau_max, inherit=config.inherit,
                                  min_inherit_pixels=config.min_inherit_pixels)
            for m, lv in zip(masks, levels)]


def _sample_distinct(n: int, k: int, generator: torch.Generator) -> np.ndarray:
    """k distinct int64 drawn uniformly from ``0..n-1`` (k < n), in O(k) expected time.

    numpy's sampler without replacement (Floyd / partial shuffle, no sort), seeded from `generator`
    so the result is a pure function of the generator's state.
    """
    seed = int(torch.randint(0, 2**62, (1,), generator=generator))
    return np.random.default_rng(seed).choice(n, k, replace=False).astype(np.int64)

