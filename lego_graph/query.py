"""Answering queries on a scene graph: flat retrieval (Supp B), top-k, Chain-of-Retrieval (Supp A.3).

All scores are cosines between unit vectors: node embeddings E_v (the view-aware CLIP features of
Sec 3.3) and text embeddings E_o, computed through a `NodeIndex` (FAISS, inner product on unit rows).
The functions take a `SceneGraph` (in memory or checked out of a store) and, optionally, the store's
`NodeIndex` for it; without one, an index over ``graph.embedding_matrix(model_id)`` is built once per
(graph, model) and cached for the graph's lifetime.

- `flat` (Supp B, "Evaluation Protocols"): cosine of the query with the nodes of the top three
  levels (`levels`, configurable); the level holding the best node (score S_max) is selected, and
  every node of that level with S >= ratio * S_max (ratio 0.9) is returned, best first. Where the
  paper is silent: when S_max <= 0 the threshold is S_max itself, so the best node is always returned.
  The band is collected by widening a level-restricted index search until its last score falls
  below the threshold, so with an approximate (IVF) index a band node can be missed, as any search.
- `top_k`: the k best nodes, optionally restricted to some levels.
- `beam_search` (Supp A.3, "Relation-Constrained Beam Search"): entry points are the top-K nodes by
  cos(E_v, E_o1) over all levels (FAISS); at step t every kept path is extended to the neighbours of
  its last node through edges of kind r_{t-1} only (hier: parent <-> child, one hop, as in the paper;
  adj: spatial adjacency); a node already on the path is not revisited; a path scores
  S(Psi_t) = sum_k cos(E_vk, E_ok); the K best paths are kept. The answer is the terminal node of the
  best path; the other kept paths are returned as runner-ups. Per step, the candidates of all paths
  are gathered and scored with one matrix-vector product. A path whose last node has no neighbour
  of the required kind (or none embedded) ends there; it is not kept.

  Beam width (the paper gives none): default K = 8. The beam must hold the anchor's right instance
  for the chain to reach the target, so K has to cover the instances of the first object's class
  (and parts whose embeddings carry it); 8 is the smallest width that does so for 8 look-alike
  instances on crafted scenes (``bench/bench_query.py``, docs/query.md).

  Option (the paper is silent): ``descend=D > 1`` makes a hier step transitive, reaching the nodes
  within D hops straight down (descendants) or straight up (ancestors) -- a part can lie several
  levels below its object, and "the pitcher with a handle" steps up from the handle. D = 1 is the
  paper's behaviour and the default (docs/query.md).

Directed relations (beyond the paper): a chain relation typed ``on`` / ``above`` / ``under`` /
``beside`` / ``inside`` (`lego_graph.parsers.RELATION_TYPES`, from the rules parser) steps through
the graph's ``rel`` edges of that type (`REL_STEPS`: "the mug on the box" -> the nodes with an ``on``
edge into the box; "under" reads the on/above edges backwards; ``inside`` adds the hier step, the
paper's reading of "the flowers in the pot") when the graph has rel edges; a graph without them
(built before them, or imported) falls back to the relation's kind, adj or hier. ``rel=False`` is
the paper's CoR on any graph. ``params["relations"]`` says which ran ("rel" or "paper").

Scores share one scale: a flat hit's score is its cosine, a chain hit's the mean of its step
cosines, S(path) / T (every kept path has T steps, so ranking by the mean is the paper's ranking by
the sum; the sum is ``path_sum`` in the JSON).

**No match** (the paper is silent: its queries always name something present). A node *matches* a
query object o when it is closer to o than to each of the canonical phrases ``CANONICAL_PHRASES``
("object", "things", "stuff", "texture"): ``cos(E_v, E_o) > max_c cos(E_v, E_c)``, i.e. LERF's
relevancy ``min_c exp(E_v.E_o) / (exp(E_v.E_o) + exp(E_v.E_c)) > 0.5`` (Kerr et al. 2023, the same
four phrases). It is a property of the text encoder's own space, fitted to no scene: a node that
answers "laptop" no better than it answers "stuff" does not show a laptop. A flat result is a no-match
when none of its hits matches; a chain result when no returned path matches at every step. Each step
carries its ``margin`` (``cos(E_v, E_o) - max_c cos(E_v, E_c)``), each hit ``match``. The
``no_match_reason`` names the first chain object that no node of the scene matches ("nothing in this
scene matches 'laptop'"), or says that matching nodes exist but no path through them follows the
relations. The canonical phrases are embedded with the query's encoder; a query given as bare vectors
without an encoder is not calibrated (``no_match`` False, ``params["calibrated"]`` False).
Described in ``docs/query.md``.

Results are `QueryResult` objects holding `Hit`s with their `Step` paths; ``to_json()`` gives the
machine form printed by ``lego-query --json``. `query` is the entry point taking text (parsed into a
chain; one object -> flat, several -> beam search), a `Chain`, or precomputed query vectors; it is
also ``SceneGraph.query(q, **options)``.
"""

