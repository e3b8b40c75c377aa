"""A small hand-built scene graph and full equality checks of two graphs, for the lego_graph and
lego-query tests (importable as `graph_helpers`: pytest puts tests/ on sys.path).

The graph (levels 1 = coarsest; Gaussian ids in brackets)::

    0 table [0..9]                      1 box [10..19]          level 1
    ├── 2 top [0..5]                    └── 4 lid [10..12]      level 2
    └── 3 leg [6..9]
        └── 5 foot [8, 9]                                       level 3

    adj: 0-1 (attrs {"gap": 0.25}), 2-4, 3-4
"""

from __future__ import annotations

import numpy as np

from lego_graph.model import Edge, Node, SceneGraph, ViewRef

MODEL = "toy"
DIM = 4


def unit(*v: float) -> np.ndarray:
    a = np.asarray(v, np.float32)
    return a / np.linalg.norm(a)


def table_graph() -> SceneGraph:
    def members(lo: int, hi: int) -> np.ndarray:
        return np.arange(lo, hi + 1, dtype=np.uint32)

    nodes = [
        Node(0, 1, None, centroid=(0, 0, 0.5), radius=1.0, bbox_min=(-1, -1, 0), bbox_max=(1, 1, 1),
             members=members(0, 9), embeddings={MODEL: unit(1, 0, 0, 0)}, label="table", score=0.9,
             best_views=(ViewRef(0, 0.5, "a.png"), ViewRef(2, 0.25, "c.png")), attrs={"colour": "oak"}),
        Node(1, 1, None, centroid=(2, 0, 0.25), radius=0.5, bbox_min=(1.5, -0.5, 0), bbox_max=(2.5, 0.5, 0.5),
             members=members(10, 19), embeddings={MODEL: unit(0, 1, 0, 0)}, label="box", caption="a cardboard box"),
        Node(2, 2, 0, centroid=(0, 0, 1), radius=1.0, bbox_min=(-1, -1, 0.9), bbox_max=(1, 1, 1),
             members=members(0, 5), embeddings={MODEL: unit(1, 1, 0, 0)}, label="top"),
        Node(3, 2, 0, centroid=(0.8, 0, 0.4), radius=0.45, bbox_min=(0.7, -0.1, 0), bbox_max=(0.9, 0.1, 0.9),
             members=members(6, 9), embeddings={MODEL: unit(1, 0, 1, 0)}, label="leg"),
        Node(4, 2, 1, centroid=(2, 0, 0.5), radius=0.5, bbox_min=(1.5, -0.5, 0.45), bbox_max=(2.5, 0.5, 0.5),
             members=members(10, 12), embeddings={MODEL: unit(0, 1, 1, 0)}, label="lid"),
        Node(5, 3, 3, centroid=(0.8, 0, 0.05), radius=0.1, bbox_min=(0.7, -0.1, 0), bbox_max=(0.9, 0.1, 0.1),
             members=np.array([8, 9], np.uint32)),
    ]
    edges = [Edge(1, 0, "adj", {"gap": 0.25}), Edge(2, 4, "adj"), Edge(3, 4, "adj")]
    return SceneGraph(nodes, edges, attrs={"units": "m"})


def assert_same_graph(a: SceneGraph, b: SceneGraph) -> None:
    """Every column, edge, attribute and embedding of `a` and `b` is equal (NaN scores included)."""
    ta, tb = a.table, b.table
    for name in ("ids", "level", "parent", "centroid", "radius", "bbox_min", "bbox_max", "n_gaussians",
                 "member_offsets", "members", "member_confidence", "view_offsets", "view_ids", "view_scores", "score"):
        x, y = np.asarray(getattr(ta, name)), np.asarray(getattr(tb, name))
        assert x.shape == y.shape and np.array_equal(x, y, equal_nan=x.dtype.kind == "f"), name
    for name in ("view_names", "label", "caption", "attrs"):
        assert list(getattr(ta, name)) == list(getattr(tb, name)), name
    assert set(ta.embeddings) == set(tb.embeddings)
    for model, (ids, mat) in ta.embeddings.items():
        ids_b, mat_b = tb.embeddings[model]
        assert np.array_equal(ids, ids_b) and mat.dtype == mat_b.dtype and np.array_equal(mat, mat_b), model
    assert np.array_equal(a.adjacency(), b.adjacency())
    assert np.array_equal(a.relations()[0], b.relations()[0]) and a.relations()[1] == b.relations()[1]
    assert {k: dict(v) for k, v in a.edge_attributes.items()} == {k: dict(v) for k, v in b.edge_attributes.items()}
    assert dict(a.attrs) == dict(b.attrs)
    assert dict(a.embedding_dims) == dict(b.embedding_dims)


def graph_digest(g: SceneGraph) -> str:
    """A SHA-256 of everything `assert_same_graph` compares (for checks across processes)."""
    import hashlib
    import json

    t = g.table
    h = hashlib.sha256()
    for name in ("ids", "level", "parent", "centroid", "radius", "bbox_min", "bbox_max", "n_gaussians",
                 "member_offsets", "members", "member_confidence", "view_offsets", "view_ids", "view_scores", "score"):
        h.update(np.ascontiguousarray(getattr(t, name)).tobytes())
    for model, (ids, mat) in sorted(t.embeddings.items()):
        h.update(model.encode() + np.ascontiguousarray(ids).tobytes() + np.ascontiguousarray(mat).tobytes())
    h.update(np.ascontiguousarray(g.adjacency()).tobytes())
    h.update(json.dumps([t.view_names, t.label, t.caption, t.attrs, dict(g.attrs),
                         sorted([list(k), dict(v)] for k, v in g.edge_attributes.items())]).encode())
    return h.hexdigest()
