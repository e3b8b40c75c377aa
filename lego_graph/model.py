"""The scene-graph model: `Node`, `Edge`, `SceneGraph` (Sec 3.3, Supp A.3).

A `SceneGraph` is an immutable snapshot of one version of a scene. Nodes are 3D segments at
structural levels 1..L (1 = coarsest; the tree's root, the whole scene, is not a node). The
hierarchy is given by each node's ``parent``; ``hier`` edges (parent -> child) are derived from it,
``adj`` edges (spatial adjacency, undirected, stored with ``src < dst``) join nodes that are
not ancestor and descendant, and ``rel`` edges (beyond the paper: directed spatial relations, each
with a ``type`` in `REL_TYPES`: ``src`` is *on* / *above* / *inside* ``dst``, or *beside* it,
stored once with ``src < dst``) type some of those pairs (`lego.graph.relation_edges`). Construction validates every invariant and raises
`GraphValidationError` naming the offending node or edge:

- ids are unique non-negative ints; a parent exists and has a strictly lower level (which also
  rules out cycles; a cycle is reported as such);
- edges name existing nodes; a ``hier`` edge agrees with the child's parent; no ``adj`` or ``rel``
  edge joins an ancestor and its descendant (Supp A.3 drops those) and no edge joins a node to
  itself; a ``rel`` edge has a known type and one ordered pair has at most one;
- every embedding of one model id has one dimension (and the one given in ``embedding_dims``).

Arrays are float32 (geometry float64 where given) and read-only; nodes are frozen dataclasses.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any, Literal

import numpy as np

from lego_graph.errors import GraphValidationError, NodeNotFound

__all__ = ["EDGE_KINDS", "REL_TYPES", "EdgeKind", "ViewRef", "Node", "Edge", "NodeTable", "SceneGraph"]

EdgeKind = Literal["hier", "adj", "rel"]
EDGE_KINDS: tuple[str, ...] = ("hier", "adj", "rel")
REL_TYPES: tuple[str, ...] = ("on", "above", "beside", "inside")  # src on / above / beside / inside dst


def _is_int(x: Any) -> bool:
    return not isinstance(x, bool) and isinstance(x, (int, np.integer))


def _frozen(a: Any, dtype, shape: tuple[int, ...] | None, what: str) -> np.ndarray:
    arr = np.array(a, dtype=dtype, copy=True)
    if shape is not None and arr.shape != shape:
        raise GraphValidationError(f"{what} must have shape {list(shape)}, got {list(arr.shape)}")
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True)
class ViewRef:
    """A view in which a node is seen well (the optimal views of Sec 3.3)."""

    view: int  # index of the view in the scene
    score: float  # S(c, v)
    name: str = ""  # image name, for people

    def __post_init__(self) -> None:
        if not _is_int(self.view) or self.view < 0:
            raise GraphValidationError(f"best view index must be an int >= 0, got {self.view!r}")
        if isinstance(self.score, bool) or not isinstance(self.score, (int, float, np.floating, np.integer)) \
                or not math.isfinite(self.score):
            raise GraphValidationError(f"best view {self.view}: score must be a finite number, got {self.score!r}")
        if not isinstance(self.name, str):
            raise GraphValidationError(f"best view {self.view}: name must be a string, got {self.name!r}")
        object.__setattr__(self, "view", int(self.view))
        object.__setattr__(self, "score", float(self.score))


@dataclass(frozen=True, eq=False)
class Node:
    id: int
    level: int  # 1..L, 1 = coarsest
    parent: int | None = None
    centroid: np.ndarray = field(default_factory=lambda: np.zeros(3))  # [3]
    radius: float = 0.0  # bounding sphere around the centroid
    bbox_min: np.ndarray = field(default_factory=lambda: np.zeros(3))  # [3]
    bbox_max: np.ndarray = field(default_factory=lambda: np.zeros(3))  # [3]
    n_gaussians: int = 0
    members: np.ndarray = field(default_factory=lambda: np.zeros(0, np.uint32))  # [n] sorted unique uint32
    member_confidence: np.ndarray | None = None  # [n] float32 in [0, 1] per member; None = all 1
    embeddings: Mapping[str, np.ndarray] = field(default_factory=dict)  # model id -> [d] float32
    best_views: tuple[ViewRef, ...] = ()
    label: str | None = None
    caption: str | None = None
    score: float | None = None  # confidence of `label`
    attrs: Mapping[str, Any] = field(default_factory=dict)  # free JSON-able attributes
    children: tuple[int, ...] = ()  # filled in by SceneGraph

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        where = f"node {self.id}"
        if not _is_int(self.id) or self.id < 0:
            raise GraphValidationError(f"node id must be a non-negative int, got {self.id!r}")
        set_(self, "id", int(self.id))
        if not _is_int(self.level) or self.level < 1:
            raise GraphValidationError(f"{where}: level must be an int >= 1, got {self.level!r}")
        set_(self, "level", int(self.level))
        if self.parent is not None:
            if not _is_int(self.parent) or self.parent < 0:
                raise GraphValidationError(f"{where}: parent must be None or a node id (int >= 0), got {self.parent!r}")
            set_(self, "parent", int(self.parent))
        if not _is_int(self.n_gaussians) or self.n_gaussians < 0:
            raise GraphValidationError(f"{where}: n_gaussians must be an int >= 0, got {self.n_gaussians!r}")
        for name in ("label", "caption"):
            if getattr(self, name) is not None and not isinstance(getattr(self, name), str):
                raise GraphValidationError(f"{where}: {name} must be a string or None, got {getattr(self, name)!r}")
        if self.score is not None:
            if isinstance(self.score, bool) or not isinstance(self.score, (int, float, np.floating, np.integer)) \
                    or not math.isfinite(self.score):
                raise GraphValidationError(f"{where}: score must be a finite number or None, got {self.score!r}")
            set_(self, "score", float(self.score))
        set_(self, "centroid", _frozen(self.centroid, np.float64, (3,), f"{where}: centroid"))
        set_(self, "bbox_min", _frozen(self.bbox_min, np.float64, (3,), f"{where}: bbox_min"))
        set_(self, "bbox_max", _frozen(self.bbox_max, np.float64, (3,), f"{where}: bbox_max"))
        radius = float(self.radius)
        if not math.isfinite(radius) or radius < 0:
            raise GraphValidationError(f"{where}: radius must be finite and >= 0, got {self.radius!r}")
        set_(self, "radius", radius)
        for name in ("centroid", "bbox_min", "bbox_max"):
            if not np.isfinite(getattr(self, name)).all():
                raise GraphValidationError(f"{where}: {name} contains NaN or infinity")
        members = np.asarray(self.members)
        if members.size and (members.min() < 0 or members.max() > np.iinfo(np.uint32).max):
            raise GraphValidationError(f"{where}: Gaussian ids must fit in uint32")
        members = _frozen(members, np.uint32, None, f"{where}: members").reshape(-1)
        if members.size > 1 and not (np.diff(members.astype(np.int64)) > 0).all():
            raise GraphValidationError(f"{where}: members must be sorted unique Gaussian ids")
        set_(self, "members", members)
        conf = np.ones(members.size, np.float32) if self.member_confidence is None else self.member_confidence
        conf = _frozen(conf, np.float32, (members.size,), f"{where}: member_confidence")
        if not ((conf >= 0) & (conf <= 1)).all():  # (NaN too)
            raise GraphValidationError(f"{where}: member_confidence must be in [0, 1]")
        set_(self, "member_confidence", conf)
        if members.size and self.n_gaussians == 0:
            set_(self, "n_gaussians", int(members.size))
        set_(self, "n_gaussians", int(self.n_gaussians))
        if members.size and members.size != self.n_gaussians:
            raise GraphValidationError(
                f"{where}: n_gaussians = {self.n_gaussians} but {members.size} member ids are given"
            )
        embeddings = {}
        for model, vec in dict(self.embeddings).items():
            arr = _frozen(vec, np.float32, None, f"{where}: embedding {model!r}")
            if arr.ndim != 1 or arr.size == 0:
                raise GraphValidationError(f"{where}: embedding {model!r} must be a 1-D vector, got shape {list(arr.shape)}")
            if not np.isfinite(arr).all():
                raise GraphValidationError(f"{where}: embedding {model!r} contains NaN or infinity")
            embeddings[str(model)] = arr
        set_(self, "embeddings", MappingProxyType(embeddings))
        try:
            views = tuple(v if isinstance(v, ViewRef) else ViewRef(*v) for v in self.best_views)
        except TypeError as exc:
            raise GraphValidationError(f"{where}: best_views must be ViewRef or (view, score[, name]) items ({exc})") from None
        except GraphValidationError as exc:
            raise GraphValidationError(f"{where}: {exc}") from None
        set_(self, "best_views", views)
        set_(self, "attrs", MappingProxyType(dict(self.attrs)))
        set_(self, "children", tuple(int(c) for c in self.children))

    def replace(self, **changes: Any) -> "Node":
        """A copy with some fields changed (children are recomputed by the graph)."""
        fields = {k: getattr(self, k) for k in self.__dataclass_fields__}
        fields.update(changes)
        return Node(**fields)


@dataclass(frozen=True, eq=True)
class Edge:
    src: int
    dst: int
    kind: EdgeKind
    attrs: Mapping[str, Any] = field(default_factory=dict, compare=False)
    type: str | None = None  # rel edges only: one of REL_TYPES

    def __post_init__(self) -> None:
        if self.kind not in EDGE_KINDS:
            raise GraphValidationError(f"edge {self.src}-{self.dst}: kind must be one of {EDGE_KINDS}, got {self.kind!r}")
        src, dst = int(self.src), int(self.dst)
        if src == dst:
            raise GraphValidationError(f"edge {src}-{dst} ({self.kind}) joins a node to itself")
        if (self.kind == "rel") != (self.type is not None) or (self.type is not None and self.type not in REL_TYPES):
            raise GraphValidationError(f"edge {src}-{dst} ({self.kind}): a rel edge needs a type in {REL_TYPES} "
                                       f"and other kinds none, got {self.type!r}")
        if (self.kind == "adj" or self.type == "beside") and src > dst:  # undirected: canonical order
            src, dst = dst, src
        object.__setattr__(self, "src", src)
        object.__setattr__(self, "dst", dst)
        object.__setattr__(self, "attrs", MappingProxyType(dict(self.attrs)))

    @property
    def key(self) -> tuple[int, int, str]:
        return (self.src, self.dst, self.kind)


def _csr(keys: np.ndarray, values: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Group `values` by row `keys` in 0..n-1: ``(offsets [n + 1], values sorted by key)``."""
    order = np.argsort(keys, kind="stable")
    counts = np.bincount(keys, minlength=n)
    return np.concatenate([[0], np.cumsum(counts)]).astype(np.int64), values[order]


