"""The compact summary: its fields, the cut by level then size within a token budget, the
neighbourhood and level selections, and zero-shot labels when the graph has none."""

from __future__ import annotations

import json

import numpy as np
import pytest
from query_world import MODEL, kitchen, unregister_words, words  # noqa: F401 (words: an autouse fixture)

from lego_graph.errors import NodeNotFound, QueryError
from lego_graph.export import to_json
from lego_graph.labels import DEFAULT_VOCABULARY, zero_shot_labels
from lego_graph.model import Edge, Node, SceneGraph
from lego_graph.summary import COLUMNS, dumps, estimate_tokens, summary


def boxes() -> SceneGraph:
    """Two objects (1 big, 2 small) at level 1, three parts at level 2; sizes set by the boxes."""
    def node(i, level, parent, lo, hi, label):
        lo, hi = np.array(lo, float), np.array(hi, float)
        return Node(id=i, level=level, parent=parent, centroid=(lo + hi) / 2, radius=float(np.linalg.norm(hi - lo) / 2),
                    bbox_min=lo, bbox_max=hi, label=label)

    nodes = [node(1, 1, None, [0, 0, 0], [1.0, 1.0, 0.5], "table"),
             node(2, 1, None, [2, 0, 0], [2.2, 0.2, 0.2], "mug"),
             node(10, 2, 1, [0, 0, 0], [1.0, 1.0, 0.1], "tabletop"),
             node(11, 2, 2, [2, 0, 0], [2.05, 0.05, 0.1], "handle"),
             node(12, 2, 2, [2.1, 0, 0], [2.2, 0.2, 0.2], "body")]
    return SceneGraph(nodes, [Edge(1, 2, "adj"), Edge(11, 12, "adj"), Edge(10, 12, "adj")])


def test_rows_hold_labels_levels_parents_rounded_centroids_and_sizes():
    doc = summary(boxes(), scene="s", version=3)
    assert doc["columns"] == list(COLUMNS) and doc["labels"] == "given" and doc["scene"] == "s"
    assert doc["decimals"] == 2  # the scene spans 2.2: three significant digits
    rows = {r[0]: r for r in doc["nodes"]}
    assert rows[11] == [11, 2, 2, "handle", [2.02, 0.02, 0.05], [0.05, 0.05, 0.1]]
    assert sorted(doc["relations"]) == [[1, "adj", 2], [10, "adj", 12], [11, "adj", 12]]
    assert doc["omitted"] == {"nodes": 0, "relations": 0} and "largest bounding sphere" in doc["rule"]
    assert len(dumps(doc["nodes"])) < len(dumps(json.loads(to_json(boxes()))["nodes"])) / 2


def test_the_budget_cuts_by_level_then_by_size():
    graph = boxes()
    full = estimate_tokens(summary(graph))
    sizes = []
    for budget in range(full, 0, -5):
        doc = summary(graph, max_tokens=budget)
        assert estimate_tokens(doc) <= budget or not doc["nodes"]
        sizes.append([r[0] for r in doc["nodes"]])
    # every cut is a prefix of one ranking: level 1 big to small, then level 2 big to small
    ranking = [1, 2, 10, 12, 11]
    assert all(ids == ranking[:len(ids)] for ids in sizes) and len({len(s) for s in sizes}) > 3
    cut = summary(graph, max_tokens=full - 1)
    kept = {r[0] for r in cut["nodes"]}
    assert all(a in kept and b in kept for a, _, b in cut["relations"])
    assert cut["omitted"]["nodes"] == 5 - len(kept) and cut["selection"]["max_tokens"] > 0


def test_level_and_neighbourhood_selections():
    graph = boxes()
    assert [r[0] for r in summary(graph, level=1)["nodes"]] == [1, 2]
    assert sorted(r[0] for r in summary(graph, around=11, hops=1)["nodes"]) == [2, 11, 12]
    assert sorted(r[0] for r in summary(graph, around=11, hops=2)["nodes"]) == [1, 2, 10, 11, 12]
    assert [r[0] for r in summary(graph, around=11, hops=0)["nodes"]] == [11]
    with pytest.raises(NodeNotFound, match="no node 99"):
        summary(graph, around=99)
    for bad in ({"max_tokens": 0}, {"level": 0}, {"hops": -1}, {"max_tokens": True}):
        with pytest.raises(QueryError, match=next(iter(bad))):
            summary(graph, **bad)


def test_a_graph_without_labels_gets_zero_shot_labels_marked_as_such():
    unlabelled = SceneGraph([n.replace(label=None) for n in kitchen().nodes.values()],
                            [Edge(1, 2, "adj"), Edge(3, 4, "adj"), Edge(11, 12, "adj")])
    doc = summary(unlabelled)
    assert doc["labels"] == "zero-shot" and "guesses" in doc["labels_note"]
    labels = {r[0]: r[3] for r in doc["nodes"]}
    assert labels == {1: "rolling pin", 2: "pitcher", 3: "pitcher", 4: "mug", 11: "handle", 12: "body",
                      13: "handle", 14: "handle"}
    found = zero_shot_labels(unlabelled, MODEL)
    assert found.vocabulary == DEFAULT_VOCABULARY and found.labels[13] == ("handle", pytest.approx(1.0, abs=1e-6))


def test_without_an_encoder_the_labels_stay_empty_and_say_why():
    unregister_words()
    unlabelled = SceneGraph([n.replace(label=None) for n in kitchen().nodes.values()])
    doc = summary(unlabelled)
    assert doc["labels"] == "none" and "zero-shot labelling failed" in doc["labels_note"]
    assert all(r[3] is None for r in doc["nodes"])
    json.loads(dumps(doc))
