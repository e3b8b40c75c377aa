"""lego_graph.model: Node / Edge / ViewRef validation, SceneGraph invariants, lookups, subgraph, networkx."""

from __future__ import annotations

import networkx as nx
import numpy as np
import pytest
from graph_helpers import MODEL, assert_same_graph, table_graph, unit

from lego_graph.errors import GraphValidationError, NodeNotFound
from lego_graph.model import Edge, Node, NodeTable, SceneGraph, ViewRef


def n(id, level, parent=None, **kw):
    return Node(id, level, parent, **kw)


# -- Node, ViewRef, Edge ---------------------------------------------------------------------------
@pytest.mark.parametrize("kwargs, message", [
    ({"id": -1, "level": 1}, "node id must be a non-negative int"),
    ({"id": True, "level": 1}, "node id must be a non-negative int"),
    ({"id": 1.5, "level": 1}, "node id must be a non-negative int"),
    ({"id": 0, "level": 0}, "level must be an int >= 1"),
    ({"id": 0, "level": 1, "parent": -1}, "parent must be None or a node id"),
    ({"id": 0, "level": 1, "centroid": (0, 0)}, r"centroid must have shape \[3\], got \[2\]"),
    ({"id": 0, "level": 1, "bbox_min": (0, np.nan, 0)}, "bbox_min contains NaN"),
    ({"id": 0, "level": 1, "radius": -0.1}, "radius must be finite and >= 0"),
    ({"id": 0, "level": 1, "radius": np.inf}, "radius must be finite and >= 0"),
    ({"id": 0, "level": 1, "n_gaussians": -3}, "n_gaussians must be an int >= 0"),
    ({"id": 0, "level": 1, "members": [3, 1]}, "members must be sorted unique"),
    ({"id": 0, "level": 1, "members": [1, 1]}, "members must be sorted unique"),
    ({"id": 0, "level": 1, "members": [-1]}, "Gaussian ids must fit in uint32"),
    ({"id": 0, "level": 1, "members": [1, 2], "n_gaussians": 3}, "n_gaussians = 3 but 2 member ids"),
    ({"id": 0, "level": 1, "embeddings": {"m": np.zeros((2, 2))}}, "must be a 1-D vector"),
    ({"id": 0, "level": 1, "embeddings": {"m": []}}, "must be a 1-D vector"),
    ({"id": 0, "level": 1, "embeddings": {"m": [1.0, np.nan]}}, "contains NaN"),
    ({"id": 0, "level": 1, "score": float("nan")}, "score must be a finite number or None"),
    ({"id": 0, "level": 1, "label": 3}, "label must be a string or None"),
    ({"id": 0, "level": 1, "best_views": [(-1, 0.5)]}, "node 0: best view index must be an int >= 0"),
    ({"id": 0, "level": 1, "best_views": [(1, np.inf)]}, "score must be a finite number"),
    ({"id": 0, "level": 1, "best_views": [(1,)]}, "best_views must be ViewRef"),
])
def test_node_rejects_bad_fields(kwargs, message):
    with pytest.raises(GraphValidationError, match=message):
        Node(**kwargs)


def test_node_normalises_and_freezes():
    node = Node(np.int64(3), 2, np.int32(1), centroid=[1, 2, 3], members=[4, 7], best_views=[(1, 0.5)],
                embeddings={"m": [3.0, 4.0]})
    assert (node.id, node.parent, node.n_gaussians) == (3, 1, 2)  # n_gaussians from the members
    assert node.members.dtype == np.uint32 and node.centroid.dtype == np.float64
    assert node.embeddings["m"].dtype == np.float32 and node.best_views == (ViewRef(1, 0.5, ""),)
    with pytest.raises(ValueError):
        node.centroid[0] = 5.0
    with pytest.raises(TypeError):
        node.embeddings["x"] = np.zeros(2)  # a read-only mapping
    assert node.replace(label="mug").label == "mug" and node.label is None


def test_edge_validation_and_canonical_adj():
    assert Edge(5, 2, "adj").key == (2, 5, "adj")
    assert Edge(5, 2, "hier").key == (5, 2, "hier")  # hier keeps its direction
    with pytest.raises(GraphValidationError, match="kind must be one of"):
        Edge(0, 1, "near")
    with pytest.raises(GraphValidationError, match="joins a node to itself"):
        Edge(3, 3, "adj")