from __future__ import annotations

import difflib
import re
import weakref
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any, Literal

import numpy as np

from lego_graph.encoders import TextEncoder, encode_texts, resolve_text_encoder
from lego_graph.errors import DimensionMismatch, LegoGraphError, NodeNotFound, ParseError, QueryError, echoed
from lego_graph.index import NodeIndex, normalise_rows
from lego_graph.model import SceneGraph
from lego_graph.parsers.base import RELATION_TYPES, RELATIONS, Chain, QueryParser, get_parser
from lego_graph.parsers.rules import known_words, singularise
from lego_graph.settings import QuerySettings

__all__ = [
    "CANONICAL_PHRASES",
    "REL_STEPS",
    "Step",
    "Hit",
    "QueryResult",
    "node_index",
    "default_model",
    "flat",
    "top_k",
    "beam_search",
    "parse",
    "calibrate",
    "did_you_mean",
    "query",
]

REL_STEPS: dict[str, tuple[tuple[str, ...], str]] = {  # chain type -> (rel edge types, side of the found nodes)
    "on": (("on",), "src"),  # "the mug on the box": the nodes on the box
    "above": (("on", "above"), "src"),
    "under": (("on", "above"), "dst"),  # "the box under the mug": the nodes the mug is on or above
    "beside": (("beside",), "any"),
    "inside": (("inside",), "src"),  # and the hier step
}
CANONICAL_PHRASES: tuple[str, ...] = ("object", "things", "stuff", "texture")  # LERF's: see the docstring
Mode = Literal["flat", "top-k", "chain"]


@dataclass(frozen=True)
class Step:
    """One node of a path and the cosine with the chain object it was matched to."""

    node_id: int
    level: int
    label: str | None
    object: str | None  # the chain object o_t (flat / top-k: the query text), None for bare vectors
    score: float  # cos(E_v, E_o)
    margin: float | None = None  # cos(E_v, E_o) - max_c cos(E_v, E_c) over CANONICAL_PHRASES; None: not calibrated

    @property
    def match(self) -> bool | None:
        return None if self.margin is None else self.margin > 0

    def to_json(self) -> dict[str, Any]:
        return {"node": self.node_id, "level": self.level, "label": self.label, "object": self.object,
                "score": round(self.score, 6), "margin": None if self.margin is None else round(self.margin, 6),
                "match": self.match}


@dataclass(frozen=True)
class Hit:
    """A returned node: its score (flat: the cosine; chain: S(path) / T, the mean of the step cosines)
    and the path that led to it (flat: the node alone)."""

    node_id: int
    level: int
    label: str | None
    score: float
    path: tuple[Step, ...]
    where: Mapping[str, Any] = field(default_factory=dict)  # centroid, extent (bbox), best view: `_where`

    @property
    def match(self) -> bool | None:
        """Every step's node matches its object (None: not calibrated)."""
        m = [s.match for s in self.path]
        return None if None in m else all(m)

    @property
    def path_text(self) -> str:
        """The path in words, e.g. ``box #3 -> mug #10 -> handle #46`` (a node's label, else its object)."""
        return " -> ".join(f"{s.label or s.object or 'node'} #{s.node_id}" for s in self.path)

    def to_json(self) -> dict[str, Any]:
        return {"node": self.node_id, "level": self.level, "label": self.label, "score": round(self.score, 6),
                "path_sum": round(sum(s.score for s in self.path), 6), "match": self.match,
                "path_text": self.path_text, **dict(self.where), "path": [s.to_json() for s in self.path]}


@dataclass(frozen=True)
class QueryResult:
    """Hits best first; for a chain, ``results[0]`` is the answer and the rest are runner-up paths."""

    mode: Mode
    results: tuple[Hit, ...]
    query: str | None = None
    chain: Chain | None = None
    model_id: str | None = None
    params: Mapping[str, Any] = field(default_factory=dict)
    no_match: bool = False  # calibrated: nothing returned matches (see the module docstring)
    no_match_reason: str | None = None
    did_you_mean: Mapping[str, str] = field(default_factory=dict)  # unknown query word -> a known one

    @property
    def best(self) -> Hit | None:
        return self.results[0] if self.results else None

    def __len__(self) -> int:
        return len(self.results)

    def to_json(self) -> dict[str, Any]:
        return {
            "query": self.query,
            "mode": self.mode,
            "chain": self.chain.to_json() if self.chain is not None else None,
            "model": self.model_id,
            "params": dict(self.params),
            "no_match": self.no_match,
            "no_match_reason": self.no_match_reason,
            "did_you_mean": dict(self.did_you_mean),
            "results": [h.to_json() for h in self.results],
        }


