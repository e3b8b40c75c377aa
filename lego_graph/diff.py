"""What changed between two scene graphs (two versions of a scene).

Node ids are not stable across builds, so nodes are matched by what they are made of: the IoU of
their Gaussian memberships, ``|a ∩ b| / |a ∪ b|``. Choices where the issue is silent:

- Matching is one-to-one and greedy by IoU (highest first; ties prefer equal levels, then lower
  ids), over pairs with IoU >= `threshold` (default 0.5), across levels: a segment whose level
  changed between builds (levels re-graded, Sec 3.1) is reported as changed, not as removed + added.
  Greedy matching is computed as rounds of mutually-best pairs, which gives the same result.
- The membership overlaps are a sparse product of the two node-by-Gaussian incidence matrices,
  computed by joining the (Gaussian, node) lists on the Gaussian id, in blocks of nodes of `a`
  so memory stays bounded. Only nodes of similar size are joined (IoU >= t needs a size ratio >= t),
  which cuts the pairs per Gaussian from about levels² to a few times levels.
- Nodes without members (n_gaussians only) cannot be matched and count as removed / added.
- A matched pair is *changed* when any of these differ: level, parent (compared through the
  matching), members, n_gaussians, centroid, radius, bbox, label, caption, score, embeddings,
  best views, attrs (exact comparison: versions are immutable snapshots, so any difference is real).
- Edges are compared through the matching: an edge of `b` is added unless both its ends are matched
  to nodes of `a` joined by an edge of the same kind; an edge of `a` is removed likewise.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from lego_graph.errors import GraphValidationError
from lego_graph.model import EDGE_KINDS, SceneGraph

__all__ = ["GraphDiff", "membership_overlaps", "match_nodes", "diff_graphs"]

_PAIR_BLOCK = 1 << 23  # (node of a, node of b) pairs generated per block


def _join(ga: np.ndarray, ra: np.ndarray, offsets: np.ndarray, gb: np.ndarray, rb: np.ndarray, nb: int) -> list:
    """Intersection counts of membership entries ``(gaussian ga, row ra)`` of a (whole rows, in row
    order; `offsets` [rows + 1] into them) with entries ``(gb, rb)`` of b sorted by Gaussian id:
    ``[(rows a, rows b, counts), ...]`` per block, each pair once."""
    lo = np.searchsorted(gb, ga, side="left")
    hits = np.searchsorted(gb, ga, side="right") - lo  # partners in b of each entry of a
    per_row = np.cumsum(np.add.reduceat(hits, offsets[:-1]) if len(hits) else np.zeros(0, np.int64))
    out = []
    row, n_rows = 0, len(offsets) - 1
    while row < n_rows:  # blocks of whole rows holding about _PAIR_BLOCK pairs
        before = per_row[row - 1] if row else 0
        stop = max(row + 1, int(np.searchsorted(per_row, before + _PAIR_BLOCK, side="right")))
        e0, e1 = offsets[row], offsets[min(stop, n_rows)]
        h = hits[e0:e1]
        total = int(h.sum())
        if total:
            first = np.repeat(lo[e0:e1], h)
            within = np.arange(total) - np.repeat(np.cumsum(h) - h, h)
            codes = np.repeat(ra[e0:e1], h) * nb + rb[first + within]
            codes.sort()
            edge = np.concatenate([[True], codes[1:] != codes[:-1]])
            uniq = codes[edge]
            out.append((uniq // nb, uniq % nb, np.diff(np.concatenate([np.flatnonzero(edge), [total]]))))
        row = stop
    return out


def _size_class(sizes: np.ndarray) -> np.ndarray:
    return np.floor(np.log2(np.maximum(sizes, 1))).astype(np.int64)


def membership_overlaps(a: SceneGraph, b: SceneGraph, min_iou: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Sparse ``|members(a_i) ∩ members(b_j)|``: ``(rows of a [p], rows of b [p], sizes [p])``,
    sorted by (row a, row b), for the pairs sharing a Gaussian whose sizes allow ``IoU >= min_iou``
    (IoU <= min(|a|, |b|) / max(|a|, |b|), so with min_iou > 0 only nodes of similar size are
    joined: nodes are grouped by floor(log2 size) and only groups at most ceil(log2(1 / min_iou))
    apart are joined)."""
    ta, tb = a.table, b.table
    size_a, size_b = np.diff(ta.member_offsets), np.diff(tb.member_offsets)
    cls_a, cls_b = _size_class(size_a), _size_class(size_b)
    width = np.inf if min_iou <= 0 else int(np.ceil(np.log2(1.0 / min_iou) + 1e-9))
    rows_b = np.repeat(np.arange(len(b)), size_b)
    gb_all = tb.members.astype(np.int64)
    entry_cls_b = cls_b[rows_b]
    order = np.lexsort((gb_all, entry_cls_b))  # by size class, then Gaussian id
    gb_sorted, rb_sorted, cb_sorted = gb_all[order], rows_b[order], entry_cls_b[order]
    blocks = []
    for c in np.unique(cls_a[size_a > 0]):
        rows = np.flatnonzero((cls_a == c) & (size_a > 0))
        sizes = size_a[rows]
        offsets = np.concatenate([[0], np.cumsum(sizes)])
        ga = ta.members[_ranges(ta.member_offsets, rows)].astype(np.int64)
        ra = np.repeat(rows, sizes)
        lo_c = np.searchsorted(cb_sorted, c - width, side="left") if np.isfinite(width) else 0
        hi_c = np.searchsorted(cb_sorted, c + width, side="right") if np.isfinite(width) else len(cb_sorted)
        for k0, k1 in _runs(cb_sorted, lo_c, hi_c):
            blocks += _join(ga, ra, offsets, gb_sorted[k0:k1], rb_sorted[k0:k1], len(b))
    if not blocks:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.int64)
    ra, rb, n = (np.concatenate(x) for x in zip(*blocks))
    order = np.lexsort((rb, ra))
    return ra[order], rb[order], n[order]