# -- SceneGraph invariants ---------------------------------------------------------------------------
@pytest.mark.parametrize("nodes, edges, message", [
    ([n(0, 1), n(0, 2)], [], "duplicate node id 0"),
    ([n(0, 1), n(1, 2, 7)], [], "node 1 names parent 7, which does not exist"),
    ([n(0, 1), n(1, 1, 0)], [], r"node 1 \(level 1\) is not below its parent 0 \(level 1\)"),
    ([n(0, 2), n(1, 1, 0)], [], "is not below its parent"),
    ([n(0, 1, 1), n(1, 2, 0)], [], "the hierarchy has a cycle: 0 -> 1 -> 0|1 -> 0 -> 1"),
    ([n(0, 1, 0)], [], "cycle: 0 -> 0"),
    ([n(0, 1), n(1, 1)], [Edge(0, 9, "adj")], "adj edge 0-9 names node 9, which does not exist"),
    ([n(0, 1), n(1, 2, 0)], [Edge(0, 1, "adj")], "joins an ancestor and its descendant"),
    ([n(0, 1), n(1, 2, 0), n(2, 3, 1)], [Edge(2, 0, "adj")], "joins an ancestor and its descendant"),
    ([n(0, 1), n(1, 1), n(2, 2, 0)], [Edge(1, 2, "hier")], "hier edge 1->2 disagrees with the hierarchy"),
    ([n(0, 1, children=(5,)), n(1, 2, 0)], [], r"children \[5\] disagree"),
    ([n(0, 1, embeddings={"m": [1, 0]}), n(1, 1, embeddings={"m": [1, 0, 0]})], [],
     "node 1: embedding 'm' has 3 dimensions, but node 0 has 2"),
])
def test_graph_rejects_broken_invariants(nodes, edges, message):
    with pytest.raises(GraphValidationError, match=message):
        SceneGraph(nodes, edges)


def test_declared_embedding_dims_are_enforced():
    with pytest.raises(GraphValidationError, match="embedding 'm' has 2 dimensions, but 3 are required"):
        SceneGraph([n(0, 1, embeddings={"m": [1, 0]})], embedding_dims={"m": 3})
    g = SceneGraph([n(0, 1)], embedding_dims={"m": 3})  # a model with no embedded node keeps its size
    assert dict(g.embedding_dims) == {"m": 3} and g.embedding_matrix("m")[1].shape == (0, 3)


def _table(**changes):
    t = table_graph().table
    fields = {k: getattr(t, k) for k in t.__dataclass_fields__}
    fields.update(changes)
    return NodeTable(**fields)


@pytest.mark.parametrize("changes, message", [
    ({"level": np.ones(5, np.int64)}, r"column level has shape \[5\], expected \[6\]"),
    ({"centroid": np.zeros((6, 2))}, r"column centroid has shape \[6, 2\]"),
    ({"label": ["x"] * 5}, "column label has 5 entries for 6 nodes"),
    ({"member_offsets": np.array([0, 10, 20, 26, 30, 33, 36])}, "members offsets do not partition"),
    ({"radius": np.array([1, 1, 1, 1, -1, 1.0])}, "node 4: centroid, radius and bbox must be finite"),
    ({"n_gaussians": np.array([10, 10, 6, 4, 3, 3])}, "node 5: n_gaussians = 3 but 2 member ids"),
    ({"view_ids": np.array([0, -2])}, "best view indexes must be >= 0"),
    ({"view_names": ["a.png"]}, "best-view columns"),
    ({"embeddings": {"m": (np.array([1, 0]), np.zeros((2, 2), np.float32))}}, "node ids must be unique and ascending"),
    ({"embeddings": {"m": (np.array([0, 1]), np.zeros((3, 2), np.float32))}}, r"2 node ids but matrix of shape \[3, 2\]"),
    ({"embeddings": {"m": (np.array([0, 9]), np.zeros((2, 2), np.float32))}}, "names nodes that do not exist"),
    ({"embeddings": {"m": (np.array([0]), np.full((1, 2), np.inf, np.float32))}}, "node 0: embedding 'm' contains NaN"),
])
def test_from_table_validates_columns(changes, message):
    with pytest.raises(GraphValidationError, match=message):
        SceneGraph.from_table(_table(**changes), np.zeros((0, 2), np.int64))


def test_from_table_checks_sort_order_within_nodes_only():
    t = table_graph().table
    members = t.members.copy()
    members[t.member_offsets[2]:t.member_offsets[3]] = members[t.member_offsets[2]:t.member_offsets[3]][::-1]
    with pytest.raises(GraphValidationError, match="node 2: members must be sorted unique"):
        SceneGraph.from_table(_table(members=members), np.zeros((0, 2), np.int64))
    # a node may start below where the previous one ended (node 2 starts at 0 after node 1's 19)
    assert len(SceneGraph.from_table(t, np.zeros((0, 2), np.int64))) == 6


