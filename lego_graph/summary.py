"""The compact graph for agents: labels, levels, parents, rounded centroids and sizes, typed relations.

The lossless ``lego-graph`` JSON of a 178-node graph is about 43k tokens, most of it per-node view
lists and full-precision floats. `summary` keeps only what an agent needs to reason about the scene:

- ``nodes``: rows ``[id, level, parent, label, centroid, size]`` (``columns`` names them); the
  centroid and the size (the bounding box's extent per axis) are rounded to `decimals` places,
  chosen so that the scene's largest extent keeps three significant digits.
- ``relations``: ``[a, kind, b]`` for every edge kind except ``hier`` (the ``parent`` column holds
  it) between two kept nodes; ``adj`` is undirected and listed once with ``a < b``.
- ``labels``: ``"given"`` when the graph has labels; otherwise ``"zero-shot"``, each embedded node
  labelled with the best word of `lego_graph.labels.DEFAULT_VOCABULARY` (`zero_shot_labels`), or
  ``"none"`` when no text encoder is available for the graph's model.

Selection, in this order: ``around`` keeps the nodes within ``hops`` edges (any kind) of a node;
``level`` keeps levels 1..K; ``max_tokens`` then cuts to the budget by level, then by size: nodes are
ranked coarsest level first and, within a level, largest bounding sphere first (ties by id), and the
longest prefix of that ranking whose document fits is kept. Tokens are estimated as characters / 4 of
the compact JSON (`estimate_tokens`). The document states its rule and what it left out (``omitted``).
"""

from __future__ import annotations

import json
import math
import weakref
from collections import deque
from typing import Any

import numpy as np

from lego_graph.errors import EncoderUnavailable, NodeNotFound, QueryError
from lego_graph.labels import DEFAULT_VOCABULARY, zero_shot_labels
from lego_graph.model import EDGE_KINDS, SceneGraph

__all__ = ["FORMAT", "COLUMNS", "RULE", "summary", "estimate_tokens", "dumps"]

FORMAT = "lego-graph-summary"
FORMAT_VERSION = 1
COLUMNS = ("id", "level", "parent", "label", "centroid", "size")
RULE = ("nodes ranked coarsest level first, then largest bounding sphere first (ties by id); the longest "
        "prefix of that ranking whose JSON fits max_tokens (characters / 4) is kept; relations only "
        "between kept nodes; hier edges are the parent column")


def dumps(doc: Any) -> str:
    """The compact JSON text of a summary (what the token estimate counts)."""
    return json.dumps(doc, separators=(",", ":"), ensure_ascii=False)


def estimate_tokens(doc: Any) -> int:
    """Characters / 4 of the compact JSON, rounded up."""
    return math.ceil(len(dumps(doc)) / 4)


def _pairs(graph: SceneGraph, kind: str) -> np.ndarray:
    if kind == "adj":
        return graph.adjacency()
    return np.array([(e.src, e.dst) for e in graph.edges_of(kind)], np.int64).reshape(-1, 2)


def _around(graph: SceneGraph, node: int, hops: int) -> set[int]:
    if node not in graph:
        raise NodeNotFound(f"the graph has no node {node} to take the neighbourhood of")
    seen, frontier = {int(node)}, deque([(int(node), 0)])
    while frontier:
        at, d = frontier.popleft()
        if d == hops:
            continue
        for nb in graph.neighbours(at):
            if nb not in seen:
                seen.add(nb)
                frontier.append((nb, d + 1))
    return seen


_zero_shot: "weakref.WeakKeyDictionary[SceneGraph, dict[str, dict[int, str]]]" = weakref.WeakKeyDictionary()