# -- indexes and graph lookups ---------------------------------------------------------------------
_indexes: "weakref.WeakKeyDictionary[SceneGraph, dict[str, NodeIndex]]" = weakref.WeakKeyDictionary()
_lookups: "weakref.WeakKeyDictionary[NodeIndex, _IndexLookup]" = weakref.WeakKeyDictionary()


class _IndexLookup:
    """Membership and per-level counts of an index's nodes (built once per index)."""

    def __init__(self, index: NodeIndex) -> None:
        self.sorted_ids = np.sort(index.ids)
        levels, counts = np.unique(index.levels, return_counts=True)
        self.level_counts = {int(l): int(c) for l, c in zip(levels, counts)}
        self.levels = [int(l) for l in levels]

    def contains(self, ids: np.ndarray) -> np.ndarray:
        s = self.sorted_ids
        if not len(s):
            return np.zeros(len(ids), bool)
        pos = np.minimum(np.searchsorted(s, ids), len(s) - 1)
        return s[pos] == ids


def _lookup(index: NodeIndex) -> _IndexLookup:
    lk = _lookups.get(index)
    if lk is None:
        lk = _lookups[index] = _IndexLookup(index)
    return lk


def default_model(graph: SceneGraph) -> str:
    """The graph's embedding model id when it has exactly one; `QueryError` otherwise."""
    models = sorted(graph.embedding_dims)
    if len(models) == 1:
        return models[0]
    if not models:
        if graph.attrs.get("encoder") == "none":
            raise QueryError("the graph was built with --encoder none (its structure only): it has no node "
                             "embeddings, so it cannot be queried by text or vector; build it again with an "
                             "encoder (--encoder clip-onnx:DIR or a plugin NAME[:ARG]), which reuses every "
                             "stage before the grounding")
        raise QueryError("the graph has no node embeddings, so it cannot be queried by text or vector")
    raise QueryError(f"the graph has embeddings of several models {models}: choose one (model_id=... / --model)")


def node_index(graph: SceneGraph, model_id: str | None = None) -> NodeIndex:
    """A `NodeIndex` over the graph's `model_id` embeddings, built once and cached with the graph."""
    model_id = default_model(graph) if model_id is None else model_id
    if model_id not in graph.embedding_dims:
        raise QueryError(f"no node is embedded with model {model_id!r}; the graph has {sorted(graph.embedding_dims)}")
    per_graph = _indexes.setdefault(graph, {})
    if model_id not in per_graph:
        ids, vectors = graph.embedding_matrix(model_id)
        per_graph[model_id] = NodeIndex(ids, vectors, graph.level_of(ids))
    return per_graph[model_id]


def _node_info(graph: SceneGraph, ids: np.ndarray) -> tuple[np.ndarray, list[str | None]]:
    """``(levels [m], labels [m])`` of node ids taken from the graph's columns."""
    try:
        rows = graph.rows(np.asarray(ids, np.int64))
    except NodeNotFound as exc:
        raise QueryError(f"the index does not belong to this graph ({exc}): use the index of the graph's version") from None
    table = graph.table
    return table.level[rows], [table.label[r] for r in rows]


def _prepare(graph: SceneGraph, index: NodeIndex | None, model_id: str | None) -> tuple[NodeIndex, str | None]:
    if not isinstance(graph, SceneGraph):
        raise QueryError(f"expected a SceneGraph, got {type(graph).__name__}")
    if index is None:
        model_id = default_model(graph) if model_id is None else model_id
        return node_index(graph, model_id), model_id
    if not isinstance(index, NodeIndex):
        raise QueryError(f"index must be a NodeIndex, got {type(index).__name__}")
    if model_id is None and len(graph.embedding_dims) == 1:
        model_id = next(iter(graph.embedding_dims))
    return index, model_id


def _vectors(q: Any, dim: int, what: str) -> np.ndarray:
    arr = np.asarray(q, dtype=np.float32)
    if arr.ndim == 1:
        arr = arr[None]
    if arr.ndim != 2 or arr.shape[1] != dim:
        raise DimensionMismatch(f"{what} must have shape [{dim}] or [n, {dim}] to match the index, got {list(np.shape(q))}")
    norms = np.linalg.norm(arr, axis=1)
    if not np.isfinite(arr).all() or (norms == 0).any():
        raise QueryError(f"{what} must be finite and non-zero")
    return normalise_rows(arr)