@dataclass
class NodeTable:
    """All nodes of a graph as columns (row r describes node ``ids[r]``; ids ascending).

    This is the form the store reads and writes and large builders produce; `SceneGraph` keeps it
    and makes `Node` objects only when asked for one.
    """

    ids: np.ndarray  # [n] int64, ascending
    level: np.ndarray  # [n] int64
    parent: np.ndarray  # [n] int64 node id, -1 = none
    centroid: np.ndarray  # [n, 3] float64
    radius: np.ndarray  # [n] float64
    bbox_min: np.ndarray  # [n, 3] float64
    bbox_max: np.ndarray  # [n, 3] float64
    n_gaussians: np.ndarray  # [n] int64
    member_offsets: np.ndarray  # [n + 1] int64
    members: np.ndarray  # [total] uint32, sorted unique within each node
    embeddings: dict[str, tuple[np.ndarray, np.ndarray]]  # model id -> (node ids [m] ascending, [m, d] float32)
    view_offsets: np.ndarray  # [n + 1] int64
    view_ids: np.ndarray  # [total] int64
    view_scores: np.ndarray  # [total] float64
    view_names: list[str]  # [total]
    label: list[str | None]  # [n]
    caption: list[str | None]  # [n]
    score: np.ndarray  # [n] float64, NaN = none
    attrs: list[dict]  # [n]
    member_confidence: np.ndarray | None = None  # [total] float32 in [0, 1], beside members; None = all 1

    def __len__(self) -> int:
        return len(self.ids)

    @classmethod
    def from_nodes(cls, nodes: Iterable[Node]) -> "NodeTable":
        nodes = sorted(nodes, key=lambda n: n.id)
        n = len(nodes)
        ids = np.fromiter((x.id for x in nodes), np.int64, n)
        if n > 1 and (np.diff(ids) == 0).any():
            raise GraphValidationError(f"duplicate node id {int(ids[1:][np.diff(ids) == 0][0])}")
        models: dict[str, list[Node]] = {}
        for x in nodes:
            for model in x.embeddings:
                models.setdefault(model, []).append(x)
        embeddings = {}
        for model, having in models.items():
            dims = {x.embeddings[model].shape[0] for x in having}
            if len(dims) > 1:
                d0 = having[0].embeddings[model].shape[0]
                bad = next(x for x in having if x.embeddings[model].shape[0] != d0)
                raise GraphValidationError(
                    f"node {bad.id}: embedding {model!r} has {bad.embeddings[model].shape[0]} dimensions, "
                    f"but node {having[0].id} has {d0}"
                )
            embeddings[model] = (
                np.fromiter((x.id for x in having), np.int64, len(having)),
                np.stack([x.embeddings[model] for x in having]).astype(np.float32),
            )
        views = [v for x in nodes for v in x.best_views]
        return cls(
            ids=ids,
            level=np.fromiter((x.level for x in nodes), np.int64, n),
            parent=np.fromiter((-1 if x.parent is None else x.parent for x in nodes), np.int64, n),
            centroid=np.array([x.centroid for x in nodes], np.float64).reshape(n, 3),
            radius=np.fromiter((x.radius for x in nodes), np.float64, n),
            bbox_min=np.array([x.bbox_min for x in nodes], np.float64).reshape(n, 3),
            bbox_max=np.array([x.bbox_max for x in nodes], np.float64).reshape(n, 3),
            n_gaussians=np.fromiter((x.n_gaussians for x in nodes), np.int64, n),
            member_offsets=np.concatenate([[0], np.cumsum([x.members.size for x in nodes])]).astype(np.int64),
            members=np.concatenate([x.members for x in nodes]).astype(np.uint32) if n else np.zeros(0, np.uint32),
            member_confidence=(np.concatenate([x.member_confidence for x in nodes]).astype(np.float32) if n
                               else np.zeros(0, np.float32)),
            embeddings=embeddings,
            view_offsets=np.concatenate([[0], np.cumsum([len(x.best_views) for x in nodes])]).astype(np.int64),
            view_ids=np.array([v.view for v in views], np.int64),
            view_scores=np.array([v.score for v in views], np.float64),
            view_names=[v.name for v in views],
            label=[x.label for x in nodes],
            caption=[x.caption for x in nodes],
            score=np.array([np.nan if x.score is None else x.score for x in nodes], np.float64),
            attrs=[dict(x.attrs) for x in nodes],
        )


