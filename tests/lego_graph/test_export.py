"""lego_graph.export: the lego-graph JSON format (canonical, byte-identical round trips, strict import),
its shipped schema, node-link JSON and GraphML."""

from __future__ import annotations

import base64
import json
from importlib import resources

import jsonschema
import networkx as nx
import numpy as np
import pytest
from graph_helpers import MODEL, assert_same_graph, table_graph
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from lego_graph.errors import FormatError
from lego_graph.export import (
    FORMAT_VERSION,
    from_json,
    read_json,
    render,
    schema,
    to_graphml,
    to_json,
    to_node_link,
    write_atomic,
)
from lego_graph.model import Edge, Node, SceneGraph, ViewRef


def full(graph: SceneGraph, **kw) -> str:
    return to_json(graph, scene="kitchen", message="build 1", params={"b": 2, "a": [1.5]},
                   with_embeddings=True, with_members=True, **kw)


# -- the format ------------------------------------------------------------------------------------
def test_a_canonical_document():
    text = full(table_graph())
    assert text.startswith('{"format":"lego-graph","version":1,"scene":"kitchen","message":"build 1",'
                           '"params":{"a":[1.5],"b":2},"attrs":{"units":"m"},"embedding_models":{"toy":4},"nodes":[')
    assert text.endswith("}\n") and text.count("\n") == 1
    doc = json.loads(text)
    top = doc["nodes"][0]
    assert list(top) == ["id", "level", "parent", "children", "centroid", "radius", "bbox", "n_gaussians", "label",
                         "score", "best_views", "attrs", "embeddings", "members"]
    assert top["children"] == [2, 3] and top["bbox"] == {"min": [-1.0, -1.0, 0.0], "max": [1.0, 1.0, 1.0]}
    assert top["best_views"] == [{"view": 0, "score": 0.5, "name": "a.png"}, {"view": 2, "score": 0.25, "name": "c.png"}]
    assert np.frombuffer(base64.b64decode(top["members"]), "<u4").tolist() == list(range(10))
    assert np.allclose(np.frombuffer(base64.b64decode(top["embeddings"][MODEL]), "<f4"), [1, 0, 0, 0])
    foot = doc["nodes"][5]
    assert "label" not in foot and "embeddings" not in foot and "attrs" not in foot and foot["parent"] == 3
    assert doc["edges"] == {"hier": [[0, 2], [0, 3], [1, 4], [3, 5]], "adj": [[0, 1, {"gap": 0.25}], [2, 4], [3, 4]]}
    lean = json.loads(to_json(table_graph()))
    assert lean["scene"] is None and all("embeddings" not in x and "members" not in x for x in lean["nodes"])


def test_round_trips_are_byte_identical():
    g = table_graph()
    for kwargs in ({}, {"with_embeddings": True}, {"with_members": True}):
        text = to_json(g, **kwargs)
        assert to_json(from_json(text).graph, **kwargs) == text
    text = full(g)
    doc = from_json(text)
    assert (doc.scene, doc.message, doc.params) == ("kitchen", "build 1", {"a": [1.5], "b": 2})
    assert_same_graph(doc.graph, g)
    assert full(doc.graph) == text


def test_floats_are_written_as_their_float64_repr():
    g = SceneGraph([Node(0, 1, centroid=(0.1, 1 / 3, -0.0), radius=1e-300, score=2.5e17)])
    node = json.loads(to_json(g))["nodes"][0]
    assert to_json(g).count('"centroid":[0.1,0.3333333333333333,-0.0]') == 1
    assert node["radius"] == 1e-300 and node["score"] == 2.5e17


def test_the_schema_is_shipped_and_describes_the_output():
    shipped = json.loads(resources.files("lego_graph").joinpath("schema", "graph-v1.json").read_text())
    assert shipped == schema() and shipped["properties"]["version"] == {"const": FORMAT_VERSION}
    jsonschema.Draft202012Validator.check_schema(shipped)
    jsonschema.validate(json.loads(full(table_graph())), shipped)