def test_from_table_edge_attrs_must_name_edges():
    t = table_graph().table
    adj = np.array([[0, 1]])
    with pytest.raises(GraphValidationError, match="attributes are given for edge 2-4 \\(adj\\)"):
        SceneGraph.from_table(t, adj, edge_attrs={(2, 4, "adj"): {"x": 1}})
    with pytest.raises(GraphValidationError, match="edge 1-2 \\(hier\\)"):
        SceneGraph.from_table(t, adj, edge_attrs={(1, 2, "hier"): {"x": 1}})
    g = SceneGraph.from_table(t, adj, edge_attrs={(1, 0, "adj"): {"x": 1}, (0, 2, "hier"): {"y": 2}})
    assert dict(g.edge_attrs(0, 1, "adj")) == {"x": 1} and dict(g.edge_attrs(0, 2, "hier")) == {"y": 2}


def test_from_table_equals_the_node_constructor():
    g = table_graph()
    assert_same_graph(g, SceneGraph.from_table(g.table, g.adjacency(), edge_attrs=g.edge_attributes,
                                               attrs=g.attrs))


# -- empty and degenerate graphs ---------------------------------------------------------------------
def test_empty_graph():
    g = SceneGraph([])
    assert len(g) == 0 and g.levels == [] and g.edges == () and g.roots() == [] and list(g) == []
    assert g.stats() == {"n_nodes": 0, "n_edges": {"hier": 0, "adj": 0, "rel": 0}, "levels": {}, "depth": 0, "embedding_dims": {}}
    assert g.adjacency().shape == (0, 2) and g.ids_at_level(1).tolist() == [] and 0 not in g
    assert len(g.subgraph([])) == 0
    assert len(SceneGraph.from_networkx(g.to_networkx())) == 0
    with pytest.raises(NodeNotFound, match="node 0 is not in the graph \\(0 nodes\\)"):
        g.node(0)


def test_single_node_and_sparse_ids():
    g = SceneGraph([n(1000, 3)])
    assert g.node(1000).level == 3 and g.levels == [3] and g.neighbours(1000) == () and g.descendants(1000) == []
    g = SceneGraph([n(7, 1), n(2, 2, 7), n(40, 2, 7)])  # given out of order: ids end up ascending
    assert g.ids.tolist() == [2, 7, 40] and g.node(7).children == (2, 40)
    assert "x" not in g and 2.0 in g and None not in g


# -- lookups -----------------------------------------------------------------------------------------
def test_lookups_on_the_table_graph():
    g = table_graph()
    assert g.levels == [1, 2, 3] and g.ids_at_level(2).tolist() == [2, 3, 4]
    assert [x.id for x in g.at_level(1)] == [0, 1] and [x.id for x in g.roots()] == [0, 1]
    assert g.node(3).children == (5,) and g.node(5).parent == 3 and g.node(0).label == "table"
    assert g.node(0).attrs == {"colour": "oak"} and g.node(1).caption == "a cardboard box"
    assert g.node(1).score is None and g.node(0).score == pytest.approx(0.9)
    assert g.node(0).best_views == (ViewRef(0, 0.5, "a.png"), ViewRef(2, 0.25, "c.png"))
    assert g.node(5).embeddings == {} and np.allclose(g.node(2).embeddings[MODEL], unit(1, 1, 0, 0))
    assert g.node(3) is g.node(3)  # cached
    assert g.neighbours(3, "hier") == (0, 5) and g.neighbours(4, "adj") == (2, 3)
    assert set(g.neighbours(4)) == {1, 2, 3} and g.neighbours(5, "adj") == ()
    assert g.ancestors(5) == [3, 0] and g.ancestors(0) == []
    assert g.descendants(0) == [2, 3, 5] and g.descendants(0, depth=1) == [2, 3]
    assert g.level_of([5, 1]).tolist() == [3, 1] and g.rows([4, 0]).tolist() == [4, 0]
    assert [e.key for e in g.edges_of("adj")] == [(0, 1, "adj"), (2, 4, "adj"), (3, 4, "adj")]
    assert len(g.edges_of("hier")) == 4 and dict(g.edge_attrs(1, 0, "adj")) == {"gap": 0.25}
    ids, mat = g.embedding_matrix(MODEL, levels=[2])
    assert ids.tolist() == [2, 3, 4] and mat.shape == (3, 4)
    assert g.embedding_matrix("other")[0].tolist() == []
    s = g.stats()
    assert s["n_edges"] == {"hier": 4, "adj": 3, "rel": 0} and s["levels"] == {"1": 2, "2": 3, "3": 1} and s["depth"] == 3
    with pytest.raises(NodeNotFound, match="node 9 is not in the graph"):
        g.neighbours(9)
    with pytest.raises(GraphValidationError, match="edge kind must be one of"):
        g.neighbours(0, "near")
    with pytest.raises(NodeNotFound):
        g.rows([1, 9])


