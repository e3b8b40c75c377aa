"""The loss terms of the identity feature field on one pair batch (Sec 3.2 Eqs. 3-5, Supp A.2 Eq. 11).

``L_contrast`` (area-weighted, zero-clamped negatives), ``L_pos``, ``L_3d`` and ``L_2d`` exactly as
`lego.features` writes them out (formulas, reductions and loss weights are documented there). The
pair terms are computed on the |B| pairs of the batch only, never on a dense ``P x P`` Gram:
`pair_index` turns each run of a `PairBatch` (pairs of any sign, all positive, all negative) into
CSR patterns once per iteration (nothing of it depends on the features, so it can be prepared
ahead), and `_pair_terms` evaluates the values and their gradients in closed form (an SDDMM for the
cosines where the sign of the pairs is not known, SpMMs for the gradients).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import torch
from torch import Tensor

from lego.config import FeatureConfig
from lego.errors import ConfigError
from lego.kernels import gather_columns, order_by_j, positive_counts

if TYPE_CHECKING:
    from lego.indicator import PairBatch

__all__ = ["PairIndex", "pair_index", "feature_losses", "batch_losses"]


def _check_batch(rendered: Tensor, batch: "PairBatch") -> None:
    P, S = rendered.shape[0], rendered.shape[1]
    B, G = batch.i.shape[0], batch.group_same.shape[-1]
    if batch.levels.shape != (S,):
        raise ConfigError(f"PairBatch.levels must be [{S}] for {S} rendered levels, got {list(batch.levels.shape)}")
    if batch.j.shape != (B,) or batch.group.shape != (B,) or batch.group_same.shape != (S, G) \
            or batch.group_weight.shape != (S, G):
        raise ConfigError(
            f"PairBatch shapes disagree: i {list(batch.i.shape)}, j {list(batch.j.shape)}, group "
            f"{list(batch.group.shape)}, group_same {list(batch.group_same.shape)}, group_weight "
            f"{list(batch.group_weight.shape)} (expected [B], [B], [B], [S, G], [S, G])"
        )
    if B and (int(batch.i.min()) < 0 or int(batch.j.min()) < 0 or int(batch.i.max()) >= P or int(batch.j.max()) >= P):
        raise ConfigError(f"PairBatch.i/j must index the {P} pixels of the batch")
    if B and (int(batch.group.min()) < 0 or int(batch.group.max()) >= G):
        raise ConfigError(f"PairBatch.group must index the {G} groups of the batch")
    runs = batch.runs
    if len(runs) != 3 or min(runs) < 0 or sum(runs) != B:
        raise ConfigError(f"PairBatch.sets must be three run lengths summing to the {B} pairs, got {batch.sets}")
    mixed, positive = runs[0], runs[0] + runs[1]
    if not bool(batch.group_same[:, batch.group[mixed:positive]].all()) \
            or bool(batch.group_same[:, batch.group[positive:]].any()):
        raise ConfigError("PairBatch.sets: the positive run must have I_k = 1 and the negative run I_k = 0 at "
                          "every sampled level")
    starts = torch.zeros(B, dtype=torch.bool)
    starts[[r for r in (mixed, positive) if 0 < r < B]] = True
    if B and bool(((batch.i[1:] < batch.i[:-1]) & ~starts[1:]).any()):
        raise ConfigError("PairBatch pairs must be sorted by i within each run of PairBatch.sets")


# -- the pair terms on the B pairs only ------------------------------------------------------------


def _csr(rows: Tensor, cols: Tensor, values: Tensor, size: int) -> Tensor:
    """A ``[size, size]`` CSR matrix on precomputed valid indices (rows grouped, columns ascending
    within a row; torch's "CSR support is in beta" warning silenced)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        return torch.sparse_csr_tensor(rows, cols, values, (size, size), check_invariants=False)


@dataclass
class _Run:
    """One run of pairs of a batch (`PairBatch` class doc) as CSR patterns in both orders and its
    per-pair coefficients (none of it depends on the features)."""

    sign: str  # "mixed", "positive" (I_k = 1 at every level) or "negative" (I_k = 0 at every level)
    level_signs: tuple[str, ...]  # [S] the same per level ("mixed" runs often have one sign at a level)
    rows_i: Tensor  # [P + 1] int32 CSR offsets, rows i
    cols_i: Tensor  # [n] int32 column j of each pair, in "i order"
    rows_j: Tensor  # [P + 1] int32, rows j
    cols_j: Tensor  # [n] int32 column i of each pair, in "j order"
    to_j: Tensor  # [n] int64 position in i order of each pair in j order
    fixed: Tensor | None  # [S, n] -I_k w_k, the coefficient of cos on positive pairs (mixed, positive)
    fixed_j: Tensor | None  # [S, n] the same in j order (positive: no cosine needed, so precomputed)
    clamped: Tensor | None  # [S, n] (1 - I_k) w_k, the coefficient where cos > 0 (mixed, negative)
    same: Tensor | None  # [S, n] float 0 / 1, I_k in i order (mixed)
    same_j: Tensor | None  # [S, n] the same in j order (mixed)


# the per-pair tables each run sign needs, in i order and in j order (`_Run`)
_RUN_TABLES = {
    "mixed": (("fixed", "clamped", "same"), ("same",)),
    "positive": (("fixed",), ("fixed",)),
    "negative": (("clamped",), ()),
}


@dataclass
class PairIndex:
    """What `_pair_terms` needs of a pair batch besides the features: its runs (`_Run`), the number
    of positive pairs of every pixel at every level and |B|."""

    runs: list[_Run]
    count: Tensor  # [S, P] float number of pairs of each pixel with I_k = 1
    n_pairs: int  # |B|


def pair_index(batch: "PairBatch", n_pixels: int, config: FeatureConfig) -> PairIndex:
    """The `PairIndex` of `batch` (``reweight=False``: uniform weights ``1/|B|``); within a run the
    pairs of a `PairBatch` are sorted by i, the "i order" (the CSR kernels do not need the columns of
    a row sorted). The per-pair work is compiled passes (`lego.kernels`)."""
    i, j, group = batch.i.numpy(), batch.j.numpy(), batch.group.numpy()
    P, B = n_pixels, i.shape[0]
    same = batch.group_same.to(torch.float32)  # [S, G]
    weight = batch.group_weight.to(torch.float32) if config.reweight else torch.full_like(same, 1.0 / B)
    tables = {"fixed": -same * weight, "clamped": weight * (1.0 - same), "same": same}
    runs, count, end = [], np.zeros((same.shape[0], P), np.float32), 0
    for sign, n in zip(("mixed", "positive", "negative"), batch.runs):
        start, end = end, end + n
        if not n:
            continue
        ri, rj, rg = i[start:end], j[start:end], group[start:end]
        to_j, rows_j, cols_j, groups_j = order_by_j(ri, rj, rg, P, same.shape[1])
        rows_i = np.searchsorted(ri, np.arange(P + 1))
        at_i, at_j = (_columns(tables, names, g) for names, g in zip(_RUN_TABLES[sign], (rg, groups_j)))
        level_signs = (sign,) * same.shape[0]
        if sign == "positive":
            count += (np.diff(rows_i) + np.diff(rows_j)).astype(np.float32)[None]
        elif sign == "mixed":
            held = positive_counts(ri, rj, rg, batch.group_same.numpy(), P)
            count += held
            ends = held.sum(1)  # [S] positive pair ends per level: 0 or 2 n when the level has one sign
            level_signs = tuple("negative" if e == 0 else "positive" if e == 2 * n else "mixed" for e in ends)
        rows_i, cols_i, rows_j = (torch.from_numpy(a.astype(np.int32)) for a in (rows_i, rj, rows_j))
        runs.append(_Run(sign, level_signs, rows_i, cols_i, rows_j, torch.from_numpy(cols_j), torch.from_numpy(to_j),
                         at_i.get("fixed"), at_j.get("fixed"), at_i.get("clamped"), at_i.get("same"),
                         at_j.get("same")))
    return PairIndex(runs, torch.from_numpy(count), B)


def _columns(tables: dict[str, Tensor], names: tuple[str, ...], groups: np.ndarray) -> dict[str, Tensor]:
    """The per-group ``[S, G]`` tables `names`, spread over pairs of groups `groups` (``[S, n]`` each)."""
    if not names:
        return {}
    spread = gather_columns(torch.stack([tables[t] for t in names]).numpy(), groups)
    return dict(zip(names, torch.from_numpy(spread)))


def _pair_terms(F: Tensor, index: PairIndex, with_pos: bool) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """``(contrast, pos, d contrast / dF, d pos / dF)`` of the pair batch for ``F [S, P, d]``
    (level-major rendered features), in closed form, without autograd.

    Per level k (then averaged over the S levels, `lego.features` docstring):
    ``contrast_k = sum_b c_b cos_b`` with ``c_b = -w_b`` on positive pairs and
    ``w_b [cos_b > 0]`` on negative ones (the zero-clamp: ``c_b cos_b = w_b max(0, cos_b)``), and
    ``pos_k = (1 / B) sum_b I_b ||F_i - F_j||^2``.

    The batch is a sparse pattern of the ``P x P`` pixel pairs (B << P^2; a dense Gram would compute
    ``P^2 / B`` times more cosines): the cosines are a sampled dense-dense product (SDDMM) of the
    unit features on the pattern, the gradients sparse-dense products (SpMM) with per-pair
    coefficients on the pattern and its transpose. With ``u = F / max(||F||, 1e-12)``,
    ``X_p = sum_{pairs (p, q)} c u_q`` and ``[p] = (||F_p|| >= 1e-12)``:
    ``d contrast_k / dF_p = (X_p - [p] (u_p . X_p) u_p) / max(||F_p||, 1e-12)`` and
    ``contrast_k = (1/2) sum_p u_p . X_p`` (each pair counted from both ends); with
    ``Y_p = sum_{positive (p, q)} F_q`` and ``n_p`` the number of positive pairs of p:
    ``d pos_k / dF_p = 2 (n_p F_p - Y_p) / B`` and ``pos_k = sum_p (n_p ||F_p||^2 - F_p . Y_p) / B``.
    Where every pair of a run is positive at a level, that level needs no cosine (its coefficients
    are ``-w_b`` whatever the cosine), and a run positive at every level has one ``Y`` product for all
    levels; where every pair is negative, the level has no ``Y``.
    """
    S, P, d = F.shape
    norm = F.norm(dim=-1)  # [S, P]
    scale = norm.clamp_min(1e-12)
    unit = F / scale[..., None]
    X, Y = torch.zeros_like(F), torch.zeros_like(F)

    def both_ends(run: _Run, at_i: Tensor, at_j: Tensor, dense: Tensor) -> Tensor:  # [n] i / j order, [P, c]
        return _csr(run.rows_i, run.cols_i, at_i, P) @ dense + _csr(run.rows_j, run.cols_j, at_j, P) @ dense

    for run in index.runs:
        pattern = _csr(run.rows_i, run.cols_i, F.new_zeros(run.cols_i.shape[0]), P)
        for k, sign in enumerate(run.level_signs):
            if sign == "positive":  # -w_b whatever the cosine
                coef = run.fixed[k]
                coef_j = run.fixed_j[k] if run.fixed_j is not None else coef.index_select(0, run.to_j)
            else:
                cos = torch.sparse.sampled_addmm(pattern, unit[k], unit[k].T, beta=0.0).values()  # [n] i order
                coef = run.clamped[k] * (cos > 0) if sign == "negative" else \
                    torch.addcmul(run.fixed[k], cos > 0, run.clamped[k])
                coef_j = coef.index_select(0, run.to_j)
            X[k] += both_ends(run, coef, coef_j, unit[k])
            if with_pos and run.sign == "mixed" and sign != "negative":
                Y[k] += both_ends(run, run.same[k], run.same_j[k], F[k])
        if with_pos and run.sign == "positive":  # I_k = 1 everywhere: one product for all levels
            ones = F.new_ones(run.cols_i.shape[0])
            flat = F.transpose(0, 1).reshape(P, S * d)  # [P, S d]
            Y += both_ends(run, ones, ones, flat).reshape(P, S, d).transpose(0, 1)
    along = (unit * X).sum(-1, keepdim=True)  # [S, P, 1] u_p . X_p
    contrast = 0.5 * along.sum() / S
    active = (norm >= 1e-12).to(F.dtype)[..., None]
    grad_contrast = (X - active * along * unit) / (scale[..., None] * S)
    if not with_pos:
        return contrast, F.new_zeros(()), grad_contrast, torch.zeros_like(F)
    B, count = index.n_pairs, index.count
    value = ((count * norm.square()).sum(1) - (F * Y).sum((1, 2))).mean() / B
    grad_pos = (count[..., None] * F - Y) * (2.0 / (B * S))
    return contrast, value, grad_contrast, grad_pos


class _PairLosses(torch.autograd.Function):
    """L_contrast and L_pos of a pair batch, with the gradients of `_pair_terms` (computed together
    with the values: the SpMMs that give L_pos are its gradient's)."""

    @staticmethod
    def forward(ctx, rendered: Tensor, index: PairIndex, with_pos: bool):
        F = rendered.detach().transpose(0, 1).contiguous()  # [S, P, d]
        contrast, pos, grad_contrast, grad_pos = _pair_terms(F, index, with_pos)
        ctx.save_for_backward(grad_contrast, grad_pos)
        return contrast, pos

    @staticmethod
    def backward(ctx, g_contrast: Tensor, g_pos: Tensor):
        grad_contrast, grad_pos = ctx.saved_tensors
        return (g_contrast * grad_contrast + g_pos * grad_pos).transpose(0, 1), None, None


def feature_losses(
    rendered: Tensor,  # [P, S, d] rendered features F of the batch pixels at the sampled levels
    batch: "PairBatch",  # pairs over the P pixels; same/weight [S, B]
    primitive: Tensor | None,  # [U, S, d] primitive features f_k the L_3d term applies to
    config: FeatureConfig,
    opaque: Tensor | None = None,  # [P] bool, the pixels L_2d applies to; None = all
) -> dict[str, Tensor]:
    """The loss terms of Sec 3.2 / Supp A.2 (reductions as in the `lego.features` docstring).

    Returns scalar tensors ``contrast``, ``pos``, ``norm3d``, ``norm2d`` and their weighted sum
    ``total``, differentiable with respect to `rendered` and `primitive`. Switched-off terms
    (``pos_loss``/``normalise`` False) are zero tensors. With ``reweight=False`` the batch's area
    weights are replaced by the uniform ``1/|B|`` per level. The pair terms are computed on the B
    pairs only (`_pair_terms`), never on a dense ``P x P`` Gram.
    """
    _check_batch(rendered, batch)
    index = pair_index(batch, rendered.shape[0], config) if batch.i.shape[0] else None
    return batch_losses(rendered, index, primitive, config, opaque)


def batch_losses(rendered: Tensor, index: PairIndex | None, primitive: Tensor | None, config: FeatureConfig,
                 opaque: Tensor | None) -> dict[str, Tensor]:
    """`feature_losses` on a prepared `PairIndex` (None: no pairs)."""
    zero = rendered.sum() * 0.0
    out = {"contrast": zero, "pos": zero, "norm3d": zero, "norm2d": zero}
    if index is not None:
        out["contrast"], pos = _PairLosses.apply(rendered, index, config.pos_loss)
        if config.pos_loss:
            out["pos"] = pos
    if config.normalise:
        if primitive is not None and primitive.numel():
            out["norm3d"] = (1.0 - primitive.norm(dim=-1)).abs().mean()
        lengths = rendered.norm(dim=-1)  # [P, S]
        if opaque is not None:
            lengths = lengths[opaque]
        if lengths.numel():
            out["norm2d"] = (1.0 - lengths).abs().mean()
    out["total"] = (
        config.w_contrast * out["contrast"] + config.w_pos * out["pos"]
        + config.w_3d * out["norm3d"] + config.w_2d * out["norm2d"]
    )
    return out