# -- hypothesis round trips --------------------------------------------------------------------------
finite = st.floats(allow_nan=False, allow_infinity=False)
texts = st.text(max_size=6)
json_data = st.recursive(st.none() | st.booleans() | st.integers(-(2**60), 2**60) | finite | texts,
                         lambda inner: st.lists(inner, max_size=3) | st.dictionaries(texts, inner, max_size=3),
                         max_leaves=6)


@st.composite
def graphs(draw) -> SceneGraph:
    n = draw(st.integers(0, 9))
    ids = draw(st.lists(st.integers(0, 10**9), min_size=n, max_size=n, unique=True))
    levels = draw(st.lists(st.integers(1, 4), min_size=n, max_size=n))
    dim = draw(st.integers(1, 5))
    parent: dict[int, int | None] = {}
    nodes = []
    for i, (nid, lv) in enumerate(zip(ids, levels)):
        above = [ids[j] for j in range(i) if levels[j] < lv]
        parent[nid] = draw(st.none() | st.sampled_from(above)) if above else None
        members = np.array(sorted(draw(st.sets(st.integers(0, 2**32 - 1), max_size=5))), np.uint32)
        vec = draw(st.none() | st.lists(st.floats(width=32, allow_nan=False, allow_infinity=False),
                                        min_size=dim, max_size=dim))
        nodes.append(Node(
            nid, lv, parent[nid], centroid=draw(st.tuples(finite, finite, finite)),
            radius=draw(st.floats(min_value=0, allow_infinity=False)),
            bbox_min=draw(st.tuples(finite, finite, finite)), bbox_max=draw(st.tuples(finite, finite, finite)),
            members=members, n_gaussians=len(members) if len(members) else draw(st.integers(0, 10**12)),
            embeddings={} if vec is None else {"clip/vit b": vec},
            best_views=tuple(ViewRef(v, s, nm) for v, s, nm in draw(st.lists(
                st.tuples(st.integers(0, 10**6), finite, texts), max_size=3))),
            label=draw(st.none() | texts), caption=draw(st.none() | texts), score=draw(st.none() | finite),
            attrs=draw(st.dictionaries(texts, json_data, max_size=3)),
        ))

    def line(x: int) -> set[int]:
        out = {x}
        while parent[x] is not None:
            x = parent[x]
            out.add(x)
        return out

    pairs = [(a, b) for a in ids for b in ids if a < b and not (line(a) & {b} or line(b) & {a})]
    chosen = draw(st.lists(st.sampled_from(pairs), unique=True, max_size=6)) if pairs else []
    edges = [Edge(a, b, "adj", draw(st.dictionaries(texts, json_data, max_size=2))) for a, b in chosen]
    edges += [Edge(p, c, "hier", {"w": 1.5}) for c, p in parent.items() if p is not None and draw(st.booleans())]
    return SceneGraph(nodes, edges, attrs=draw(st.dictionaries(texts, json_data, max_size=3)),
                      embedding_dims={"clip/vit b": dim, **({"unused": 7} if draw(st.booleans()) else {})})


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(graph=graphs(), scene=st.none() | st.just("kitchen"), message=texts, params=st.dictionaries(texts, json_data))
def test_export_import_export_is_byte_identical(graph, scene, message, params):
    text = to_json(graph, scene=scene, message=message, params=params, with_embeddings=True, with_members=True)
    doc = from_json(text)
    assert_same_graph(doc.graph, graph)
    assert to_json(doc.graph, scene=doc.scene, message=doc.message, params=doc.params,
                   with_embeddings=True, with_members=True) == text


@settings(max_examples=20, deadline=None)
@given(graph=graphs())
def test_other_formats_hold_every_node_and_edge(graph):
    nl = nx.node_link_graph(json.loads(to_node_link(graph)), edges="edges")
    assert sorted(nl.nodes) == graph.ids.tolist() and nl.number_of_edges() == len(graph.edges)
    gm = nx.parse_graphml(to_graphml(graph), node_type=int)
    assert sorted(gm.nodes) == graph.ids.tolist() and gm.number_of_edges() == len(graph.edges)


# -- refusing bad files ------------------------------------------------------------------------------
def _doc() -> dict:
    return json.loads(full(table_graph()))