def _resolve_levels(spec: int | Sequence[int] | None, index: NodeIndex, default: int | None) -> list[int] | None:
    """``None`` -> all levels (when `default` is None) or the `default` coarsest; an int n -> the n
    coarsest levels holding embedded nodes; a sequence -> those levels."""
    spec = default if spec is None else spec
    if spec is None:
        return None
    if isinstance(spec, (int, np.integer)) and not isinstance(spec, bool):
        if spec < 1:
            raise QueryError(f"levels must be >= 1 (the number of coarsest levels to search), got {spec}")
        return _lookup(index).levels[: int(spec)]
    try:
        out = sorted({int(l) for l in spec})
    except (TypeError, ValueError):
        raise QueryError(f"levels must be an int or a list of ints, got {spec!r}") from None
    if not out or out[0] < 1:
        raise QueryError(f"levels are 1-based (1 = coarsest) and at least one is needed, got {spec!r}")
    return out


def _where(graph: SceneGraph, node_id: int) -> dict[str, Any]:
    """Where a node is, for people and agents: ``centroid [3]``, ``extent`` (its box: min, max), and
    ``best_view`` (its best optimal view: index, image name, S(c, v); None when it has none)."""
    r = int(graph.rows([node_id])[0])
    t = graph.table
    k = int(t.view_offsets[r])
    view = ({"view": int(t.view_ids[k]), "name": t.view_names[k], "score": round(float(t.view_scores[k]), 6)}
            if t.view_offsets[r + 1] > k else None)
    return {"centroid": [round(float(x), 6) for x in t.centroid[r]],
            "extent": {"min": [round(float(x), 6) for x in t.bbox_min[r]],
                       "max": [round(float(x), 6) for x in t.bbox_max[r]]},
            "best_view": view}


def _hit_list(graph: SceneGraph, ids: np.ndarray, scores: np.ndarray, obj: str | None) -> tuple[Hit, ...]:
    levels, labels = _node_info(graph, ids)
    return tuple(
        Hit(int(i), int(l), lab, float(s), (Step(int(i), int(l), lab, obj, float(s)),), _where(graph, int(i)))
        for i, l, lab, s in zip(ids, levels, labels, scores)
    )


# -- flat retrieval and top-k ----------------------------------------------------------------------
def flat(
    graph: SceneGraph,
    query_vector: np.ndarray,  # [d]
    *,
    index: NodeIndex | None = None,
    model_id: str | None = None,
    levels: int | Sequence[int] | None = QuerySettings.flat_levels,
    ratio: float = QuerySettings.ratio,
    text: str | None = None,
) -> QueryResult:
    """Supp B's protocol: best level among `levels` by S_max, then all its nodes with S >= ratio * S_max."""
    index, model_id = _prepare(graph, index, model_id)
    if isinstance(ratio, bool) or not isinstance(ratio, (int, float)) or not 0 < ratio <= 1:
        raise QueryError(f"ratio must be in (0, 1], got {ratio!r}")
    q = _vectors(query_vector, index.dim, "the query vector")
    if q.shape[0] != 1:
        raise QueryError(f"flat retrieval takes one query vector, got {q.shape[0]}")
    chosen = _resolve_levels(levels, index, QuerySettings.flat_levels)
    params = {"levels": chosen, "ratio": float(ratio)}
    ids, scores = index.search(q, 1, levels=chosen)
    if ids[0, 0] < 0:
        return QueryResult("flat", (), text, None, model_id, params)
    s_max = float(scores[0, 0])
    best_level = int(_node_info(graph, ids[0, :1])[0][0])
    threshold = min(ratio * s_max, s_max)
    n_level = _lookup(index).level_counts.get(best_level, 0)
    k = min(32, n_level)
    while True:  # widen until the k-th score falls below the threshold or the level is exhausted
        ids, scores = index.search(q, k, levels=[best_level])
        ids, scores = ids[0], scores[0]
        if k >= n_level or scores[-1] < threshold:
            break
        k = min(4 * k, n_level)
    keep = (ids >= 0) & (scores >= threshold)
    ids, scores = ids[keep], scores[keep]
    order = np.lexsort((ids, -scores))
    params["level"] = best_level
    params["s_max"] = s_max
    return QueryResult("flat", _hit_list(graph, ids[order], scores[order], text), text, None, model_id, params)