def _ranges(offsets: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """Positions ``offsets[r] .. offsets[r + 1] - 1`` of every row in `rows`, concatenated."""
    lengths = offsets[rows + 1] - offsets[rows]
    starts = np.repeat(offsets[rows] - np.concatenate([[0], np.cumsum(lengths)[:-1]]), lengths)
    return starts + np.arange(int(lengths.sum()))


def _runs(sorted_keys: np.ndarray, lo: int, hi: int) -> list[tuple[int, int]]:
    """``[(start, stop)]`` of the runs of equal keys in ``sorted_keys[lo:hi]``."""
    keys = sorted_keys[lo:hi]
    if not len(keys):
        return []
    cuts = np.flatnonzero(keys[1:] != keys[:-1]) + 1
    bounds = np.concatenate([[0], cuts, [len(keys)]]) + lo
    return list(zip(bounds[:-1].tolist(), bounds[1:].tolist()))


def match_nodes(a: SceneGraph, b: SceneGraph, threshold: float = 0.5) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One-to-one greedy matching by membership IoU >= `threshold`:
    ``(rows of a [m], rows of b [m], IoU [m])``, sorted by row of a."""
    if not 0 < threshold <= 1:
        raise GraphValidationError(f"the IoU threshold must be in (0, 1], got {threshold!r}")
    ra, rb, inter = membership_overlaps(a, b, threshold)
    size_a, size_b = np.diff(a.table.member_offsets), np.diff(b.table.member_offsets)
    iou = inter / (size_a[ra] + size_b[rb] - inter)
    keep = iou >= threshold
    ra, rb, iou = ra[keep], rb[keep], iou[keep]
    # a strict total order on candidate pairs: IoU desc, same level first, row of a, row of b
    other_level = (a.table.level[ra] != b.table.level[rb]).astype(np.int64)
    order = np.lexsort((rb, ra, other_level, -iou))
    rank = np.empty(len(order), np.int64)
    rank[order] = np.arange(len(order))
    chosen = np.zeros(len(ra), bool)
    live = np.ones(len(ra), bool)
    big = np.iinfo(np.int64).max
    while live.any():
        best_a = np.full(len(a), big)
        best_b = np.full(len(b), big)
        np.minimum.at(best_a, ra[live], rank[live])
        np.minimum.at(best_b, rb[live], rank[live])
        mutual = live & (best_a[ra] == rank) & (best_b[rb] == rank)
        chosen |= mutual
        used_a = np.zeros(len(a), bool)
        used_b = np.zeros(len(b), bool)
        used_a[ra[mutual]] = True
        used_b[rb[mutual]] = True
        live &= ~used_a[ra] & ~used_b[rb]
    order = np.argsort(ra[chosen], kind="stable")
    return ra[chosen][order], rb[chosen][order], iou[chosen][order]


@dataclass
class GraphDiff:
    """Nodes and edges added, removed and changed from graph (version) `a` to `b`.

    Node ids of `removed` and of edges_removed are ids in `a`; those of `added` and edges_added are
    ids in `b`; `matched` pairs ``(id in a, id in b)``.
    """

    threshold: float
    added: np.ndarray  # [k] node ids in b
    removed: np.ndarray  # [k] node ids in a
    matched: np.ndarray  # [m, 2] (id in a, id in b)
    iou: np.ndarray  # [m] membership IoU of each matched pair
    changed: dict[tuple[int, int], tuple[str, ...]]  # (id in a, id in b) -> names of the fields that differ
    edges_added: dict[str, np.ndarray]  # kind -> [k, 2] node ids in b
    edges_removed: dict[str, np.ndarray]  # kind -> [k, 2] node ids in a
    a: int | None = None  # version ids, when the graphs came from a store
    b: int | None = None

    @property
    def unchanged(self) -> int:
        return len(self.matched) - len(self.changed)

    def summary(self) -> dict[str, Any]:
        return {
            "a": self.a, "b": self.b, "threshold": self.threshold,
            "nodes": {"added": len(self.added), "removed": len(self.removed), "changed": len(self.changed),
                      "unchanged": self.unchanged},
            "edges": {kind: {"added": len(self.edges_added[kind]), "removed": len(self.edges_removed[kind])}
                      for kind in EDGE_KINDS},
        }

    def to_dict(self) -> dict[str, Any]:
        """Everything, JSON-ready (plain ints, floats, lists)."""
        return {
            **self.summary(),
            "added": self.added.tolist(),
            "removed": self.removed.tolist(),
            "changed": [{"a": a, "b": b, "fields": list(f)} for (a, b), f in sorted(self.changed.items())],
            "matched": [{"a": int(a), "b": int(b), "iou": float(i)} for (a, b), i in zip(self.matched, self.iou)],
            "edges_added": {k: v.tolist() for k, v in self.edges_added.items()},
            "edges_removed": {k: v.tolist() for k, v in self.edges_removed.items()},
        }


def _changed_fields(a: SceneGraph, b: SceneGraph, ra: np.ndarray, rb: np.ndarray, iou: np.ndarray,
                    b_of_a: "_IdMap") -> list[list[str]]:
    ta, tb = a.table, b.table
    m = len(ra)
    fields: list[list[str]] = [[] for _ in range(m)]

    def flag(name: str, differs: np.ndarray) -> None:
        for k in np.flatnonzero(differs):
            fields[k].append(name)

    flag("level", ta.level[ra] != tb.level[rb])
    pa = ta.parent[ra]
    mapped_parent = np.where(pa >= 0, b_of_a.get_ids(pa), -1)
    flag("parent", mapped_parent != tb.parent[rb])
    flag("members", iou < 1.0)  # IoU is exactly 1 for equal sets
    flag("n_gaussians", ta.n_gaussians[ra] != tb.n_gaussians[rb])
    flag("centroid", (ta.centroid[ra] != tb.centroid[rb]).any(1))
    flag("radius", ta.radius[ra] != tb.radius[rb])
    flag("bbox", (ta.bbox_min[ra] != tb.bbox_min[rb]).any(1) | (ta.bbox_max[ra] != tb.bbox_max[rb]).any(1))
    flag("label", np.array([ta.label[x] != tb.label[y] for x, y in zip(ra, rb)], bool))
    flag("caption", np.array([ta.caption[x] != tb.caption[y] for x, y in zip(ra, rb)], bool))
    sa, sb = ta.score[ra], tb.score[rb]
    flag("score", ~((sa == sb) | (np.isnan(sa) & np.isnan(sb))))
    emb_diff = np.zeros(m, bool)
    for model in set(ta.embeddings) | set(tb.embeddings):
        ida, mata = ta.embeddings.get(model, (np.zeros(0, np.int64), None))
        idb, matb = tb.embeddings.get(model, (np.zeros(0, np.int64), None))
        ka, kb = np.searchsorted(ida, ta.ids[ra]), np.searchsorted(idb, tb.ids[rb])
        has_a = (ka < len(ida)) & (ida[np.minimum(ka, max(len(ida) - 1, 0))] == ta.ids[ra]) if len(ida) else np.zeros(m, bool)
        has_b = (kb < len(idb)) & (idb[np.minimum(kb, max(len(idb) - 1, 0))] == tb.ids[rb]) if len(idb) else np.zeros(m, bool)
        both = has_a & has_b
        differ = has_a != has_b
        if both.any():
            differ[both] = (mata[ka[both]] != matb[kb[both]]).any(1)
        emb_diff |= differ
    flag("embeddings", emb_diff)
    flag("best_views", ~_same_views(ta, tb, ra, rb))
    flag("attrs", np.array([ta.attrs[x] != tb.attrs[y] for x, y in zip(ra, rb)], bool))
    return fields


def _same_views(ta, tb, ra: np.ndarray, rb: np.ndarray) -> np.ndarray:
    """``[m]`` bool: do rows ra of `ta` and rb of `tb` have the same best views (view, score, name)?"""
    ca, cb = np.diff(ta.view_offsets)[ra], np.diff(tb.view_offsets)[rb]
    same = ca == cb
    rows = np.flatnonzero(same & (ca > 0))
    if len(rows):
        pa, pb = _ranges(ta.view_offsets, ra[rows]), _ranges(tb.view_offsets, rb[rows])
        names_a = np.array(ta.view_names, dtype=object)[pa]
        names_b = np.array(tb.view_names, dtype=object)[pb]
        entry_same = (ta.view_ids[pa] == tb.view_ids[pb]) & (ta.view_scores[pa] == tb.view_scores[pb]) & (names_a == names_b)
        owner = np.repeat(np.arange(len(rows)), ca[rows])
        bad = np.zeros(len(rows), bool)
        bad[owner[~entry_same]] = True
        same[rows[bad]] = False
    return same


class _IdMap:
    """Node ids of `a` -> matched node ids of `b` (-1 where unmatched)."""

    def __init__(self, a_ids: np.ndarray, b_ids: np.ndarray) -> None:
        order = np.argsort(a_ids)
        self.keys, self.values = a_ids[order], b_ids[order]

    def get_ids(self, ids: np.ndarray) -> np.ndarray:
        if not len(self.keys):
            return np.full(np.shape(ids), -1, np.int64)
        pos = np.minimum(np.searchsorted(self.keys, ids), len(self.keys) - 1)
        return np.where(self.keys[pos] == ids, self.values[pos], -1)


def _edges(g: SceneGraph, kind: str) -> np.ndarray:
    t = g.table
    if kind == "hier":
        kids = t.parent >= 0
        return np.stack([t.parent[kids], t.ids[kids]], 1).astype(np.int64)
    return g.relations()[0] if kind == "rel" else g.adjacency()


def _codes(pairs: np.ndarray, kind: str, base: int) -> np.ndarray:
    if kind == "adj":
        pairs = np.sort(pairs, axis=1)
    return pairs[:, 0] * base + pairs[:, 1]


def diff_graphs(a: SceneGraph, b: SceneGraph, threshold: float = 0.5) -> GraphDiff:
    """Nodes and edges added, removed and changed from `a` to `b` (see the module docstring)."""
    ra, rb, iou = match_nodes(a, b, threshold)
    ta, tb = a.table, b.table
    ida, idb = ta.ids[ra], tb.ids[rb]
    b_of_a = _IdMap(ida, idb)
    fields = _changed_fields(a, b, ra, rb, iou, b_of_a)
    changed = {(int(x), int(y)): tuple(f) for x, y, f in zip(ida, idb, fields) if f}
    matched_a, matched_b = np.zeros(len(a), bool), np.zeros(len(b), bool)
    matched_a[ra], matched_b[rb] = True, True
    base = int(max(ta.ids.max(initial=0), tb.ids.max(initial=0))) + 1
    added_edges, removed_edges = {}, {}
    for kind in EDGE_KINDS:
        ea, eb = _edges(a, kind), _edges(b, kind)
        mapped = b_of_a.get_ids(ea)
        ok = (mapped >= 0).all(1)
        codes_b = _codes(eb, kind, base)
        mapped_codes = _codes(mapped[ok], kind, base)
        removed = np.ones(len(ea), bool)
        removed[np.flatnonzero(ok)] = ~np.isin(mapped_codes, codes_b)
        added_edges[kind] = eb[~np.isin(codes_b, mapped_codes)]
        removed_edges[kind] = ea[removed]
    return GraphDiff(
        threshold=float(threshold), added=tb.ids[~matched_b], removed=ta.ids[~matched_a],
        matched=np.stack([ida, idb], 1) if len(ida) else np.zeros((0, 2), np.int64), iou=iou,
        changed=changed, edges_added=added_edges, edges_removed=removed_edges,
    )