def _bad(doc) -> str:
    text = doc if isinstance(doc, (str, bytes)) else json.dumps(doc)
    with pytest.raises(FormatError) as info:
        from_json(text, source="g.json")
    return str(info.value)


def _with(change) -> dict:
    doc = _doc()
    change(doc)
    return doc


@pytest.mark.parametrize("text, message", [
    ("{not json", "g.json is not valid JSON: Expecting property name enclosed in double quotes at line 1, column 2"),
    (b"\xff\xfe{}", "g.json is not UTF-8 text"),
    ('{"format": "lego-graph", "version": NaN}', "NaN is not valid JSON"),
    ('{"format": "lego-graph", "format": "x"}', "duplicate key 'format'"),
    ("[1, 2]", "is not a lego-graph file"),
    ('{"format": "other"}', "is not a lego-graph file"),
    ('{"format": "lego-graph", "version": 2}', "format version 2; this lego_graph reads version 1 \\(written by a newer"),
])
def test_malformed_files(text, message):
    assert pytest.raises(FormatError, from_json, text, source="g.json").match(message)


@pytest.mark.parametrize("change, message", [
    (lambda d: d["nodes"][1].update(centroid=[0, 0]), r"g.json: nodes\[1\] \(node 1\)\.centroid: .*too short"),
    (lambda d: d["nodes"][2].pop("level"), r"nodes\[2\] \(node 2\): 'level' is a required property"),
    (lambda d: d["nodes"][0].update(colour="red"), r"nodes\[0\] \(node 0\): Additional properties .*'colour'"),
    (lambda d: d["nodes"][3].update(level=0), r"nodes\[3\] \(node 3\)\.level: 0 is less than the minimum of 1"),
    (lambda d: d["edges"]["adj"].append([1, "x"]), r"edges\.adj\[3\]\[1\]: 'x' is not of type 'integer'"),
    (lambda d: d.pop("embedding_models"), "'embedding_models' is a required property"),
    (lambda d: d["nodes"][4]["embeddings"].update(toy="!!!"), r"embeddings\.toy: '!!!' does not match"),
])
def test_schema_violations_name_the_field(change, message):
    assert pytest.raises(FormatError, from_json, json.dumps(_with(change)), source="g.json").match(message)


def _b64(values, dtype):
    return base64.b64encode(np.asarray(values, dtype).tobytes()).decode()


@pytest.mark.parametrize("change, message", [
    (lambda d: d["nodes"][2]["embeddings"].update(toy=_b64([1, 0, 0], "<f4")),
     "node 2: embedding 'toy' has 3 values, but embedding_models gives 4 dimensions"),
    (lambda d: d["nodes"][2]["embeddings"].update(other=_b64([1], "<f4")),
     "node 2: embedding model 'other' is not listed in embedding_models"),
    (lambda d: d["nodes"][2].update(members="AAA="), "node 2: members holds 2 bytes, not a whole number"),
    (lambda d: d["nodes"][2].update(members=_b64([1, 2], "<u4")), "node 2: n_gaussians = 6 but 2 member ids"),
    (lambda d: d["nodes"][2].update(members=_b64([0, 1, 2, 3, 5, 4], "<u4")), "node 2: members must be sorted"),
    (lambda d: d["nodes"][2]["embeddings"].update(toy=_b64([1, np.nan, 0, 0], "<f4")), "node 2: embedding 'toy' contains NaN"),
    (lambda d: d["nodes"][5].update(parent=42), "node 5 names parent 42, which does not exist"),
    (lambda d: d["nodes"][5].update(level=2), r"node 5 \(level 2\) is not below its parent 3 \(level 2\)"),
    (lambda d: d["nodes"][0].update(children=[2]), r"node 0: children \[2\] disagree"),
    (lambda d: d["edges"]["adj"].append([0, 5]), "adj edge 0-5 joins an ancestor and its descendant"),
    (lambda d: d["edges"]["adj"].append([0, 77]), "adj edge 0-77 names node 77, which does not exist"),
    (lambda d: d["edges"]["hier"].append([1, 5]), "hier edge 1->5 disagrees with the hierarchy"),
    (lambda d: d["edges"]["hier"].pop(), "edges.hier lists 3 distinct edges, but the nodes' parents give 4"),
    (lambda d: d["nodes"].append(dict(d["nodes"][0])), "duplicate node id 0"),
])
def test_invariant_violations_name_the_node(change, message):
    assert pytest.raises(FormatError, from_json, json.dumps(_with(change)), source="g.json").match(message)