def _labels(graph: SceneGraph, model_id: str | None) -> tuple[str, dict[int, str], dict[str, Any]]:
    """``(kind, labels by node id, note)``; zero-shot labels are computed once per graph and model."""
    t = graph.table
    if any(lab is not None for lab in t.label):
        return "given", {int(i): lab for i, lab in zip(t.ids.tolist(), t.label) if lab is not None}, {}
    models = sorted(graph.embedding_dims)
    model = model_id if model_id is not None else (models[0] if len(models) == 1 else None)
    if model is None:
        return "none", {}, {"labels_note": "no labels and no single embedding model to label the nodes with"}
    cached = _zero_shot.setdefault(graph, {})
    if model not in cached:
        try:
            found = zero_shot_labels(graph, model)
        except EncoderUnavailable as exc:
            return "none", {}, {"labels_note": f"no labels, and zero-shot labelling failed: {exc}"}
        cached[model] = {i: w for i, (w, _) in found.labels.items()}
    note = {"labels_note": f"zero-shot: the best of {len(DEFAULT_VOCABULARY)} default words by cosine with the "
                           f"node embedding ({model}); guesses, not ground truth"}
    return "zero-shot", cached[model], note


def summary(graph: SceneGraph, *, scene: str | None = None, version: int | None = None,
            max_tokens: int | None = None, level: int | None = None, around: int | None = None, hops: int = 1,
            model_id: str | None = None) -> dict[str, Any]:
    """The compact document of `graph` (module docstring); `QueryError` for a bad option."""
    for name, value, low in (("max_tokens", max_tokens, 1), ("level", level, 1), ("hops", hops, 0)):
        if value is not None and (isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low):
            raise QueryError(f"{name} must be an int >= {low}, got {value!r}")
    t = graph.table
    keep = np.ones(len(t.ids), bool)
    if around is not None:
        keep &= np.isin(t.ids, list(_around(graph, int(around), int(hops))))
    if level is not None:
        keep &= t.level <= level
    rows = np.flatnonzero(keep)
    rows = rows[np.lexsort((t.ids[rows], -t.radius[rows], t.level[rows]))]
    label_kind, labels, note = _labels(graph, model_id)
    extent = float(np.max(t.bbox_max.max(0) - t.bbox_min.min(0))) if len(t.ids) else 1.0
    decimals = max(0, 2 - math.floor(math.log10(extent))) if extent > 0 else 2
    ids, levels, parent = t.ids[rows].tolist(), t.level[rows].tolist(), t.parent[rows].tolist()
    centroid = np.round(t.centroid[rows], decimals).tolist()
    size = np.round(t.bbox_max[rows] - t.bbox_min[rows], decimals).tolist()
    node_rows = [[i, lv, None if p < 0 else p, labels.get(i), c, sz]
                 for i, lv, p, c, sz in zip(ids, levels, parent, centroid, size)]
    relations = []  # (rank of the later-ranked end, [a, kind, b]) so a prefix of nodes keeps a prefix of relations
    rank = {i: k for k, i in enumerate(ids)}
    kept_ids = np.asarray(ids, np.int64)
    for kind in EDGE_KINDS:
        if kind == "hier":
            continue
        pairs = _pairs(graph, kind)
        pairs = pairs[np.isin(pairs[:, 0], kept_ids) & np.isin(pairs[:, 1], kept_ids)]
        relations += [(max(rank[a], rank[b]), [a, kind, b]) for a, b in pairs.tolist()]
    relations.sort(key=lambda r: (r[0], r[1][0], r[1][2]))
    selection = {k: v for k, v in (("around", around), ("hops", hops if around is not None else None),
                                   ("level", level), ("max_tokens", max_tokens)) if v is not None}

    def document(n: int) -> dict[str, Any]:
        kept_rel = [r for k, r in relations if k < n]
        return {"format": FORMAT, "version": FORMAT_VERSION, "scene": scene, "graph_version": version,
                "rule": RULE, "selection": selection, "decimals": decimals, "labels": label_kind, **note,
                "columns": list(COLUMNS), "nodes": node_rows[:n], "relations": kept_rel,
                "omitted": {"nodes": len(t.ids) - n, "relations": len(relations) - len(kept_rel)}}

    n = len(node_rows)
    if max_tokens is not None and estimate_tokens(document(n)) > max_tokens:
        lo, hi = 0, n  # document(lo) fits or lo == 0; document(hi) does not
        while hi - lo > 1:
            mid = (lo + hi) // 2
            lo, hi = (mid, hi) if estimate_tokens(document(mid)) <= max_tokens else (lo, mid)
        n = lo
    return document(n)