def top_k(
    graph: SceneGraph,
    query_vector: np.ndarray,  # [d]
    k: int,
    *,
    index: NodeIndex | None = None,
    model_id: str | None = None,
    levels: int | Sequence[int] | None = None,
    text: str | None = None,
) -> QueryResult:
    """The `k` nodes most similar to the query, optionally only at `levels` (None: every level)."""
    index, model_id = _prepare(graph, index, model_id)
    if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 1:
        raise QueryError(f"k must be an int >= 1, got {k!r}")
    q = _vectors(query_vector, index.dim, "the query vector")
    if q.shape[0] != 1:
        raise QueryError(f"top-k retrieval takes one query vector, got {q.shape[0]}")
    chosen = _resolve_levels(levels, index, None)
    ids, scores = index.search(q, min(int(k), max(len(index), 1)), levels=chosen)  # no padding beyond the nodes
    keep = ids[0] >= 0
    ids, scores = ids[0][keep], scores[0][keep]
    order = np.lexsort((ids, -scores))
    params = {"levels": chosen, "k": int(k)}
    return QueryResult("top-k", _hit_list(graph, ids[order], scores[order], text), text, None, model_id, params)


# -- Chain-of-Retrieval ----------------------------------------------------------------------------
def _hier_candidates(graph: SceneGraph, node: int, descend: int) -> list[int]:
    if descend == 1:
        return list(graph.neighbours(node, "hier"))
    up = graph.ancestors(node)[:descend]
    return up + graph.descendants(node, descend)


def _step_candidates(graph: SceneGraph, v: int, kind: str, rel_type: str | None, descend: int) -> Sequence[int]:
    """The nodes one step of relation `kind` (typed `rel_type`: through the rel edges) leads to from `v`."""
    if rel_type is None:
        return graph.neighbours(v, "adj") if kind == "adj" else _hier_candidates(graph, v, descend)
    types, side = REL_STEPS[rel_type]
    found = graph.related(v, types, side)
    if rel_type == "inside":  # a part inside its whole is a hier step (the paper's "flowers in the pot")
        found = tuple(dict.fromkeys((*found, *_hier_candidates(graph, v, descend))))
    return found


def _gather(graph: SceneGraph, last: np.ndarray, kind: str, rel_type: str | None,
            descend: int) -> tuple[np.ndarray, np.ndarray]:
    """``(beam rows [c], candidate node ids [c])``: the step's neighbourhood of each path's last node."""
    rows: list[np.ndarray] = []
    nodes: list[np.ndarray] = []
    for b, v in enumerate(last.tolist()):
        nb = _step_candidates(graph, v, kind, rel_type, descend)
        if len(nb):
            nodes.append(np.asarray(nb, np.int64))
            rows.append(np.full(len(nb), b, np.int64))
    if not nodes:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    return np.concatenate(rows), np.concatenate(nodes)


