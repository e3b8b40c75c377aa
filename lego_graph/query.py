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
  (and parts whose embeddings carry it). On crafted confusable scenes (``bench/bench_query.py``,
  "the P of the O beside the A", 2 / 4 / 8 instances per class) accuracy is 54 / 44 / 48 % at
  K = 1, 100 / 99.9 / 95.3 % at K = 5, 100 / 100 / 99.6 % at K = 8 and 100 % at K = 16, at
  1.3x (K = 8) and 2.4x (K = 16) the time of K = 5 (the entry search, the same for every K, not
  counted); K = 8 is the smallest width that stays above 99 % with 8 look-alike instances.

  Option (the paper is silent): ``descend=D > 1`` makes a hier step transitive, reaching the nodes
  within D hops straight down (descendants) or straight up (ancestors) -- a part can lie several
  levels below its object, and "the pitcher with a handle" steps up from the handle. D = 1 is the
  paper's behaviour and the default: on the synthetic tabletop (`lego eval scene`, seeds 0 / 1 / 2 /
  3) CoR mIoU is 0.685 / 0.782 / 0.549 / 0.534 with D = 1, 0.685 / 0.785 / 0.588 / 0.530 with
  D = 2 and 0.652 / 0.785 / 0.588 / 0.530 with D = 3: too small and uneven a gain to leave the paper.

Results are `QueryResult` objects holding `Hit`s with their `Step` paths; ``to_json()`` gives the
machine form printed by ``lego-query --json``. `query` is the entry point taking text (parsed into a
chain; one object -> flat, several -> beam search), a `Chain`, or precomputed query vectors; it is
also ``SceneGraph.query(q, **options)``.
"""

from __future__ import annotations

import weakref
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from lego_graph.encoders import TextEncoder, encode_texts, resolve_text_encoder
from lego_graph.errors import DimensionMismatch, LegoGraphError, NodeNotFound, ParseError, QueryError
from lego_graph.index import NodeIndex, normalise_rows
from lego_graph.model import SceneGraph
from lego_graph.parsers.base import RELATIONS, Chain, QueryParser, get_parser

__all__ = [
    "DEFAULT_BEAM",
    "DEFAULT_LEVELS",
    "DEFAULT_RATIO",
    "Step",
    "Hit",
    "QueryResult",
    "node_index",
    "default_model",
    "flat",
    "top_k",
    "beam_search",
    "parse",
    "query",
]

DEFAULT_BEAM = 8  # measured on crafted confusable scenes: see the module docstring
DEFAULT_LEVELS = 3  # Supp B: the top three levels
DEFAULT_RATIO = 0.9  # Supp B: S >= 0.9 * S_max
Mode = Literal["flat", "top-k", "chain"]


@dataclass(frozen=True)
class Step:
    """One node of a path and the cosine with the chain object it was matched to."""

    node_id: int
    level: int
    label: str | None
    object: str | None  # the chain object o_t (flat / top-k: the query text), None for bare vectors
    score: float  # cos(E_v, E_o)

    def to_json(self) -> dict[str, Any]:
        return {"node": self.node_id, "level": self.level, "label": self.label, "object": self.object,
                "score": round(self.score, 6)}


@dataclass(frozen=True)
class Hit:
    """A returned node: its score (flat: the cosine; chain: S(path), the sum of the step cosines) and
    the path that led to it (flat: the node alone)."""

    node_id: int
    level: int
    label: str | None
    score: float
    path: tuple[Step, ...]

    def to_json(self) -> dict[str, Any]:
        return {"node": self.node_id, "level": self.level, "label": self.label, "score": round(self.score, 6),
                "path": [s.to_json() for s in self.path]}


@dataclass(frozen=True)
class QueryResult:
    """Hits best first; for a chain, ``results[0]`` is the answer and the rest are runner-up paths."""

    mode: Mode
    results: tuple[Hit, ...]
    query: str | None = None
    chain: Chain | None = None
    model_id: str | None = None
    params: Mapping[str, Any] = field(default_factory=dict)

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


def _hit_list(graph: SceneGraph, ids: np.ndarray, scores: np.ndarray, obj: str | None) -> tuple[Hit, ...]:
    levels, labels = _node_info(graph, ids)
    return tuple(
        Hit(int(i), int(l), lab, float(s), (Step(int(i), int(l), lab, obj, float(s)),))
        for i, l, lab, s in zip(ids, levels, labels, scores)
    )


# -- flat retrieval and top-k ----------------------------------------------------------------------
def flat(
    graph: SceneGraph,
    query_vector: np.ndarray,  # [d]
    *,
    index: NodeIndex | None = None,
    model_id: str | None = None,
    levels: int | Sequence[int] | None = DEFAULT_LEVELS,
    ratio: float = DEFAULT_RATIO,
    text: str | None = None,
) -> QueryResult:
    """Supp B's protocol: best level among `levels` by S_max, then all its nodes with S >= ratio * S_max."""
    index, model_id = _prepare(graph, index, model_id)
    if isinstance(ratio, bool) or not isinstance(ratio, (int, float)) or not 0 < ratio <= 1:
        raise QueryError(f"ratio must be in (0, 1], got {ratio!r}")
    q = _vectors(query_vector, index.dim, "the query vector")
    if q.shape[0] != 1:
        raise QueryError(f"flat retrieval takes one query vector, got {q.shape[0]}")
    chosen = _resolve_levels(levels, index, DEFAULT_LEVELS)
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