def _check_columns(t: NodeTable) -> None:
    """Shapes, dtypes-by-value and per-node invariants of a `NodeTable` (vectorised)."""
    n = len(t.ids)
    shapes = {"level": (n,), "parent": (n,), "centroid": (n, 3), "radius": (n,), "bbox_min": (n, 3),
              "bbox_max": (n, 3), "n_gaussians": (n,), "member_offsets": (n + 1,), "view_offsets": (n + 1,),
              "score": (n,)}
    for name, shape in shapes.items():
        if np.shape(getattr(t, name)) != shape:
            raise GraphValidationError(f"node table column {name} has shape {list(np.shape(getattr(t, name)))}, "
                                       f"expected {list(shape)} for {n} nodes")
    for name in ("label", "caption", "attrs"):
        if len(getattr(t, name)) != n:
            raise GraphValidationError(f"node table column {name} has {len(getattr(t, name))} entries for {n} nodes")
    for name, offsets, total in (("members", t.member_offsets, len(t.members)),
                                 ("best views", t.view_offsets, len(t.view_ids))):
        if n and (offsets[0] != 0 or offsets[-1] != total or (np.diff(offsets) < 0).any()):
            raise GraphValidationError(f"node table {name} offsets do not partition the {total} entries")
    if t.member_confidence is None:
        t.member_confidence = np.ones(len(t.members), np.float32)
    if np.shape(t.member_confidence) != (len(t.members),):
        raise GraphValidationError(f"node table column member_confidence has shape {list(np.shape(t.member_confidence))}, "
                                   f"expected [{len(t.members)}] (one per member)")
    conf = np.asarray(t.member_confidence)
    if not ((conf >= 0) & (conf <= 1)).all():  # (NaN too)
        r = int(np.searchsorted(t.member_offsets, np.argmax(~((conf >= 0) & (conf <= 1))), side="right") - 1)
        raise GraphValidationError(f"node {int(t.ids[r])}: member_confidence must be in [0, 1]")
    if not (len(t.view_ids) == len(t.view_scores) == len(t.view_names)):
        raise GraphValidationError("node table best-view columns (ids, scores, names) differ in length")
    bad = np.flatnonzero(~np.isfinite(t.radius) | (t.radius < 0) | ~np.isfinite(t.centroid).all(1)
                         | ~np.isfinite(t.bbox_min).all(1) | ~np.isfinite(t.bbox_max).all(1))
    if len(bad):
        raise GraphValidationError(f"node {int(t.ids[bad[0]])}: centroid, radius and bbox must be finite (radius >= 0)")
    if (t.n_gaussians < 0).any():
        raise GraphValidationError(f"node {int(t.ids[np.argmax(t.n_gaussians < 0)])}: n_gaussians must be >= 0")
    counts = np.diff(t.member_offsets)
    bad = np.flatnonzero((counts > 0) & (counts != t.n_gaussians))
    if len(bad):
        raise GraphValidationError(f"node {int(t.ids[bad[0]])}: n_gaussians = {int(t.n_gaussians[bad[0]])} but "
                                   f"{int(counts[bad[0]])} member ids are given")
    if len(t.members) > 1:
        members = np.asarray(t.members)
        step = members[1:] <= members[:-1]
        step[t.member_offsets[1:-1][(t.member_offsets[1:-1] > 0) & (t.member_offsets[1:-1] < len(t.members))] - 1] = False
        if step.any():
            r = int(np.searchsorted(t.member_offsets, np.argmax(step), side="right") - 1)
            raise GraphValidationError(f"node {int(t.ids[r])}: members must be sorted unique Gaussian ids")
    if len(t.view_ids) and (np.asarray(t.view_ids) < 0).any():
        raise GraphValidationError("best view indexes must be >= 0")
    for model, (eids, _) in t.embeddings.items():
        eids = np.asarray(eids)
        if len(eids) > 1 and (np.diff(eids) <= 0).any():
            raise GraphValidationError(f"embedding {model!r}: node ids must be unique and ascending")