def beam_search(
    graph: SceneGraph,
    vectors: np.ndarray,  # [T, d] query embeddings E_o1..E_oT
    relations: Sequence[str],  # [T - 1] in {hier, adj}
    *,
    objects: Sequence[str] | None = None,  # [T] names of the chain objects, for the output
    types: Sequence[str | None] | None = None,  # [T - 1] directed types (RELATION_TYPES) or None
    index: NodeIndex | None = None,
    model_id: str | None = None,
    beam: int = QuerySettings.beam,
    descend: int = QuerySettings.descend,
    levels: int | Sequence[int] | None = None,
    text: str | None = None,
    rel: bool = QuerySettings.rel,
) -> QueryResult:
    """Relation-constrained beam search (Supp A.3) with beam width `beam`.

    `levels` restricts the entry nodes (step 1) only; None (the paper) enters at every level.
    A typed relation follows the graph's rel edges of its type when `rel` is True and the graph has
    rel edges; otherwise (``rel=False``: the paper's CoR) its kind. Returns up to `beam` paths, best
    first (ties: earlier kept path, then smaller node id).
    """
    index, model_id = _prepare(graph, index, model_id)
    if isinstance(beam, bool) or not isinstance(beam, (int, np.integer)) or beam < 1:
        raise QueryError(f"beam width must be an int >= 1, got {beam!r}")
    if isinstance(descend, bool) or not isinstance(descend, (int, np.integer)) or descend < 1:
        raise QueryError(f"descend must be an int >= 1 (1 = one hier hop, the paper), got {descend!r}")
    q = _vectors(vectors, index.dim, "the chain's query vectors")
    T = q.shape[0]
    relations = tuple(relations)
    if len(relations) != T - 1 or any(r not in RELATIONS for r in relations):
        raise QueryError(f"{T} query vectors need {T - 1} relations from {list(RELATIONS)}, got {list(relations)}")
    if objects is not None and len(objects) != T:
        raise QueryError(f"{T} query vectors but {len(objects)} object names")
    types = tuple(types) if types else (None,) * (T - 1)
    if len(types) != T - 1 or any(ty is not None and RELATION_TYPES.get(ty) != r for r, ty in zip(relations, types)):
        raise QueryError(f"the types {list(types)} do not fit the relations {list(relations)}: each is None or one of "
                         + ", ".join(f"{k} ({v})" for k, v in RELATION_TYPES.items()))
    chain = Chain(tuple(objects), relations, types) if objects is not None else None
    use_rel = bool(rel) and len(graph.relations()[1]) > 0
    step_types = types if use_rel else (None,) * (T - 1)
    lookup = _lookup(index)
    start_levels = _resolve_levels(levels, index, None)
    params = {"beam": int(beam), "descend": int(descend), "levels": start_levels,
              "relations": "rel" if use_rel and any(step_types) else "paper"}

    ids, scores = index.search(q[0], min(int(beam), max(len(index), 1)), levels=start_levels)
    ids, scores = ids[0][ids[0] >= 0], scores[0][ids[0] >= 0]
    order = np.lexsort((ids, -scores))
    paths = ids[order][:, None]  # [B, t] node ids
    step_scores = scores[order].astype(np.float64)[:, None]  # [B, t] cosines
    total = step_scores[:, 0].copy()  # [B] S(Psi_t)
    for t in range(1, T):
        if not len(paths):
            break
        b, cand = _gather(graph, paths[:, -1], relations[t - 1], step_types[t - 1], int(descend))
        keep = lookup.contains(cand) & ~(paths[b] == cand[:, None]).any(axis=1)  # embedded, not on the path
        b, cand = b[keep], cand[keep]
        s = index.scores(q[t], cand).astype(np.float64) if len(cand) else np.zeros(0)  # one mat-vec
        new_total = total[b] + s
        order = np.lexsort((cand, b, -new_total))[: int(beam)]
        b, cand = b[order], cand[order]
        paths = np.concatenate([paths[b], cand[:, None]], axis=1)
        step_scores = np.concatenate([step_scores[b], s[order][:, None]], axis=1)
        total = new_total[order]
    if not len(paths) or paths.shape[1] < T:
        return QueryResult("chain", (), text, chain, model_id, params)
    levels_, labels = _node_info(graph, paths.reshape(-1))
    levels_ = levels_.reshape(paths.shape)
    names = list(objects) if objects is not None else [None] * T
    hits = []
    for p in range(len(paths)):
        steps = tuple(
            Step(int(paths[p, k]), int(levels_[p, k]), labels[p * T + k], names[k], float(step_scores[p, k]))
            for k in range(T)
        )
        last = steps[-1]
        hits.append(Hit(last.node_id, last.level, last.label, float(total[p]) / T, steps, _where(graph, last.node_id)))
    return QueryResult("chain", tuple(hits), text, chain, model_id, params)


# -- calibration: does anything in the scene match? ------------------------------------------------
_backgrounds: "weakref.WeakKeyDictionary[NodeIndex, dict[bytes, np.ndarray]]" = weakref.WeakKeyDictionary()


def _background(index: NodeIndex, canonical: np.ndarray) -> np.ndarray:
    """``[n]``: max_c cos(E_v, E_c) of each index row over the canonical phrase vectors (cached)."""
    per_index = _backgrounds.setdefault(index, {})
    key = canonical.tobytes()
    if key not in per_index:
        per_index[key] = (index.vectors @ canonical.T).max(axis=1) if len(index) else np.zeros(0, np.float32)
    return per_index[key]


def calibrate(result: QueryResult, index: NodeIndex, vectors: np.ndarray, canonical: np.ndarray) -> QueryResult:
    """`result` with each step's margin over the canonical phrases and ``no_match`` set (module docstring).

    vectors: ``[T, d]`` the query objects' embeddings (T = 1 for flat / top-k); canonical: ``[C, d]``
    the embeddings of `CANONICAL_PHRASES` in the same space.
    """
    q = _vectors(vectors, index.dim, "the query vectors")
    c = _vectors(canonical, index.dim, "the canonical phrase vectors")
    background = _background(index, c)
    step_ids = np.array([s.node_id for h in result.results for s in h.path], np.int64)
    step_bg = iter(background[index._positions(step_ids)].tolist())
    hits = tuple(
        Hit(h.node_id, h.level, h.label, h.score,
            tuple(Step(s.node_id, s.level, s.label, s.object, s.score, s.score - next(step_bg)) for s in h.path),
            h.where)
        for h in result.results
    )
    names = list(result.chain.objects) if result.chain is not None else [result.query or "the query"] * len(q)
    reason = None
    if not any(h.match for h in hits):
        present = ((index.vectors @ q.T) - background[:, None] > 0).any(axis=0) if len(index) else np.zeros(len(q), bool)
        missing = [names[t] for t in range(len(q)) if not present[t]]
        if missing:
            reason = f"nothing in this scene matches {missing[0]!r}"
        elif result.mode == "chain":
            reason = (f"every object has matching nodes, but no path through them follows the chain "
                      f"{result.chain if result.chain is not None else ''}".rstrip())
        else:
            reason = f"no node of the searched levels matches {names[0]!r}"
    params = {**result.params, "calibrated": True}
    return QueryResult(result.mode, hits, result.query, result.chain, result.model_id, params,
                       reason is not None, reason)