def _gather(graph: SceneGraph, last: np.ndarray, kind: str, descend: int) -> tuple[np.ndarray, np.ndarray]:
    """``(beam rows [c], candidate node ids [c])``: the `kind` neighbourhood of each path's last node."""
    rows: list[np.ndarray] = []
    nodes: list[np.ndarray] = []
    for b, v in enumerate(last.tolist()):
        nb = graph.neighbours(v, "adj") if kind == "adj" else _hier_candidates(graph, v, descend)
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
    index: NodeIndex | None = None,
    model_id: str | None = None,
    beam: int = DEFAULT_BEAM,
    descend: int = 1,
    levels: int | Sequence[int] | None = None,
    text: str | None = None,
) -> QueryResult:
    """Relation-constrained beam search (Supp A.3) with beam width `beam`.

    `levels` restricts the entry nodes (step 1) only; None (the paper) enters at every level.
    Returns up to `beam` paths, best first (ties: earlier kept path, then smaller node id).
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
    chain = Chain(tuple(objects), relations) if objects is not None else None
    lookup = _lookup(index)
    start_levels = _resolve_levels(levels, index, None)
    params = {"beam": int(beam), "descend": int(descend), "levels": start_levels}

    ids, scores = index.search(q[0], min(int(beam), max(len(index), 1)), levels=start_levels)
    ids, scores = ids[0][ids[0] >= 0], scores[0][ids[0] >= 0]
    order = np.lexsort((ids, -scores))
    paths = ids[order][:, None]  # [B, t] node ids
    step_scores = scores[order].astype(np.float64)[:, None]  # [B, t] cosines
    total = step_scores[:, 0].copy()  # [B] S(Psi_t)
    for t in range(1, T):
        if not len(paths):
            break
        b, cand = _gather(graph, paths[:, -1], relations[t - 1], int(descend))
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
        hits.append(Hit(last.node_id, last.level, last.label, float(total[p]), steps))
    return QueryResult("chain", tuple(hits), text, chain, model_id, params)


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
        raise ParseError(f"the query parser {type(p).__name__} failed on {text!r}: {type(exc).__name__}: {exc}") from exc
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
    beam: int = DEFAULT_BEAM,
    descend: int = 1,
    levels: int | Sequence[int] | None = None,
    ratio: float = DEFAULT_RATIO,
    top: int | None = None,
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
        res = beam_search(graph, vecs, c.relations, objects=c.objects, index=index, model_id=model_id,
                          beam=beam, descend=descend, levels=levels, text=text)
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
            return single(encode_texts(enc, [" ".join(text.split())])[0], text)
        c = q if isinstance(q, Chain) else parse(q, parser, **dict(parser_options or {}))
        vecs = encode_texts(enc, list(c.objects))
        if len(c) == 1 and mode != "chain":
            return _with_chain(single(vecs[0], text if text is not None else c.objects[0]), c)
        return multi(vecs, c, text)

    vecs = _vectors(q, index.dim, "the query vectors")
    if vecs.shape[0] == 1 and chain is None and mode != "chain":
        return single(vecs[0], None)
    if chain is None:
        raise QueryError(f"{vecs.shape[0]} query vectors need chain=Chain(objects, relations) for the relations")
    if len(chain) != vecs.shape[0]:
        raise QueryError(f"{vecs.shape[0]} query vectors but the chain has {len(chain)} objects")
    if len(chain) == 1 and mode == "auto":
        return _with_chain(single(vecs[0], chain.objects[0]), chain)
    if mode == "flat":
        raise QueryError("mode='flat' with a chain of vectors: pass one query vector instead")
    return multi(vecs, chain, None)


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