def test_subgraph_drops_edges_and_makes_orphans_roots():
    g = table_graph()
    sub = g.subgraph([3, 5, 4, 1])
    assert sub.ids.tolist() == [1, 3, 4, 5] and sub.node(3).parent is None and sub.node(5).parent == 3
    assert sub.adjacency().tolist() == [[3, 4]] and sub.node(4).parent == 1
    assert sub.node(5).members.tolist() == [8, 9] and sub.embedding_matrix(MODEL)[0].tolist() == [1, 3, 4]
    with_attr = g.subgraph([0, 1])
    assert dict(with_attr.edge_attrs(0, 1, "adj")) == {"gap": 0.25} and dict(with_attr.attrs) == {"units": "m"}
    with pytest.raises(NodeNotFound):
        g.subgraph([0, 42])


def test_networkx_round_trip():
    g = table_graph()
    nxg = g.to_networkx()
    assert nxg.number_of_nodes() == 6 and nxg.edges[0, 1] == {"kind": "adj", "gap": 0.25}
    assert nxg.nodes[5]["members"] == [8, 9] and nxg.graph["embedding_dims"] == {MODEL: 4}
    assert_same_graph(g, SceneGraph.from_networkx(nxg))


def test_from_networkx_needs_levels_and_kinds():
    bare = nx.DiGraph()
    bare.add_node(0)
    with pytest.raises(GraphValidationError, match="networkx node 0 has no 'level' attribute"):
        SceneGraph.from_networkx(bare)
    g = nx.DiGraph()
    g.add_node(0, level=1)
    g.add_node(1, level=2)
    g.add_edge(0, 1)
    with pytest.raises(GraphValidationError, match="edge 0-1 has no 'kind' attribute"):
        SceneGraph.from_networkx(g)
    g.edges[0, 1]["kind"] = "hier"  # the parent comes from the hier edge when no 'parent' attribute is set
    assert SceneGraph.from_networkx(g).node(1).parent == 0


# -- rel edges (directed spatial relations) ------------------------------------------------------------
def rel_graph() -> SceneGraph:
    g = table_graph()
    return SceneGraph.from_table(g.table, g.adjacency(), edge_attrs={**g.edge_attributes, (2, 4, "rel"): {"gap": 0.1}},
                                 attrs=g.attrs, rel=(np.array([[2, 4], [4, 3], [5, 1]]), ["on", "beside", "inside"]))


def test_rel_edges_are_typed_directed_and_looked_up_by_side():
    g = rel_graph()
    ids, types = g.relations()
    assert ids.tolist() == [[2, 4], [3, 4], [5, 1]] and types == ("on", "beside", "inside")  # beside: src < dst
    assert g.related(4, ["on"], "src") == (2,) and g.related(2, ["on"], "dst") == (4,)
    assert g.related(2, ["on"], "src") == () and g.related(4, ["beside"], "any") == (3,)
    assert g.related(3, ["beside"], "any") == (4,) and g.related(1, ["inside", "on"], "src") == (5,)
    assert sorted(g.neighbours(4, "rel")) == [2, 3] and g.stats()["n_edges"]["rel"] == 3
    rel = [e for e in g.edges if e.kind == "rel"]
    assert rel[0] == Edge(2, 4, "rel", type="on") and dict(rel[0].attrs) == {"gap": 0.1}
    assert dict(g.edge_attrs(2, 4, "rel")) == {"gap": 0.1}
    sub = g.subgraph([1, 2, 3, 4])
    assert sub.relations()[0].tolist() == [[2, 4], [3, 4]]
    back = SceneGraph.from_networkx(g.to_networkx())
    assert_same_graph(back, g)
    assert_same_graph(SceneGraph(list(g), g.edges, attrs=g.attrs), g)


@pytest.mark.parametrize("rel, message", [
    (([[2, 9]], ["on"]), "names a node that does not exist"),
    (([[2, 2]], ["on"]), "joins a node to itself"),
    (([[2, 4]], ["onto"]), "rel edge type must be one of"),
    (([[2, 4], [2, 4]], ["on", "above"]), "is given twice"),
    (([[5, 0]], ["inside"]), "joins an ancestor and its descendant"),
    (([[2, 4]], []), "1 rel edges but 0 rel types"),
])
def test_bad_rel_edges_are_refused(rel, message):
    g = table_graph()
    with pytest.raises(GraphValidationError, match=message):
        SceneGraph.from_table(g.table, g.adjacency(), rel=(np.array(rel[0]), rel[1]))
    with pytest.raises(GraphValidationError, match="a rel edge needs a type"):
        Edge(1, 2, "rel")
    with pytest.raises(GraphValidationError, match="a rel edge needs a type"):
        Edge(1, 2, "adj", type="on")