# -- did you mean ----------------------------------------------------------------------------------
_vocabularies: "weakref.WeakKeyDictionary[SceneGraph, tuple[frozenset[str], list[str]]]" = weakref.WeakKeyDictionary()
_WORDS = re.compile(r"[^\W\d_]+(?:['-][^\W\d_]+)*")


def _vocabulary(graph: SceneGraph) -> tuple[frozenset[str], list[str]]:
    """``(known words, the graph's label words sorted)``: the words of the nodes' labels (the
    vocabulary they were labelled from) and those the rules parser gives a role."""
    found = _vocabularies.get(graph)
    if found is None:
        labels = sorted({singularise(w) for lab in graph.table.label if lab for w in _WORDS.findall(lab.casefold())})
        found = _vocabularies[graph] = (frozenset(labels) | known_words(), labels)
    return found


def did_you_mean(graph: SceneGraph, objects: Sequence[str]) -> dict[str, str]:
    """``{word: suggestion}`` for the words of the chain `objects` that neither the graph's labels
    nor the parser know and that are close to a label word (difflib ratio >= 0.8, one swapped or
    mistyped letter in a word of five or more: "hanlde" -> "handle"). Empty for a graph without labels."""
    known, labels = _vocabulary(graph)
    out: dict[str, str] = {}
    for w in _WORDS.findall(" ".join(objects).casefold()):
        if len(w) < 4 or w in known or singularise(w) in known or w in out:
            continue
        close = difflib.get_close_matches(w, labels, n=1, cutoff=0.8)
        if close:
            out[w] = close[0]
    return out


# -- the entry point -------------------------------------------------------------------------------
def parse(text: str, parser: str | QueryParser | None = None, **options: Any) -> Chain:
    """`text` -> `Chain` with the named (default ``rules``) or given parser; any failure of a
    third-party parser becomes `ParseError`."""
    p = get_parser(parser, **options) if parser is None or isinstance(parser, str) else parser
    try:
        out = p.parse(text)
    except LegoGraphError:
        raise
    except Exception as exc:
        raise ParseError(f"the query parser {type(p).__name__} failed on {echoed(text)}: "
                         f"{type(exc).__name__}: {exc}") from exc
    if isinstance(out, Mapping):
        out = Chain.from_json(out)
    if not isinstance(out, Chain):
        raise ParseError(f"the query parser {type(p).__name__} returned {type(out).__name__}, not a Chain")
    return out


