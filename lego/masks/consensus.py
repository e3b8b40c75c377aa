"""Multi-view mask consensus: a mask's pixels that its other views do not confirm are left out of the
feature supervision (*deviation*; the paper supervises with SAM's masks as they are).

SAM's masks leak over object boundaries by a pixel or two, and the simulated SAM reproduces it. The
leaked pixel of a mug's mask that lies on the box under the mug becomes a positive of every pixel of
the mug's mask, with the mug mask's small area behind its weight. Positives pull until the cosine is
1, while the zero-clamped negatives stop pushing at 0. So touching objects end with similar features
(on the default scene, the box and the mug that stands on it).

A leak differs from view to view; the region does not. The level stage's *mutual group* of a mask
(`lego.levels.mutual_groups`: the masks of other views that cover the same 3D region) says which
masks should hold the same Gaussians. For a pixel p of mask m_i with heaviest Gaussian g:

- the partners that *can confirm* p are the members of m_i's mutual group from other views whose view
  shows g as the heaviest Gaussian of some pixel;
- those that *confirm* it hold g as the heaviest Gaussian of one of their own pixels.

p leaves m_i when at least ``min_views`` partners can confirm it and fewer than ``min_support`` of
them do. A pixel no partner can judge stays. A mask that would lose half its pixels or more stays
whole: a disagreement that large is about the region, and that is the level stage's business. The
levels are assigned on the masks as SAM gave them; only the supervision
(`lego.indicator.ViewSupervision`) sees the confirmed masks.

``docs/features.md`` describes the rule with its figures.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from lego.errors import ConfigError, MaskError
from lego.masks.maskset import MaskSet

__all__ = ["confirmed_masks"]


def confirmed_masks(masks: list[MaskSet], contributions: list, mutual: sp.csr_matrix, min_support: float = 0.25,
                    min_views: int = 2) -> list[MaskSet]:
    """The masks without the pixels their mutual partners do not confirm (module doc).

    masks: per view ``[M_v, H, W]``; contributions: per view (the pixels' heaviest Gaussians);
    mutual: ``[T, T]`` bool over the pooled masks of all views, view by view (`lego.levels`'
    `LevelDiagnostics.mutual`); ``min_support = 0`` returns the masks unchanged.
    """
    if not 0.0 <= min_support <= 1.0:
        raise ConfigError(f"min_support must be in [0, 1], got {min_support!r}")
    if isinstance(min_views, bool) or not isinstance(min_views, (int, np.integer)) or min_views < 1:
        raise ConfigError(f"min_views must be an integer >= 1, got {min_views!r}")
    counts = np.array([len(m) for m in masks], np.int64)
    T = int(counts.sum())
    if len(contributions) != len(masks) or mutual.shape != (T, T):
        raise MaskError(f"need one Contributions per view and a [T, T] mutual matrix for T = {T} masks; got "
                        f"{len(contributions)} contributions for {len(masks)} views and {mutual.shape}")
    if min_support == 0 or T == 0:
        return list(masks)
    tops = [c.ids[..., 0].long().numpy().reshape(-1) for c in contributions]  # per view [H*W] heaviest Gaussian
    N = max(int(t.max(initial=-1)) for t in tops) + 1
    view = np.repeat(np.arange(len(masks)), counts)
    offsets = np.concatenate([[0], np.cumsum(counts)])
    covers = [m.masks.reshape(len(m), t.size) & (t >= 0) for m, t in zip(masks, tops)]
    # hits[t, g]: Gaussian g is the heaviest at one of mask t's pixels; shown[v, g]: ... at one of view v's
    heaviest = [sp.csr_matrix((np.ones(int((t >= 0).sum())), (np.flatnonzero(t >= 0), t[t >= 0])), shape=(t.size, N))
                for t in tops]
    hits = sp.vstack([sp.csr_matrix(c, dtype=np.float64) @ h for c, h in zip(covers, heaviest)], format="csr")
    hits.data[:] = 1.0
    shown = np.stack([np.asarray(h.sum(0)).ravel() > 0 for h in heaviest])
    partners = sp.csr_matrix(mutual, dtype=bool).tocoo()
    other = view[partners.row] != view[partners.col]
    partners = sp.csr_matrix((np.ones(int(other.sum())), (partners.row[other], partners.col[other])), shape=(T, T))
    confirm = (partners @ hits).tocsr()  # [T, N] partners holding g
    per_view = (partners @ sp.csr_matrix((np.ones(T), (np.arange(T), view)), shape=(T, len(masks)))).toarray()
    pairs = hits.tocoo()  # the (mask, Gaussian) pairs to judge
    can = (per_view[pairs.row] * shown[:, pairs.col].T).sum(1)  # partners whose view shows g
    held = np.asarray(confirm[pairs.row, pairs.col]).ravel()
    leaves = (can >= min_views) & (held < min_support * can)
    drop = sp.csr_matrix((np.ones(int(leaves.sum())), (pairs.row[leaves], pairs.col[leaves])), shape=(T, N))
    out = []
    for v, (m, cover, top) in enumerate(zip(masks, covers, tops)):
        rows_v = drop[offsets[v]:offsets[v + 1]]
        if rows_v.nnz == 0:
            out.append(m)
            continue
        leave = rows_v[:, np.maximum(top, 0)].toarray().astype(bool) & cover  # [M, H*W]
        keep_whole = leave.sum(1) >= 0.5 * cover.sum(1)
        leave[keep_whole] = False
        kept = m.masks & ~leave.reshape(m.masks.shape)
        out.append(MaskSet(kept, m.granularity, m.scores))
    return out
