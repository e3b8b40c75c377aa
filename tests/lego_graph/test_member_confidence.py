"""Memberships with confidences (the Gaussians the tree did not cluster, placed after it): the model
validates them, and the store, the lego-graph JSON format and networkx keep them."""

from __future__ import annotations

import json

import numpy as np
import pytest

from graph_helpers import assert_same_graph, table_graph
from lego_graph import store
from lego_graph.errors import FormatError, GraphValidationError
from lego_graph.export import from_json, to_json, to_graphml
from lego_graph.model import Node, SceneGraph


def _confident_graph() -> SceneGraph:
    """The table graph with some members below confidence 1, and its coverage attributes."""
    g = table_graph()
    nodes = []
    for node in g:
        conf = np.ones(node.members.size, np.float32)
        conf[::3] = 0.25 + 0.05 * node.id
        nodes.append(node.replace(member_confidence=conf, children=()))
    attrs = {**g.attrs, "n_gaussians": 25, "coverage": {"gaussians": 0.8, "opacity": 0.9}}
    return SceneGraph(nodes, g.edges, attrs=attrs)


def test_the_model_checks_and_carries_confidences():
    g = _confident_graph()
    assert np.allclose(g.node(0).member_confidence[::3], 0.25) and g.node(0).member_confidence[1] == 1
    assert (table_graph().node(0).member_confidence == 1).all()  # none given: every member at 1
    assert g.stats()["coverage"] == {"gaussians": 0.8, "opacity": 0.9}
    assert "coverage" not in table_graph().stats()
    sub = g.subgraph([3, 5])
    assert np.array_equal(sub.node(5).member_confidence, g.node(5).member_confidence)
    back = SceneGraph.from_networkx(g.to_networkx())
    assert_same_graph(g, back)
    with pytest.raises(GraphValidationError, match="member_confidence must be in"):
        Node(0, 1, members=[1, 2], member_confidence=[0.5, 1.5])
    with pytest.raises(GraphValidationError, match="member_confidence must have shape"):
        Node(0, 1, members=[1, 2], member_confidence=[0.5])
    t = g.table
    t.member_confidence = t.member_confidence[:-1]
    with pytest.raises(GraphValidationError, match="member_confidence has shape"):
        SceneGraph.from_table(t, g.adjacency())


def test_the_store_keeps_confidences_and_reads_versions_without_them(tmp_path):
    g, plain = _confident_graph(), table_graph()
    with store.open(tmp_path / "g.db", create=True) as st:
        v = st.commit("s", g)
        w = st.commit("s", plain)
        assert_same_graph(st.checkout(v.id), g)
        assert st.resolve(v.id).stats["coverage"] == {"gaussians": 0.8, "opacity": 0.9}
        assert (st.checkout(w.id).table.member_confidence == 1).all()
        rows = st.conn.execute("SELECT version, name FROM members ORDER BY version, name").fetchall()
    assert (v.id, "confidence") in rows and (w.id, "confidence") not in rows  # all at 1: nothing stored


def test_the_json_format_keeps_confidences_canonically():
    g = _confident_graph()
    text = to_json(g, with_members=True, with_embeddings=True)
    doc = json.loads(text)
    assert "member_confidence" in doc["nodes"][0] and "member_confidence" not in json.loads(
        to_json(table_graph(), with_members=True))["nodes"][0]
    back = from_json(text).graph
    assert_same_graph(g, back)
    assert to_json(back, with_members=True, with_embeddings=True) == text  # export -> import -> export is byte-identical
    assert "member_confidence" not in to_json(g)  # without members, no confidences either
    assert "member_confidence" in to_graphml(g, with_members=True)
    doc["nodes"][0]["member_confidence"] = "AACAPw=="  # one float32 (1.0) for ten members
    with pytest.raises(FormatError, match="member_confidence has 1 values for 10 members"):
        from_json(json.dumps(doc))