class SceneGraph:
    """An immutable, validated scene graph: nodes by id and level, hier and adj edges.

    Build one from `Node` objects (``SceneGraph(nodes, edges)``) or, for large graphs, from columns
    (``SceneGraph.from_table(table, adj)``); both validate the same invariants, the second vectorised.
    """

    def __init__(
        self,
        nodes: Iterable[Node],
        edges: Iterable[Edge] = (),
        *,
        embedding_dims: Mapping[str, int] | None = None,
        attrs: Mapping[str, Any] | None = None,
    ) -> None:
        nodes = list(nodes)
        table = NodeTable.from_nodes(nodes)
        given_children = {n.id: tuple(sorted(n.children)) for n in nodes if n.children}
        adj, rel, edge_attrs, hier_given = [], [], {}, []
        for e in edges:
            if e.kind == "hier":
                hier_given.append(e)
            elif e.kind == "rel":
                rel.append((e.src, e.dst, e.type))
            else:
                adj.append((e.src, e.dst))
            if e.attrs:
                edge_attrs[e.key] = dict(e.attrs)
        rel_pairs = np.array([r[:2] for r in rel], np.int64).reshape(-1, 2)
        self._init(table, np.array(adj, np.int64).reshape(-1, 2), edge_attrs, embedding_dims, attrs,
                   (rel_pairs, [r[2] for r in rel]))
        for e in hier_given:
            if self._parent_of(e.dst) != e.src:
                raise GraphValidationError(
                    f"hier edge {e.src}->{e.dst} disagrees with the hierarchy: node {e.dst} has parent "
                    f"{self._parent_of(e.dst)}"
                )
        for nid, kids in given_children.items():
            if kids != self.node(nid).children:
                raise GraphValidationError(
                    f"node {nid}: children {list(kids)} disagree with the parents of the other nodes, "
                    f"which give {list(self.node(nid).children)}"
                )

    @classmethod
    def from_table(
        cls,
        table: NodeTable,
        adj: np.ndarray,  # [E, 2] int64 node ids
        *,
        edge_attrs: Mapping[tuple[int, int, str], Mapping[str, Any]] | None = None,
        embedding_dims: Mapping[str, int] | None = None,
        attrs: Mapping[str, Any] | None = None,
        rel: tuple[np.ndarray, Sequence[str]] | None = None,  # ([E, 2] int64 node ids src, dst; [E] types)
    ) -> "SceneGraph":
        self = cls.__new__(cls)
        self._init(table, np.asarray(adj, np.int64).reshape(-1, 2), dict(edge_attrs or {}), embedding_dims, attrs,
                   rel)
        return self

    # -- construction and validation ---------------------------------------------------------------
    def _init(self, t: NodeTable, adj: np.ndarray, edge_attrs, embedding_dims, attrs, rel=None) -> None:
        n = len(t.ids)
        _check_columns(t)
        if n > 1 and not (np.diff(t.ids) > 0).all():
            dup = t.ids[1:][np.diff(t.ids) <= 0]
            raise GraphValidationError(f"node ids must be unique and ascending; found {int(dup[0])} out of order or twice")
        if n and t.ids[0] < 0:
            raise GraphValidationError(f"node ids must be non-negative, got {int(t.ids[0])}")
        self._t = t
        # parents -> rows
        has_parent = t.parent >= 0
        prow = np.full(n, -1, np.int64)
        if has_parent.any():
            pos = self._rows(t.parent[has_parent], check=False)
            bad = pos < 0
            if bad.any():
                child = t.ids[has_parent][bad][0]
                raise GraphValidationError(f"node {int(child)} names parent {int(t.parent[has_parent][bad][0])}, which does not exist")
            prow[has_parent] = pos
        self._prow = prow
        wrong = has_parent & (t.level[np.maximum(prow, 0)] >= t.level)
        if wrong.any():
            self._raise_cycle_or_level(np.flatnonzero(wrong)[0])
        if (t.level < 1).any():
            r = int(np.flatnonzero(t.level < 1)[0])
            raise GraphValidationError(f"node {int(t.ids[r])}: level must be >= 1, got {int(t.level[r])}")
        # children CSR (rows)
        kids = np.flatnonzero(has_parent)
        self._child_off, self._child_rows = _csr(prow[kids], kids, n)
        # adjacency
        if len(adj):
            a, b = np.minimum(adj[:, 0], adj[:, 1]), np.maximum(adj[:, 0], adj[:, 1])
            if (a == b).any():
                raise GraphValidationError(f"adj edge {int(a[a == b][0])}-{int(a[a == b][0])} joins a node to itself")
            ra, rb = self._rows(a, check=False), self._rows(b, check=False)
            missing = (ra < 0) | (rb < 0)
            if missing.any():
                i = int(np.flatnonzero(missing)[0])
                end = int(a[i]) if ra[i] < 0 else int(b[i])
                raise GraphValidationError(f"adj edge {int(a[i])}-{int(b[i])} names node {end}, which does not exist")
            code = np.sort(ra * max(n, 1) + rb)  # rows ascending, duplicates dropped below
            code = code[np.concatenate([[True], code[1:] != code[:-1]])]
            pairs = np.stack([code // max(n, 1), code % max(n, 1)], 1)
            anc = self._ancestor_pairs(pairs)
            if anc.any():
                i = int(np.flatnonzero(anc)[0])
                raise GraphValidationError(
                    f"adj edge {int(t.ids[pairs[i, 0]])}-{int(t.ids[pairs[i, 1]])} joins an ancestor and its "
                    "descendant (Supp A.3 keeps only the hier relation)"
                )
        else:
            pairs = np.zeros((0, 2), np.int64)
        self._adj_pairs = pairs  # [E, 2] rows, src row < dst row
        both = np.concatenate([pairs, pairs[:, ::-1]])
        self._adj_off, self._adj_rows = _csr(both[:, 0], both[:, 1], n)
        self._init_rel(rel)
        # embeddings
        dims = dict(embedding_dims or {})
        for model, (eids, mat) in t.embeddings.items():
            mat = np.asarray(mat)
            if mat.ndim != 2 or mat.shape[0] != len(eids):
                raise GraphValidationError(f"embedding {model!r}: {len(eids)} node ids but matrix of shape {list(mat.shape)}")
            if model in dims and dims[model] != mat.shape[1]:
                raise GraphValidationError(
                    f"embedding {model!r} has {mat.shape[1]} dimensions, but {dims[model]} are required"
                )
            if self._rows(eids, check=False).min(initial=0) < 0:
                raise GraphValidationError(f"embedding {model!r} names nodes that do not exist")
            if not np.isfinite(mat).all():
                r = int(np.flatnonzero(~np.isfinite(mat).all(1))[0])
                raise GraphValidationError(f"node {int(eids[r])}: embedding {model!r} contains NaN or infinity")
            dims[model] = int(mat.shape[1])
        self._dims = MappingProxyType(dims)
        self._edge_attrs = {}
        if edge_attrs:
            adj_codes = set((pairs[:, 0] * max(n, 1) + pairs[:, 1]).tolist())
            rel_codes = set((self._rel_pairs[:, 0] * max(n, 1) + self._rel_pairs[:, 1]).tolist())
            for key, value in edge_attrs.items():
                src, dst, kind = key
                if kind == "adj":
                    src, dst = min(src, dst), max(src, dst)
                    r = self._rows([src, dst], check=False)
                    ok = (r >= 0).all() and int(r[0] * max(n, 1) + r[1]) in adj_codes
                elif kind == "rel":
                    r = self._rows([src, dst], check=False)
                    ok = (r >= 0).all() and int(r[0] * max(n, 1) + r[1]) in rel_codes
                else:
                    r = self._rows([dst], check=False)
                    ok = kind == "hier" and r[0] >= 0 and t.parent[r[0]] == src
                if not ok:
                    raise GraphValidationError(f"attributes are given for edge {src}-{dst} ({kind}), which is not in the graph")
                self._edge_attrs[(int(src), int(dst), kind)] = MappingProxyType(dict(value))
        self._attrs = MappingProxyType(dict(attrs or {}))
        order = np.argsort(t.level, kind="stable")
        lv, starts = np.unique(t.level[order], return_index=True)
        self._level_rows = {int(l): order[s:e] for l, s, e in zip(lv, starts, list(starts[1:]) + [n])}
        self._cache: dict[int, Node] = {}
        self._edges: tuple[Edge, ...] | None = None

    def _init_rel(self, rel) -> None:
        """The rel edges: ``_rel_pairs [E, 2]`` rows (src, dst), ``_rel_types [E]`` codes into
        REL_TYPES, and CSRs by source and by destination row."""
        t, n = self._t, len(self._t.ids)
        pairs_ids, types = (np.zeros((0, 2), np.int64), []) if rel is None else rel
        pairs_ids = np.asarray(pairs_ids, np.int64).reshape(-1, 2)
        types = list(types)
        if len(types) != len(pairs_ids):
            raise GraphValidationError(f"{len(pairs_ids)} rel edges but {len(types)} rel types")
        bad = [x for x in types if x not in REL_TYPES]
        if bad:
            raise GraphValidationError(f"rel edge type must be one of {REL_TYPES}, got {bad[0]!r}")
        codes = np.array([REL_TYPES.index(x) for x in types], np.int64)
        if len(pairs_ids):
            beside = codes == REL_TYPES.index("beside")
            pairs_ids = np.where(beside[:, None], np.sort(pairs_ids, axis=1), pairs_ids)
            if (pairs_ids[:, 0] == pairs_ids[:, 1]).any():
                i = int(np.flatnonzero(pairs_ids[:, 0] == pairs_ids[:, 1])[0])
                raise GraphValidationError(f"rel edge {int(pairs_ids[i, 0])}-{int(pairs_ids[i, 1])} joins a node to itself")
            rows = self._rows(pairs_ids, check=False)
            if (rows < 0).any():
                i = int(np.flatnonzero((rows < 0).any(1))[0])
                raise GraphValidationError(f"rel edge {int(pairs_ids[i, 0])}-{int(pairs_ids[i, 1])} names a node that does not exist")
            code = rows[:, 0] * max(n, 1) + rows[:, 1]
            order = np.argsort(code, kind="stable")
            rows, codes, code = rows[order], codes[order], code[order]
            if (code[1:] == code[:-1]).any():
                i = int(np.flatnonzero(code[1:] == code[:-1])[0])
                raise GraphValidationError(f"rel edge {int(t.ids[rows[i, 0]])}->{int(t.ids[rows[i, 1]])} is given twice: "
                                           "an ordered pair has at most one rel type")
            anc = self._ancestor_pairs(rows)
            if anc.any():
                i = int(np.flatnonzero(anc)[0])
                raise GraphValidationError(f"rel edge {int(t.ids[rows[i, 0]])}-{int(t.ids[rows[i, 1]])} joins an ancestor "
                                           "and its descendant (their relation is the hierarchy)")
        else:
            rows = np.zeros((0, 2), np.int64)
        self._rel_pairs, self._rel_types = rows, codes
        self._rel_out = _csr(rows[:, 0], np.arange(len(rows)), n)  # by source row: edge numbers
        self._rel_in = _csr(rows[:, 1], np.arange(len(rows)), n)  # by destination row

    def _raise_cycle_or_level(self, r: int) -> None:
        t, prow = self._t, self._prow
        path = [r]
        cur = prow[r]
        while cur >= 0 and len(path) <= len(t.ids):
            if cur in path:
                cycle = [int(t.ids[x]) for x in path[path.index(cur):]] + [int(t.ids[cur])]
                raise GraphValidationError(f"the hierarchy has a cycle: {' -> '.join(map(str, cycle))}")
            path.append(cur)
            cur = prow[cur]
        p = prow[r]
        raise GraphValidationError(
            f"node {int(t.ids[r])} (level {int(t.level[r])}) is not below its parent {int(t.ids[p])} "
            f"(level {int(t.level[p])}): a child's level must be greater than its parent's"
        )

    def _ancestor_pairs(self, pairs: np.ndarray) -> np.ndarray:
        """``[E]`` bool: is one end of each row pair an ancestor of the other?"""
        lv = self._t.level
        hi = np.where(lv[pairs[:, 0]] > lv[pairs[:, 1]], pairs[:, 0], pairs[:, 1])  # the deeper end
        lo = np.where(lv[pairs[:, 0]] > lv[pairs[:, 1]], pairs[:, 1], pairs[:, 0])
        found = np.zeros(len(pairs), bool)
        cur = hi.copy()
        while True:
            live = cur >= 0
            if not live.any():
                return found
            cur = np.where(live, self._prow[np.maximum(cur, 0)], -1)
            found |= cur == lo

    def _rows(self, node_ids, check: bool = True) -> np.ndarray:
        ids = self._t.ids
        q = np.asarray(node_ids, dtype=np.int64)
        if len(ids) and ids[0] == 0 and ids[-1] == len(ids) - 1:  # ids 0..n-1 (ascending, unique): rows = ids
            ok = (q >= 0) & (q < len(ids))
            pos = np.where(ok, q, 0)
        else:
            pos = np.minimum(np.searchsorted(ids, q), max(len(ids) - 1, 0))
            ok = (ids[pos] == q) if len(ids) else np.zeros(q.shape, bool)
        if check and not ok.all():
            bad = q[~ok].reshape(-1)[0]
            raise NodeNotFound(f"node {int(bad)} is not in the graph ({len(ids)} nodes)")
        return np.where(ok, pos, -1)

    def _parent_of(self, node_id: int) -> int | None:
        p = self._t.parent[self._rows([node_id])[0]]
        return None if p < 0 else int(p)

    # -- lookups -----------------------------------------------------------------------------------
    @property
    def table(self) -> NodeTable:
        return self._t

    def __len__(self) -> int:
        return len(self._t.ids)

    def __contains__(self, node_id: object) -> bool:
        try:
            return bool(self._rows([node_id], check=False)[0] >= 0)
        except (TypeError, ValueError, OverflowError):  # not an id, or beyond int64
            return False

    def __iter__(self):
        return (self.node(int(i)) for i in self._t.ids)

    @property
    def ids(self) -> np.ndarray:  # [n] int64 ascending
        return self._t.ids

    @property
    def nodes(self) -> Mapping[int, Node]:
        return {int(i): self.node(int(i)) for i in self._t.ids}

    @property
    def edges(self) -> tuple[Edge, ...]:
        """hier edges (parent -> child, by child id) then adj edges (src < dst, sorted)."""
        if self._edges is None:
            t = self._t
            kids = np.flatnonzero(t.parent >= 0)
            hier = [Edge(int(t.parent[r]), int(t.ids[r]), "hier",
                         self._edge_attrs.get((int(t.parent[r]), int(t.ids[r]), "hier"), {})) for r in kids]
            src, dst = t.ids[self._adj_pairs[:, 0]], t.ids[self._adj_pairs[:, 1]]
            adj = [Edge(int(a), int(b), "adj", self._edge_attrs.get((int(a), int(b), "adj"), {}))
                   for a, b in zip(src, dst)]
            rel_ids, rel_types = self.relations()
            rel = [Edge(int(a), int(b), "rel", self._edge_attrs.get((int(a), int(b), "rel"), {}), ty)
                   for (a, b), ty in zip(rel_ids.tolist(), rel_types)]
            self._edges = tuple(hier) + tuple(adj) + tuple(rel)
        return self._edges

    def adjacency(self) -> np.ndarray:
        """``[E, 2]`` int64 node ids of the adj edges, src < dst."""
        return self._t.ids[self._adj_pairs]

    def relations(self) -> tuple[np.ndarray, tuple[str, ...]]:
        """The rel edges: ``(node ids [E, 2] int64 (src, dst), types [E])``, sorted by (src, dst) row."""
        return self._t.ids[self._rel_pairs], tuple(REL_TYPES[c] for c in self._rel_types.tolist())

    def related(self, node_id: int, types: Iterable[str], side: Literal["src", "dst", "any"]) -> tuple[int, ...]:
        """The other ends of the node's rel edges of `types`, taken from `side`: ``"src"`` -> the nodes
        that are (on / above / inside / beside) this one, ``"dst"`` -> those this one is (on, ...),
        ``"any"`` -> both."""
        wanted = [REL_TYPES.index(x) for x in types if x in REL_TYPES]
        if len(wanted) != len(tuple(types)) or side not in ("src", "dst", "any"):
            raise GraphValidationError(f"rel types must be in {REL_TYPES} and side src, dst or any, got {types!r}, {side!r}")
        r = int(self._rows([node_id])[0])
        found: list[np.ndarray] = []
        if side in ("src", "any"):  # edges into this node: their sources
            off, e = self._rel_in
            e = e[off[r]:off[r + 1]]
            found.append(self._rel_pairs[e[np.isin(self._rel_types[e], wanted)], 0])
        if side in ("dst", "any"):
            off, e = self._rel_out
            e = e[off[r]:off[r + 1]]
            found.append(self._rel_pairs[e[np.isin(self._rel_types[e], wanted)], 1])
        return tuple(int(i) for i in self._t.ids[np.concatenate(found)])

    @property
    def edge_attributes(self) -> Mapping[tuple[int, int, str], Mapping[str, Any]]:
        """``(src, dst, kind) -> attributes`` of the edges that have any."""
        return MappingProxyType(self._edge_attrs)

    def rows(self, node_ids) -> np.ndarray:
        """Rows of `table` holding the given node ids (`NodeNotFound` for an unknown id)."""
        return self._rows(node_ids)

    def edge_attrs(self, src: int, dst: int, kind: EdgeKind) -> Mapping[str, Any]:
        key = (min(src, dst), max(src, dst), kind) if kind == "adj" else (src, dst, kind)
        if kind == "rel" and key not in self._edge_attrs:  # a beside edge is stored with src < dst
            key = (min(src, dst), max(src, dst), kind)
        return self._edge_attrs.get(key, MappingProxyType({}))

    @property
    def attrs(self) -> Mapping[str, Any]:
        return self._attrs

    @property
    def embedding_dims(self) -> Mapping[str, int]:
        """Model id -> embedding dimension, for every model any node is embedded with."""
        return self._dims

    @property
    def levels(self) -> list[int]:
        return sorted(self._level_rows)

    def level_of(self, node_ids) -> np.ndarray:
        """``[m]`` int64 levels of the given node ids."""
        return self._t.level[self._rows(node_ids)]

    def node(self, node_id: int) -> Node:
        node_id = int(node_id)
        cached = self._cache.get(node_id)
        if cached is not None:
            return cached
        r = int(self._rows([node_id])[0])
        t = self._t
        vo, mo = t.view_offsets, t.member_offsets
        emb = {}
        for model, (eids, mat) in t.embeddings.items():
            k = np.searchsorted(eids, node_id)
            if k < len(eids) and eids[k] == node_id:
                emb[model] = mat[k]
        ch = t.ids[self._child_off_rows(r)]
        score = t.score[r]
        node = Node.__new__(Node)
        for name, value in (
            ("id", node_id), ("level", int(t.level[r])),
            ("parent", None if t.parent[r] < 0 else int(t.parent[r])),
            ("centroid", _frozen(t.centroid[r], np.float64, (3,), "")), ("radius", float(t.radius[r])),
            ("bbox_min", _frozen(t.bbox_min[r], np.float64, (3,), "")),
            ("bbox_max", _frozen(t.bbox_max[r], np.float64, (3,), "")),
            ("n_gaussians", int(t.n_gaussians[r])),
            ("members", _frozen(t.members[mo[r]:mo[r + 1]], np.uint32, None, "")),
            ("member_confidence", _frozen(t.member_confidence[mo[r]:mo[r + 1]], np.float32, None, "")),
            ("embeddings", MappingProxyType({k: _frozen(v, np.float32, None, "") for k, v in emb.items()})),
            ("best_views", tuple(ViewRef(int(t.view_ids[k]), float(t.view_scores[k]), t.view_names[k])
                                 for k in range(vo[r], vo[r + 1]))),
            ("label", t.label[r]), ("caption", t.caption[r]),
            ("score", None if np.isnan(score) else float(score)),
            ("attrs", MappingProxyType(dict(t.attrs[r]))), ("children", tuple(int(c) for c in ch)),
        ):
            object.__setattr__(node, name, value)
        self._cache[node_id] = node
        return node

    def _child_off_rows(self, r: int) -> np.ndarray:
        return self._child_rows[self._child_off[r]:self._child_off[r + 1]]

    def at_level(self, level: int) -> list[Node]:
        return [self.node(int(i)) for i in self.ids_at_level(level)]

    def ids_at_level(self, level: int) -> np.ndarray:
        rows = self._level_rows.get(int(level))
        return self._t.ids[np.sort(rows)] if rows is not None else np.zeros(0, np.int64)

    def roots(self) -> list[Node]:
        return [self.node(int(i)) for i in self._t.ids[self._t.parent < 0]]

    def edges_of(self, kind: EdgeKind) -> list[Edge]:
        return [e for e in self.edges if e.kind == kind]

    def neighbours(self, node_id: int, kind: EdgeKind | None = None) -> tuple[int, ...]:
        """Ids joined to `node_id` by `kind` edges (hier: parent, then children), or by any edge."""
        if kind not in (None, *EDGE_KINDS):
            raise GraphValidationError(f"edge kind must be one of {EDGE_KINDS}, got {kind!r}")
        r = int(self._rows([node_id])[0])
        rows: list[np.ndarray] = []
        if kind in (None, "hier"):
            p = self._prow[r]
            rows += [np.array([p] if p >= 0 else [], np.int64), self._child_off_rows(r)]
        if kind in (None, "adj"):
            rows.append(self._adj_rows[self._adj_off[r]:self._adj_off[r + 1]])
        if kind == "rel":
            return self.related(node_id, REL_TYPES, "any")
        return tuple(int(i) for i in self._t.ids[np.concatenate(rows)])

    def ancestors(self, node_id: int) -> list[int]:
        """Parent, grandparent, ... up to the root of the node's tree."""
        out = []
        r = self._prow[self._rows([node_id])[0]]
        while r >= 0:
            out.append(int(self._t.ids[r]))
            r = self._prow[r]
        return out

    def descendants(self, node_id: int, depth: int | None = None) -> list[int]:
        """Children, grandchildren, ... breadth first, at most `depth` hops down (None: all)."""
        out: list[int] = []
        frontier = self._child_off_rows(int(self._rows([node_id])[0]))
        hops = 1
        while len(frontier) and (depth is None or hops <= depth):
            out += [int(i) for i in self._t.ids[frontier]]
            frontier = np.concatenate([self._child_off_rows(int(f)) for f in frontier])
            hops += 1
        return out

    def embedding_matrix(self, model_id: str, levels: Iterable[int] | None = None) -> tuple[np.ndarray, np.ndarray]:
        """``(ids [n] int64, vectors [n, d] float32)`` of the nodes embedded with `model_id`, in id order,
        restricted to `levels` when given."""
        if model_id not in self._t.embeddings:
            return np.zeros(0, np.int64), np.zeros((0, self._dims.get(model_id, 0)), np.float32)
        ids, mat = self._t.embeddings[model_id]
        if levels is None:
            return ids, mat
        keep = np.isin(self._t.level[self._rows(ids)], list(levels))
        return ids[keep], mat[keep]

    def subgraph(self, node_ids: Iterable[int]) -> "SceneGraph":
        """The graph induced by `node_ids`; a node whose parent is left out becomes a root."""
        keep_ids = np.unique(np.fromiter((int(i) for i in node_ids), np.int64))
        rows = self._rows(keep_ids)
        t = self._t
        parent = t.parent[rows].copy()
        parent[~np.isin(parent, keep_ids)] = -1
        sub_members = [t.members[t.member_offsets[r]:t.member_offsets[r + 1]] for r in rows]
        sub_views = [np.arange(t.view_offsets[r], t.view_offsets[r + 1]) for r in rows]
        vsel = np.concatenate(sub_views) if len(rows) else np.zeros(0, np.int64)
        emb = {}
        for model, (eids, mat) in t.embeddings.items():
            m = np.isin(eids, keep_ids)
            emb[model] = (eids[m], mat[m])
        table = NodeTable(
            ids=keep_ids, level=t.level[rows], parent=parent, centroid=t.centroid[rows], radius=t.radius[rows],
            bbox_min=t.bbox_min[rows], bbox_max=t.bbox_max[rows], n_gaussians=t.n_gaussians[rows],
            member_offsets=np.concatenate([[0], np.cumsum([len(m) for m in sub_members])]).astype(np.int64),
            members=np.concatenate(sub_members) if sub_members else np.zeros(0, np.uint32),
            member_confidence=(np.concatenate([t.member_confidence[t.member_offsets[r]:t.member_offsets[r + 1]]
                                               for r in rows]) if len(rows) else None),
            embeddings=emb,
            view_offsets=np.concatenate([[0], np.cumsum([len(v) for v in sub_views])]).astype(np.int64),
            view_ids=t.view_ids[vsel], view_scores=t.view_scores[vsel], view_names=[t.view_names[k] for k in vsel],
            label=[t.label[r] for r in rows], caption=[t.caption[r] for r in rows], score=t.score[rows],
            attrs=[t.attrs[r] for r in rows],
        )
        adj = self.adjacency()
        adj = adj[np.isin(adj[:, 0], keep_ids) & np.isin(adj[:, 1], keep_ids)]
        kept = set(keep_ids.tolist())
        attrs = {k: v for k, v in self._edge_attrs.items() if k[0] in kept and k[1] in kept}
        rel_ids, rel_types = self.relations()
        inside = np.isin(rel_ids, keep_ids).all(1)
        rel = (rel_ids[inside], [ty for ty, ok in zip(rel_types, inside) if ok])
        return SceneGraph.from_table(table, adj, edge_attrs=attrs, embedding_dims=dict(self._dims), attrs=self._attrs,
                                     rel=rel)

    def stats(self) -> dict[str, Any]:
        return {
            "n_nodes": len(self),
            "n_edges": {"hier": int((self._t.parent >= 0).sum()), "adj": int(len(self._adj_pairs)),
                        "rel": int(len(self._rel_pairs))},
            "levels": {str(level): int(len(rows)) for level, rows in sorted(self._level_rows.items())},
            "depth": max(self._level_rows) if self._level_rows else 0,
            "embedding_dims": dict(self._dims),
            **({"coverage": dict(self._attrs["coverage"])} if isinstance(self._attrs.get("coverage"), Mapping) else {}),
        }

    def query(self, q: Any, **options: Any) -> Any:
        """Answer a text, `Chain` or vector query on this graph: `lego_graph.query.query` (the
        options are its keywords; imported on call, so the model does not load the query engine)."""
        from lego_graph.query import query

        return query(self, q, **options)

    # -- networkx ----------------------------------------------------------------------------------
    def to_networkx(self):
        """A `networkx.DiGraph`: node attributes are the Node fields (arrays as lists, embeddings as
        lists keyed by model id); hier edges parent -> child, adj edges once (src < dst); every edge
        has a ``kind`` attribute. Graph attributes hold ``attrs``, ``embedding_dims`` and ``rel`` (the
        rel edges as ``[src, dst, type, attrs]``: a DiGraph holds one edge per ordered pair)."""
        import networkx as nx

        g = nx.DiGraph(attrs=dict(self._attrs), embedding_dims=dict(self._dims))
        for n in self:
            g.add_node(
                n.id, level=n.level, parent=n.parent, centroid=n.centroid.tolist(), radius=n.radius,
                bbox_min=n.bbox_min.tolist(), bbox_max=n.bbox_max.tolist(), n_gaussians=n.n_gaussians,
                members=n.members.tolist(), member_confidence=n.member_confidence.tolist(),
                embeddings={k: v.tolist() for k, v in n.embeddings.items()}, best_views=[[v.view, v.score, v.name] for v in n.best_views], label=n.label,
                caption=n.caption, score=n.score, attrs=dict(n.attrs),
            )
        for e in self.edges:
            if e.kind != "rel":
                g.add_edge(e.src, e.dst, kind=e.kind, **dict(e.attrs))
        rel_ids, rel_types = self.relations()  # a DiGraph holds one edge per ordered pair: rel edges apart
        g.graph["rel"] = [[a, b, ty, dict(self.edge_attrs(a, b, "rel"))] for (a, b), ty in zip(rel_ids.tolist(), rel_types)]
        return g

    @classmethod
    def from_networkx(cls, g) -> "SceneGraph":
        """The inverse of `to_networkx`; a node's parent comes from its ``parent`` attribute, or else
        from an incoming ``kind='hier'`` edge."""
        parents = {v: u for u, v, k in g.edges(data="kind") if k == "hier"}
        nodes = []
        for nid, data in g.nodes(data=True):
            if "level" not in data:
                raise GraphValidationError(f"networkx node {nid!r} has no 'level' attribute")
            nodes.append(Node(
                id=nid, level=data["level"], parent=data.get("parent", parents.get(nid)),
                centroid=data.get("centroid", (0, 0, 0)), radius=data.get("radius", 0.0),
                bbox_min=data.get("bbox_min", (0, 0, 0)), bbox_max=data.get("bbox_max", (0, 0, 0)),
                n_gaussians=data.get("n_gaussians", 0), members=data.get("members", ()),
                member_confidence=data.get("member_confidence"), embeddings=data.get("embeddings", {}),
                best_views=tuple(ViewRef(int(v), float(s), str(nm)) for v, s, nm in data.get("best_views", ())),
                label=data.get("label"), caption=data.get("caption"), score=data.get("score"),
                attrs=data.get("attrs", {}),
            ))
        edges = []
        for u, v, d in g.edges(data=True):
            if "kind" not in d:
                raise GraphValidationError(f"networkx edge {u!r}-{v!r} has no 'kind' attribute")
            edges.append(Edge(u, v, d["kind"], {k: x for k, x in d.items() if k != "kind"}))
        edges += [Edge(a, b, "rel", attrs, ty) for a, b, ty, attrs in g.graph.get("rel", ())]
        return cls(nodes, edges, embedding_dims=g.graph.get("embedding_dims"), attrs=g.graph.get("attrs"))