def query(
    graph: SceneGraph,
    q: str | Chain | np.ndarray,
    *,
    chain: Chain | None = None,
    mode: Literal["auto", "flat", "chain"] = "auto",
    model_id: str | None = None,
    encoder: TextEncoder | None = None,
    index: NodeIndex | None = None,
    parser: str | QueryParser | None = None,
    parser_options: Mapping[str, Any] | None = None,
    beam: int = QuerySettings.beam,
    descend: int = QuerySettings.descend,
    levels: int | Sequence[int] | None = None,
    ratio: float = QuerySettings.ratio,
    top: int | None = None,
    rel: bool = QuerySettings.rel,
) -> QueryResult:
    """Answer a query: text, a `Chain`, or precomputed query vectors.

    - Text is parsed into a chain (`parser`, default ``rules``). ``mode="auto"``: a one-object chain
      runs `flat` on that object, a longer chain runs `beam_search`; ``"flat"`` embeds the whole text
      and runs `flat` (the paper's flat baseline); ``"chain"`` always runs the beam search.
    - Vectors: ``[d]`` -> flat; ``[T, d]`` -> beam search with ``chain=`` giving the relations (and
      object names); no encoder is needed, so an agent can bring its own.
    - `top`: flat -> plain top-k (k = top) over `levels` instead of the ratio rule; chain -> at most
      `top` paths returned. `levels`: flat -> the levels searched (default the top three); chain ->
      the levels of the entry nodes (default all). Text is embedded with `encoder`, or the encoder
      registered for `model_id` (the version's model; checked against its dimension).
    - `rel`: typed relations ("on", "under", "beside", "inside") follow the graph's rel edges when it
      has them; False gives the paper's Chain-of-Retrieval (hier and adj only).
    """
    index, model_id = _prepare(graph, index, model_id)
    if not len(index):
        raise QueryError(f"no node holds a {model_id!r} embedding, so there is nothing to retrieve from (a "
                         "lego-graph file exported without --with-embeddings holds none: export it again with them)")
    if mode not in ("auto", "flat", "chain"):
        raise QueryError(f"mode must be 'auto', 'flat' or 'chain', got {mode!r}")
    if top is not None and (isinstance(top, bool) or not isinstance(top, (int, np.integer)) or top < 1):
        raise QueryError(f"top must be an int >= 1, got {top!r}")

    def single(vec: np.ndarray, text: str | None) -> QueryResult:
        if top is not None:
            return top_k(graph, vec, int(top), index=index, model_id=model_id, levels=levels, text=text)
        return flat(graph, vec, index=index, model_id=model_id, levels=levels, ratio=ratio, text=text)

    def multi(vecs: np.ndarray, c: Chain, text: str | None) -> QueryResult:
        res = beam_search(graph, vecs, c.relations, objects=c.objects, types=c.types, index=index, model_id=model_id,
                          beam=beam, descend=descend, levels=levels, text=text, rel=rel)
        if top is not None:
            res = QueryResult(res.mode, res.results[: int(top)], res.query, res.chain, res.model_id,
                              {**res.params, "top": int(top)})
        return res

    if isinstance(q, (str, Chain)):
        text = q if isinstance(q, str) else None
        if isinstance(q, str) and not q.strip():
            raise ParseError("the query is empty: name an object, e.g. 'the handle of the pitcher'")
        enc = _encoder(encoder, model_id, index)
        if mode == "flat" and text is not None:
            vecs = encode_texts(enc, [" ".join(text.split())])
            res = single(vecs[0], text)
        else:
            c = q if isinstance(q, Chain) else parse(q, parser, **dict(parser_options or {}))
            vecs = encode_texts(enc, list(c.objects))
            if len(c) == 1 and mode != "chain":
                res = _with_chain(single(vecs[0], text if text is not None else c.objects[0]), c)
            else:
                res = multi(vecs, c, text)
        res = calibrate(res, index, vecs, _canonical(enc))
        words = did_you_mean(graph, [text] if mode == "flat" and text is not None else list(c.objects))
        return replace(res, did_you_mean=words) if words else res

    vecs = _vectors(q, index.dim, "the query vectors")
    if vecs.shape[0] == 1 and chain is None and mode != "chain":
        res = single(vecs[0], None)
    elif chain is None:
        raise QueryError(f"{vecs.shape[0]} query vectors need chain=Chain(objects, relations) for the relations")
    elif len(chain) != vecs.shape[0]:
        raise QueryError(f"{vecs.shape[0]} query vectors but the chain has {len(chain)} objects")
    elif len(chain) == 1 and mode == "auto":
        res = _with_chain(single(vecs[0], chain.objects[0]), chain)
    elif mode == "flat":
        raise QueryError("mode='flat' with a chain of vectors: pass one query vector instead")
    else:
        res = multi(vecs, chain, None)
    if encoder is None:  # bare vectors: no encoder to embed the canonical phrases with
        return QueryResult(res.mode, res.results, res.query, res.chain, res.model_id, {**res.params, "calibrated": False})
    return calibrate(res, index, vecs, _canonical(_encoder(encoder, model_id, index)))


_canonicals: "weakref.WeakKeyDictionary[Any, np.ndarray]" = weakref.WeakKeyDictionary()


def _canonical(enc: TextEncoder) -> np.ndarray:
    """``[C, d]``: `CANONICAL_PHRASES` embedded by `enc` (cached per encoder object)."""
    try:
        found = _canonicals.get(enc)
    except TypeError:  # an encoder that cannot be weakly referenced is not cached
        return encode_texts(enc, list(CANONICAL_PHRASES))
    if found is None:
        found = _canonicals[enc] = encode_texts(enc, list(CANONICAL_PHRASES))
    return found


def _with_chain(res: QueryResult, c: Chain) -> QueryResult:
    return QueryResult(res.mode, res.results, res.query, c, res.model_id, res.params)


def _encoder(encoder: TextEncoder | None, model_id: str | None, index: NodeIndex) -> TextEncoder:
    if encoder is not None:
        if int(getattr(encoder, "dim", -1)) != index.dim:
            raise DimensionMismatch(
                f"the given encoder makes {getattr(encoder, 'dim', '?')}-dimensional vectors, the index has {index.dim}"
            )
        return encoder
    if model_id is None:
        raise QueryError("a text query needs the embedding model id (model_id=...) or an encoder (encoder=...)")
    return resolve_text_encoder(model_id, dim=index.dim)
