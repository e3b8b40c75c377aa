"""lego_graph.diff: membership overlaps, greedy IoU matching, added / removed / changed nodes and edges."""

from __future__ import annotations

import numpy as np
import pytest
from graph_helpers import table_graph

from lego_graph.diff import diff_graphs, match_nodes, membership_overlaps
from lego_graph.errors import GraphValidationError
from lego_graph.model import Edge, Node, SceneGraph
from lego_graph.synthetic import random_graph


def g(*nodes, edges=()):
    return SceneGraph(nodes, edges)


def span(lo, hi):
    return np.arange(lo, hi, dtype=np.uint32)


def test_identical_graphs_have_no_differences():
    d = diff_graphs(table_graph(), table_graph())
    assert d.added.tolist() == d.removed.tolist() == [] and d.changed == {} and d.unchanged == 6
    assert d.matched.tolist() == [[i, i] for i in range(6)] and np.allclose(d.iou, 1.0)
    assert all(len(v) == 0 for v in (*d.edges_added.values(), *d.edges_removed.values()))
    assert d.summary()["nodes"] == {"added": 0, "removed": 0, "changed": 0, "unchanged": 6}


def test_overlaps_equal_set_intersections():
    a, b = random_graph(400, 4, 0, seed=1), random_graph(400, 4, 0, seed=2)
    ra, rb, inter = membership_overlaps(a, b)
    ta, tb = a.table, b.table
    sets_a = [set(ta.members[ta.member_offsets[i]:ta.member_offsets[i + 1]].tolist()) for i in range(len(a))]
    sets_b = [set(tb.members[tb.member_offsets[i]:tb.member_offsets[i + 1]].tolist()) for i in range(len(b))]
    brute = {(i, j): len(x & y) for i, x in enumerate(sets_a) for j, y in enumerate(sets_b) if x & y}
    assert dict(zip(zip(ra.tolist(), rb.tolist()), inter.tolist())) == brute
    # with a minimum IoU, only pairs of compatible sizes are joined, and none that can reach it is lost
    ra5, rb5, inter5 = membership_overlaps(a, b, 0.5)
    size_a, size_b = np.diff(ta.member_offsets), np.diff(tb.member_offsets)
    reachable = {k for k, v in brute.items() if v / (size_a[k[0]] + size_b[k[1]] - v) >= 0.5}
    kept = set(zip(ra5.tolist(), rb5.tolist()))
    assert reachable <= kept < set(brute)


def _greedy_reference(a, b, threshold):
    """Plain greedy matching: pairs by IoU desc (same level first, then ids), one-to-one."""
    ra, rb, inter = membership_overlaps(a, b)
    size_a, size_b = np.diff(a.table.member_offsets), np.diff(b.table.member_offsets)
    cand = []
    for x, y, i in zip(ra.tolist(), rb.tolist(), inter.tolist()):
        iou = i / (size_a[x] + size_b[y] - i)
        if iou >= threshold:
            cand.append((-iou, int(a.table.level[x] != b.table.level[y]), x, y))
    used_a, used_b, out = set(), set(), []
    for _, _, x, y in sorted(cand):
        if x not in used_a and y not in used_b:
            used_a.add(x)
            used_b.add(y)
            out.append((x, y))
    return sorted(out)


@pytest.mark.parametrize("seeds, threshold", [((1, 1), 0.5), ((1, 2), 0.3), ((3, 4), 0.1), ((5, 6), 0.8)])
def test_matching_equals_plain_greedy(seeds, threshold):
    a, b = random_graph(300, 5, 0, seed=seeds[0]), random_graph(260, 5, 0, seed=seeds[1])
    ra, rb, iou = match_nodes(a, b, threshold)
    assert sorted(zip(ra.tolist(), rb.tolist())) == _greedy_reference(a, b, threshold)
    assert (iou >= threshold).all()


def test_matching_threshold_and_one_to_one():
    a = g(Node(0, 1, members=span(0, 10)))
    b = g(Node(5, 1, members=span(0, 6)), Node(6, 1, members=span(4, 10)))  # IoU 0.6 each
    d = diff_graphs(a, b)
    assert d.matched.tolist() == [[0, 5]] and d.added.tolist() == [6]  # one-to-one; ties -> lower id
    assert diff_graphs(a, b, threshold=0.7).matched.tolist() == []
    for bad in (0, 1.5, -1):
        with pytest.raises(GraphValidationError, match="IoU threshold must be in"):
            diff_graphs(a, b, threshold=bad)


def test_changed_fields_and_a_level_change_matches_across_levels():
    a = g(Node(0, 1, members=span(0, 10), label="mug", centroid=(0, 0, 0)),
          Node(1, 2, 0, members=span(0, 4), embeddings={"m": [1.0, 0.0]}, attrs={"k": 1}))
    b = g(Node(10, 1, members=span(0, 10), label="cup", centroid=(0, 0, 0.5), score=0.5),
          Node(11, 3, 10, members=span(0, 5), embeddings={"m": [0.0, 1.0]}, attrs={"k": 2}))
    d = diff_graphs(a, b)
    assert d.matched.tolist() == [[0, 10], [1, 11]]
    assert d.changed[(0, 10)] == ("centroid", "label", "score")
    assert d.changed[(1, 11)] == ("level", "members", "n_gaussians", "embeddings", "attrs")
    assert "parent" not in d.changed[(1, 11)]  # parents are compared through the matching


def test_added_removed_nodes_and_edges_through_the_matching():
    a = table_graph()
    b = table_graph().subgraph([0, 1, 2, 3, 4])  # foot 5 removed; adj kept
    nodes = [b.node(i).replace(children=()) for i in b.ids] + [Node(9, 3, 2, members=np.array([0, 1], np.uint32))]
    b = SceneGraph(nodes, [Edge(0, 1, "adj"), Edge(2, 4, "adj"), Edge(9, 4, "adj")])  # 3-4 gone, 9-4 new
    d = diff_graphs(a, b)
    assert d.removed.tolist() == [5] and d.added.tolist() == [9]
    assert d.edges_removed["hier"].tolist() == [[3, 5]] and d.edges_added["hier"].tolist() == [[2, 9]]
    assert d.edges_removed["adj"].tolist() == [[3, 4]] and d.edges_added["adj"].tolist() == [[4, 9]]
    assert d.changed == {}  # the gap attribute of 0-1 is an edge attribute, not a node field


def test_nodes_without_members_cannot_match_and_renumbering_is_seen_through():
    a = g(Node(0, 1, n_gaussians=5), Node(1, 1, members=span(0, 3)), edges=[Edge(0, 1, "adj")])
    b = g(Node(0, 1, n_gaussians=5), Node(7, 1, members=span(0, 3)), edges=[Edge(0, 7, "adj")])
    d = diff_graphs(a, b)
    assert d.matched.tolist() == [[1, 7]] and d.removed.tolist() == [0] and d.added.tolist() == [0]
    assert d.edges_removed["adj"].tolist() == [[0, 1]] and d.edges_added["adj"].tolist() == [[0, 7]]
    data = d.to_dict()
    assert data["matched"] == [{"a": 1, "b": 7, "iou": 1.0}] and data["nodes"]["added"] == 1


def test_empty_graphs():
    empty = SceneGraph([])
    d = diff_graphs(empty, table_graph())
    assert d.added.tolist() == list(range(6)) and d.removed.tolist() == []
    assert len(d.edges_added["adj"]) == 3 and len(d.edges_added["hier"]) == 4
    assert diff_graphs(table_graph(), empty).removed.tolist() == list(range(6))
    assert diff_graphs(empty, empty).summary()["nodes"]["unchanged"] == 0