def test_read_json_names_the_file(tmp_path):
    with pytest.raises(FormatError, match="cannot read .*absent.json"):
        read_json(tmp_path / "absent.json")
    path = tmp_path / "g.json"
    path.write_text(full(table_graph()))
    assert read_json(path).scene == "kitchen"
    path.write_text("{}")
    with pytest.raises(FormatError, match=f"{path} is not a lego-graph file"):
        read_json(path)


# -- other formats and writing -----------------------------------------------------------------------
def test_node_link_json():
    data = json.loads(to_node_link(table_graph()))
    g = nx.node_link_graph(data, edges="edges")
    assert g.nodes[0]["label"] == "table" and "embeddings" not in g.nodes[0] and "members" not in g.nodes[0]
    assert g.edges[0, 1] == {"kind": "adj", "gap": 0.25} and g.edges[0, 2]["kind"] == "hier"
    with_all = nx.node_link_graph(json.loads(to_node_link(table_graph(), with_embeddings=True, with_members=True)),
                                  edges="edges")
    assert with_all.nodes[5]["members"] == [8, 9] and len(with_all.nodes[0]["embeddings"][MODEL]) == 4


def test_graphml_flattens_and_encodes():
    text = to_graphml(table_graph(), with_members=True)
    g = nx.parse_graphml(text, node_type=int)
    top = g.nodes[0]
    assert (top["centroid_z"], top["bbox_max_x"], top["label"], top["level"]) == (0.5, 1.0, "table", 1)
    assert json.loads(top["children"]) == [2, 3] and json.loads(top["attrs"]) == {"colour": "oak"}
    assert json.loads(top["best_views"]) == [[0, 0.5, "a.png"], [2, 0.25, "c.png"]]
    assert "parent" not in top and "caption" not in top and g.nodes[5]["parent"] == 3
    assert np.frombuffer(base64.b64decode(g.nodes[5]["members"]), "<u4").tolist() == [8, 9]
    assert not any(k.startswith("embedding:") for k in top)
    assert json.loads(g.edges[0, 1]["attrs"]) == {"gap": 0.25} and "JSON strings" in g.graph["lego_graph_encoding"]
    with_emb = nx.parse_graphml(to_graphml(table_graph(), with_embeddings=True), node_type=int)
    assert np.allclose(np.frombuffer(base64.b64decode(with_emb.nodes[1][f"embedding:{MODEL}"]), "<f4"), [0, 1, 0, 0])


def test_render_and_write_atomic(tmp_path):
    g = table_graph()
    assert render(g, "json") == to_json(g) and render(g, "graphml") == to_graphml(g)
    with pytest.raises(FormatError, match="unknown export format 'csv'"):
        render(g, "csv")
    out = tmp_path / "g.json"
    write_atomic(out, "first\n")
    write_atomic(out, "second\n")
    assert out.read_text() == "second\n" and [p.name for p in tmp_path.iterdir()] == ["g.json"]
    with pytest.raises(FileNotFoundError, match="the folder to write into does not exist"):
        write_atomic(tmp_path / "no" / "g.json", "x")


def test_rel_edges_round_trip_and_old_documents_stay_as_they_were():
    from test_model import rel_graph

    g = rel_graph()
    text = full(g)
    doc = json.loads(text)
    assert doc["edges"]["rel"] == [[2, 4, {"gap": 0.1, "type": "on"}], [3, 4, {"type": "beside"}], [5, 1, {"type": "inside"}]]
    jsonschema.validate(doc, schema())
    assert_same_graph(from_json(text).graph, g) and full(from_json(text).graph) == text
    assert "rel" not in json.loads(full(table_graph()))["edges"]  # a graph without them: the file is unchanged
    doc["edges"]["rel"][0][2]["type"] = "onto"
    with pytest.raises(FormatError):
        from_json(json.dumps(doc))
