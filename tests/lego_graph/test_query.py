"""lego_graph.query: flat retrieval (Supp B), top-k, Chain-of-Retrieval beam search (Supp A.3), on
hand-built graphs whose cosines are set by construction."""

from __future__ import annotations

import json

import numpy as np
import pytest
from query_world import DIM, MODEL, WordEncoder, kitchen, unit_with_cos, unregister_words, words  # noqa: F401 (words: an autouse fixture)

from lego_graph.errors import DimensionMismatch, EncoderUnavailable, ParseError, QueryError
from lego_graph.index import IndexParams, NodeIndex
from lego_graph.model import Edge, Node, SceneGraph
from lego_graph.parsers import Chain
from lego_graph.query import beam_search, flat, node_index, parse, query, top_k

D = 16
E = np.eye(D, dtype=np.float32)
QA, QB = E[0], E[1]  # query vectors of objects "A" and "B"


def vec(*cos_axis: tuple[np.ndarray, float], k: int) -> np.ndarray:
    """A unit vector with the given cosines to the (orthogonal, unit) query axes, rest along axis k."""
    v = np.zeros(D, np.float32)
    for q, c in cos_axis:
        v += c * q
    rest = 1 - float(v @ v)
    v[k] = np.sqrt(max(rest, 0.0))
    return v


def graph(spec, adj=(), model="m"):
    """spec: (id, level, parent, vector) rows."""
    nodes = [Node(id=i, level=l, parent=p, label=f"n{i}", embeddings={model: v}) for i, l, p, v in spec]
    return SceneGraph(nodes, [Edge(a, b, "adj") for a, b in adj])


# -- flat (Supp B) -----------------------------------------------------------------------------------
def flat_graph():
    return graph([
        (1, 1, None, vec((QA, 0.70), k=5)),
        (2, 1, None, vec((QA, 0.20), k=6)),
        (3, 2, 1, vec((QA, 1.00), k=7)),
        (4, 2, 1, vec((QA, 0.95), k=8)),
        (5, 2, 2, vec((QA, 0.85), k=9)),
        (6, 3, 3, vec((QA, 0.50), k=10)),
        (7, 4, 6, vec((QA, 0.99), k=11)),  # level 4: outside the top three levels
    ])


def test_flat_selects_the_best_level_and_the_ratio_band():
    r = flat(flat_graph(), QA)
    assert [h.node_id for h in r.results] == [3, 4]  # 1.0, 0.95 >= 0.9; 0.85 < 0.9; level 1's 0.7 not in level 2
    assert r.params["level"] == 2 and r.params["levels"] == [1, 2, 3]
    assert [h.score for h in r.results] == pytest.approx([1.0, 0.95], abs=1e-6)
    assert r.results[0].path[0].node_id == 3 and r.results[0].level == 2


def test_flat_ratio_and_levels_are_configurable():
    g = flat_graph()
    assert [h.node_id for h in flat(g, QA, ratio=0.8).results] == [3, 4, 5]
    assert [h.node_id for h in flat(g, QA, levels=[1]).results] == [1]  # 0.2 < 0.63
    assert flat(g, QA, levels=4).params["levels"] == [1, 2, 3, 4]  # 1.0 at level 2 still beats 0.99 at level 4
    assert [h.node_id for h in flat(g, QA, levels=[3, 4]).results] == [7]
    assert flat(g, QA, levels=[9]).results == ()


def test_flat_always_returns_the_best_node_when_all_scores_are_negative():
    g = graph([(1, 1, None, vec((QA, -0.3), k=5)), (2, 1, None, vec((QA, -0.5), k=6))])
    assert [h.node_id for h in flat(g, QA).results] == [1]


def test_flat_collects_a_whole_level_beyond_the_first_search_batch():
    rng = np.random.default_rng(0)
    n = 100
    cos = np.concatenate([[1.0], rng.uniform(0.91, 0.99, n - 1)])
    spec = [(i + 1, 1, None, vec((QA, c), k=1 + (i % (D - 1)))) for i, c in enumerate(cos)]
    r = flat(graph(spec), QA)
    assert len(r.results) == n  # more than the first batch of 32
    assert all(a.score >= b.score for a, b in zip(r.results, r.results[1:]))


def test_top_k_plain_and_level_restricted():
    g = flat_graph()
    assert [h.node_id for h in top_k(g, QA, 3).results] == [3, 7, 4]
    assert [h.node_id for h in top_k(g, QA, 2, levels=[1]).results] == [1, 2]
    assert len(top_k(g, QA, 50).results) == 7
    assert len(top_k(g, QA, 2**62).results) == 7  # a k beyond the nodes allocates nothing for it


def test_bad_arguments_raise_query_errors():
    g = flat_graph()
    with pytest.raises(QueryError, match="ratio"):
        flat(g, QA, ratio=1.5)
    with pytest.raises(QueryError, match="levels"):
        flat(g, QA, levels=0)
    with pytest.raises(QueryError, match="1-based"):
        flat(g, QA, levels=[0, 1])
    with pytest.raises(DimensionMismatch, match=r"\[16\]"):
        flat(g, np.ones(5))
    with pytest.raises(QueryError, match="non-zero"):
        flat(g, np.zeros(D))
    with pytest.raises(QueryError, match="k must be"):
        top_k(g, QA, 0)
    with pytest.raises(QueryError, match="beam width"):
        beam_search(g, np.stack([QA, QB]), ["adj"], beam=0)
    with pytest.raises(QueryError, match="descend"):
        beam_search(g, np.stack([QA, QB]), ["adj"], descend=0)
    with pytest.raises(QueryError, match="relations"):
        beam_search(g, np.stack([QA, QB]), ["near"])
    with pytest.raises(QueryError, match="no node is embedded"):
        flat(g, QA, model_id="other")


# -- Chain-of-Retrieval (Supp A.3) ----------------------------------------------------------------------
def test_flat_returns_the_wrong_handle_and_the_chain_the_right_one():
    g = kitchen()
    flat_hits = [h.node_id for h in query(g, "handle").results]
    assert flat_hits == [13, 14]  # the far pitcher's handle and the mug's; 11 scores 0.86 < 0.9
    bag = query(g, "Find the handle of the pitcher beside the rolling pin", mode="flat")
    assert bag.mode == "flat" and bag.best.node_id != 11
    r = query(g, "Find the handle of the pitcher beside the rolling pin")
    assert r.mode == "chain" and r.chain == Chain(("rolling pin", "pitcher", "handle"), ("adj", "hier"), ("beside", None))
    assert r.best.node_id == 11
    assert [s.node_id for s in r.best.path] == [1, 2, 11]
    assert [s.object for s in r.best.path] == ["rolling pin", "pitcher", "handle"]
    assert r.best.score == pytest.approx(np.mean([s.score for s in r.best.path]))  # S(path) / T
    assert r.best.path[2].score == pytest.approx(1 / np.sqrt(1 + 0.6**2), abs=1e-5)
    assert len(r.results) > 1 and all(a.score >= b.score for a, b in zip(r.results, r.results[1:]))


def crafted_beam_graph():
    """a1 matches A best (0.9) but its only neighbour b1 matches B poorly (0.1); a2 (0.8) has b2 (0.9)."""
    return graph([
        (1, 1, None, vec((QA, 0.9), k=5)),
        (2, 1, None, vec((QA, 0.8), k=6)),
        (3, 1, None, vec((QB, 0.1), k=7)),
        (4, 1, None, vec((QB, 0.9), k=8)),
    ], adj=[(1, 3), (2, 4)])


def test_beam_width_one_versus_k_changes_the_answer():
    g = crafted_beam_graph()
    chain = np.stack([QA, QB])
    greedy = beam_search(g, chain, ["adj"], beam=1)
    assert greedy.best.node_id == 3 and greedy.best.score == pytest.approx(1.0 / 2, abs=1e-5)
    assert len(greedy.results) == 1
    wide = beam_search(g, chain, ["adj"], beam=2)
    assert wide.best.node_id == 4 and wide.best.score == pytest.approx(1.7 / 2, abs=1e-5)
    assert [h.node_id for h in wide.results] == [4, 3]  # the runner-up path
    every = beam_search(g, chain, ["adj"], beam=len(g))
    assert beam_search(g, chain, ["adj"], beam=2**62).results == every.results  # allocates nothing beyond the nodes


def relation_graph():
    """x (matches A) has a hier child y (B: 0.9) and an adj neighbour z (B: 0.3)."""
    return graph([
        (1, 1, None, vec((QA, 1.0), k=5)),
        (2, 2, 1, vec((QB, 0.9), k=6)),
        (3, 1, None, vec((QB, 0.3), k=7)),
        (4, 1, None, vec((QA, 0.5), k=8)),  # matches A too, no neighbours at all
    ], adj=[(1, 3)])


def test_relations_are_respected():
    g = relation_graph()
    chain = np.stack([QA, QB])
    assert beam_search(g, chain, ["adj"]).best.node_id == 3  # not the better-matching child
    assert beam_search(g, chain, ["hier"]).best.node_id == 2  # not the adj neighbour
    for rel, banned in (("adj", 2), ("hier", 3)):
        assert all(banned not in [s.node_id for s in h.path] for h in beam_search(g, chain, [rel]).results)


def test_hier_steps_go_up_to_the_parent_too():
    g = relation_graph()
    r = beam_search(g, np.stack([QB, QA]), ["hier"], beam=1)  # enter at y (B 0.9) -> its parent x
    assert [s.node_id for s in r.best.path] == [2, 1]


def test_a_chain_with_no_path_returns_nothing():
    g = graph([(1, 1, None, vec((QA, 1.0), k=5)), (2, 1, None, vec((QB, 1.0), k=6))])  # no edges
    r = beam_search(g, np.stack([QA, QB]), ["adj"])
    assert r.results == () and r.best is None and r.to_json()["results"] == []


def test_nodes_on_the_path_are_not_revisited():
    """Chain A -adj-> B -adj-> A from a: the best A node next to b is a itself, which is on the path."""
    g = graph([
        (1, 1, None, vec((QA, 1.0), k=5)),
        (2, 1, None, vec((QB, 1.0), k=6)),
        (3, 1, None, vec((QA, 0.4), k=7)),
    ], adj=[(1, 2), (2, 3)])
    r = beam_search(g, np.stack([QA, QB, QA]), ["adj", "adj"], beam=1)
    assert [s.node_id for s in r.best.path] == [1, 2, 3]


def deep_part_graph():
    """An object O (level 1) whose part P lies two levels down, under an intermediate segment I."""
    return graph([
        (1, 1, None, vec((QA, 1.0), k=5)),  # O
        (2, 2, 1, vec((QB, 0.2), k=6)),  # I
        (3, 3, 2, vec((QB, 0.95), k=7)),  # P
        (4, 1, None, vec((QA, 0.3), k=8)),  # another object with a poorer part
        (5, 2, 4, vec((QB, 0.5), k=9)),
    ])


def test_transitive_descent_reaches_a_part_several_levels_down():
    g = deep_part_graph()
    chain = np.stack([QA, QB])
    paper = beam_search(g, chain, ["hier"], beam=2)
    assert paper.best.node_id == 2  # one hop: only I is reachable from O (1.0 + 0.2 > 0.3 + 0.5)
    deep = beam_search(g, chain, ["hier"], beam=2, descend=2)
    assert deep.best.node_id == 3 and [s.node_id for s in deep.best.path] == [1, 3]
    assert deep.params["descend"] == 2
    up = beam_search(g, np.stack([QB, QA]), ["hier"], beam=1, descend=2)  # "O with a P": up two levels
    assert [s.node_id for s in up.best.path] == [3, 1]


def test_beam_search_skips_unembedded_nodes_and_restricts_entry_levels():
    nodes = [
        Node(id=1, level=1, embeddings={"m": vec((QA, 0.6), k=5)}),
        Node(id=2, level=2, parent=1, embeddings={"m": vec((QA, 1.0), k=6)}),
        Node(id=3, level=2, parent=1),  # no embedding: never a candidate
        Node(id=4, level=3, parent=2, embeddings={"m": vec((QB, 0.7), k=7)}),
    ]
    g = SceneGraph(nodes)
    r = beam_search(g, np.stack([QA, QB]), ["hier"], beam=1, levels=[1])
    assert [s.node_id for s in r.best.path] == [1, 2]  # entered at level 1 although node 2 matches A better
    assert all(3 not in [s.node_id for s in h.path] for h in beam_search(g, np.stack([QA, QB]), ["hier"]).results)


def test_ties_are_broken_deterministically():
    g = graph([(1, 1, None, vec((QA, 1.0), k=5)), (2, 1, None, vec((QB, 0.5), k=6)),
               (3, 1, None, vec((QB, 0.5), k=7))], adj=[(1, 2), (1, 3)])
    r = beam_search(g, np.stack([QA, QB]), ["adj"], beam=3)
    assert [h.node_id for h in r.results[:2]] == [2, 3]


def test_a_store_like_index_gives_the_same_answers_exact_or_approximate():
    g = kitchen()
    ids, vectors = g.embedding_matrix(MODEL)
    text = "the handle of the pitcher beside the rolling pin"
    base = query(g, text).to_json()
    for params in (IndexParams(), IndexParams(exact_threshold=2)):
        index = NodeIndex(ids, vectors, g.level_of(ids), params)
        assert index.exact == (params.exact_threshold >= len(ids))
        assert query(g, text, index=index).to_json()["results"][0] == base["results"][0]
        assert [h.node_id for h in query(g, "handle", index=index).results] == [13, 14]


def test_an_index_of_another_graph_is_refused():
    foreign = NodeIndex(np.array([99]), np.ones((1, DIM), np.float32), np.array([1]))  # node 99 is not in the kitchen
    with pytest.raises(QueryError, match="does not belong to this graph"):
        flat(kitchen(), np.ones(DIM), index=foreign)


def test_the_graph_method_is_the_entry_point():
    g = kitchen()
    text = "the handle of the pitcher beside the rolling pin"
    assert g.query(text).to_json() == query(g, text).to_json()
    assert g.query("handle", top=1).best.node_id == 13


def test_node_index_is_cached_per_graph():
    g = kitchen()
    assert node_index(g) is node_index(g, MODEL)
    assert node_index(kitchen()) is not node_index(g)


# -- the entry point ----------------------------------------------------------------------------------
def test_query_modes_and_top():
    g = kitchen()
    single = query(g, "the pitchers")  # one object after parsing -> flat on "pitcher"
    assert single.mode == "flat" and single.chain == Chain(("pitcher",)) and {h.node_id for h in single.results} == {2, 3}
    forced = query(g, "handle", mode="chain", beam=5)
    assert forced.mode == "chain" and forced.best.node_id == 13 and len(forced.results) == 5
    assert [h.node_id for h in query(g, "handle", top=3).results] == [13, 14, 11]
    assert query(g, "handle", top=3).mode == "top-k"
    assert len(query(g, "the handle of the pitcher beside the rolling pin", top=2).results) == 2
    greedy = query(g, "handle of the pitcher", beam=1)  # the tie between pitchers 2 and 3 goes to id 2
    assert [s.node_id for s in greedy.best.path] == [2, 11]
    assert [s.node_id for s in query(g, "handle of the pitcher").best.path] == [3, 13]
    with pytest.raises(QueryError, match="mode"):
        query(g, "handle", mode="fast")
    with pytest.raises(ParseError, match="empty"):
        query(g, "   ")


def test_query_accepts_a_chain_and_precomputed_vectors():
    g = kitchen()
    enc = WordEncoder()
    chain = Chain(("rolling pin", "pitcher", "handle"), ("adj", "hier"))
    by_chain = query(g, chain)
    by_vectors = query(g, enc.encode(list(chain.objects)), chain=chain, encoder=enc)  # the encoder calibrates
    assert by_chain.to_json()["results"] == by_vectors.to_json()["results"] and by_chain.best.node_id == 11
    assert query(g, enc.encode(["handle"])[0]).mode == "flat"
    with pytest.raises(QueryError, match="chain="):
        query(g, enc.encode(["pitcher", "handle"]))
    with pytest.raises(QueryError, match="objects"):
        query(g, enc.encode(["pitcher", "handle"]), chain=chain)


def test_query_uses_the_recorded_model_and_checks_the_encoder():
    g = kitchen()
    with pytest.raises(DimensionMismatch, match="8"):
        query(g, "handle", encoder=WordEncoder(dim=8))
    unregister_words()
    with pytest.raises(EncoderUnavailable, match="register_text_encoder"):
        query(g, "handle")
    assert query(g, "handle", encoder=WordEncoder()).best.node_id == 13  # bring your own encoder
    two = SceneGraph([Node(id=1, level=1, embeddings={"a": np.ones(3), "b": np.ones(4)})])
    with pytest.raises(QueryError, match="several models"):
        query(two, np.ones(3))
    assert query(two, np.ones(4), model_id="b").best.node_id == 1


def test_results_serialise_to_json():
    r = query(kitchen(), "the handle of the pitcher beside the rolling pin")
    data = json.loads(json.dumps(r.to_json()))
    assert set(data) == {"query", "mode", "chain", "model", "params", "no_match", "no_match_reason", "did_you_mean",
                         "results"}
    assert data["chain"] == {"objects": ["rolling pin", "pitcher", "handle"], "relations": ["adj", "hier"],
                             "types": ["beside", None]}
    best = data["results"][0]
    assert (best["node"], best["level"], best["label"]) == (11, 2, "handle")
    assert [(s["node"], s["object"]) for s in best["path"]] == [(1, "rolling pin"), (2, "pitcher"), (11, "handle")]
    assert best["path_text"] == "rolling pin #1 -> pitcher #2 -> handle #11"
    assert best["centroid"] == [0, 0, 0] and best["extent"] == {"min": [0, 0, 0], "max": [0, 0, 0]}
    assert best["best_view"] is None


def test_answers_say_where_they_are():
    nodes = [Node(id=1, level=1, centroid=(1, 2, 3), bbox_min=(0, 1, 2), bbox_max=(2, 3, 4),
                  best_views=((4, 0.5, "v4.png"), (2, 0.25, "v2.png")), embeddings={"m": QA}),
             Node(id=2, level=1, embeddings={"m": QB})]
    r = query(SceneGraph(nodes), QA)
    data = r.to_json()["results"][0]
    assert data["centroid"] == [1, 2, 3] and data["extent"] == {"min": [0, 1, 2], "max": [2, 3, 4]}
    assert data["best_view"] == {"view": 4, "name": "v4.png", "score": 0.5} and data["path_text"] == "node #1"


def test_parse_wraps_third_party_failures():
    class Broken:
        def parse(self, text):
            raise RuntimeError("boom")

    class Mapping_:
        def parse(self, text):
            return {"objects": ["a", "b"], "relations": ["adj"]}

    with pytest.raises(ParseError, match="boom"):
        parse("x", Broken())
    assert parse("x", Mapping_()) == Chain(("a", "b"), ("adj",))


def test_unit_with_cos_helper_is_exact():
    q = WordEncoder().encode(["handle"])[0]
    assert float(unit_with_cos(q, 0.3, 10) @ q) == pytest.approx(0.3, abs=1e-6)
    assert DIM == q.shape[0]


@pytest.mark.slow  # loads torch and the sentence model: ~25 s on 2 busy cores
def test_the_chain_with_a_real_sentence_encoder():
    """The synthetic world's MiniLM (a real sentence model, resolved through its entry point): node
    embeddings are label embeddings with 15 % of the parent's label (context) and noise, as its
    simulated encoder makes them; the chain still finds the handle of the pitcher by the rolling pin."""
    from lego_graph.encoders import known_text_encoders, resolve_text_encoder

    if "synthetic-minilm" not in known_text_encoders():
        pytest.skip("the synthetic-minilm encoder is not installed")
    try:
        enc = resolve_text_encoder("synthetic-minilm")
    except EncoderUnavailable as exc:
        pytest.skip(f"synthetic-minilm cannot load here: {exc}")
    spec = [(1, 1, None, "rolling pin"), (2, 1, None, "pitcher"), (3, 1, None, "pitcher"), (4, 1, None, "mug"),
            (5, 1, None, "cutting board"), (11, 2, 2, "handle"), (12, 2, 2, "spout"), (13, 2, 3, "handle"),
            (14, 2, 4, "handle"), (15, 2, 3, "spout")]
    labels = {i: lab for i, _, _, lab in spec}
    rng = np.random.default_rng(0)
    texts = enc.encode([f"a photo of a {lab}" for _, _, _, lab in spec])
    by_id = dict(zip(labels, texts))
    nodes = []
    for i, level, parent, lab in spec:
        v = by_id[i] + (0.15 * by_id[parent] if parent else 0) + 0.25 * rng.standard_normal(enc.dim) / np.sqrt(enc.dim)
        nodes.append(Node(id=i, level=level, parent=parent, label=lab, embeddings={"synthetic-minilm": v}))
    g = SceneGraph(nodes, [Edge(1, 2, "adj"), Edge(3, 4, "adj"), Edge(4, 5, "adj"), Edge(11, 12, "adj")])
    r = query(g, "Find the handle of the pitcher beside the rolling pin")
    assert r.model_id == "synthetic-minilm" and [s.node_id for s in r.best.path] == [1, 2, 11]
    flat_handles = {h.node_id for h in query(g, "handle").results}
    assert flat_handles <= {11, 13, 14} and len(flat_handles) >= 2  # flat cannot tell the three apart


# -- calibrated no-match -----------------------------------------------------------------------------
class TableEncoder:
    """A real `TextEncoder` over a fixed word table (basis vectors of `D` dimensions; unknown words
    raise), so that the canonical phrases' place in the space is set by the test."""

    model_id = "m"
    dim = D

    def __init__(self, table: dict[str, np.ndarray]) -> None:
        self.table = table

    def encode(self, texts):
        return np.stack([self.table[t] for t in texts]).astype(np.float32)


CANON = {"object": E[12], "things": E[13], "stuff": E[14], "texture": E[15]}


def calibrated_graph():
    """Node 1 is an apple with a little 'object' in it; node 2 is mostly generic (closer to 'stuff' than to 'apple')."""
    return graph([
        (1, 1, None, vec((QA, 0.9), (E[12], 0.3), k=5)),
        (2, 1, None, vec((QA, 0.3), (E[14], 0.6), k=6)),
        (3, 2, 1, vec((QB, 0.2), (E[13], 0.5), k=7)),
    ], adj=[(1, 2)])


def test_a_present_object_matches_and_an_absent_one_is_a_calibrated_no_match():
    enc = TableEncoder({**CANON, "apple": QA, "bottle": QB, "laptop": vec((E[12], 0.2), k=9)})
    present = query(calibrated_graph(), "apple", encoder=enc)
    assert not present.no_match and present.no_match_reason is None
    assert present.best.node_id == 1 and present.best.match
    assert present.best.path[0].margin == pytest.approx(0.9 - 0.3, abs=1e-5)
    absent = query(calibrated_graph(), "laptop", encoder=enc)
    assert absent.no_match and absent.no_match_reason == "nothing in this scene matches 'laptop'"
    assert absent.results and not any(h.match for h in absent.results)  # the closest nodes are still given
    data = absent.to_json()
    assert data["no_match"] is True and data["results"][0]["match"] is False


def test_a_chain_is_a_no_match_when_an_object_is_absent_or_no_matching_path_exists():
    enc = TableEncoder({**CANON, "apple": QA, "bottle": QB, "laptop": vec((E[12], 0.2), k=9)})
    g = calibrated_graph()
    r = query(g, Chain(("laptop", "apple"), ("adj",)), encoder=enc)
    assert r.no_match and r.no_match_reason == "nothing in this scene matches 'laptop'"
    # each object has one matching node (1: apple, 3: bottle), but they are not adjacent: 1-4 and 2-3 are
    enc.table["bottle"] = vec((QB, 0.9), k=10)
    g2 = graph([(1, 1, None, vec((QA, 0.9), k=5)), (2, 1, None, vec((QA, 0.1), (E[14], 0.5), k=6)),
                (3, 1, None, vec((QB, 0.9), k=7)), (4, 1, None, vec((QB, 0.1), (E[14], 0.5), k=8))],
               adj=[(1, 4), (2, 3)])
    r = query(g2, Chain(("apple", "bottle"), ("adj",)), encoder=enc)
    assert r.no_match and "no path through them" in r.no_match_reason
    assert r.best is not None and r.best.match is False
    ok = query(graph([(1, 1, None, vec((QA, 0.9), k=5)), (3, 1, None, vec((QB, 0.9), k=7))], adj=[(1, 3)]),
               Chain(("apple", "bottle"), ("adj",)), encoder=enc)
    assert not ok.no_match and ok.best.match


def test_chain_scores_are_the_mean_of_the_steps_on_the_flat_scale():
    r = query(kitchen(), "the handle of the pitcher beside the rolling pin")
    steps = [s.score for s in r.best.path]
    assert r.best.score == pytest.approx(np.mean(steps)) and -1 <= r.best.score <= 1
    assert r.to_json()["results"][0]["path_sum"] == pytest.approx(sum(steps), abs=1e-5)


def test_bare_vectors_without_an_encoder_are_not_calibrated():
    r = query(calibrated_graph(), QA)
    assert r.params["calibrated"] is False and not r.no_match and r.best.match is None
    assert query(calibrated_graph(), QA, encoder=TableEncoder(CANON)).params["calibrated"] is True


# -- directed relations (rel edges) ------------------------------------------------------------------
def stacked_graph(with_rel: bool = True):
    """Two boxes (1, 2) and two mugs: mug 3 is *on* box 1, mug 4 stands *beside* box 2; both mugs
    are adjacent to both boxes (spheres meet), and mug 4 looks a little more like a mug."""
    g = graph([
        (1, 1, None, vec((QA, 1.0), k=5)),
        (2, 1, None, vec((QA, 1.0), k=6)),
        (3, 1, None, vec((QB, 0.8), k=7)),
        (4, 1, None, vec((QB, 0.9), k=8)),
    ], adj=[(1, 3), (1, 4), (2, 3), (2, 4)])
    if not with_rel:
        return g
    return SceneGraph.from_table(g.table, g.adjacency(), rel=(np.array([[3, 1], [2, 4]]), ["on", "beside"]))


def test_typed_relations_follow_the_rel_edges_and_the_paper_mode_ignores_them():
    q = np.stack([QA, QB])
    default = beam_search(stacked_graph(), q, ["adj"], types=["on"])  # the default is the paper's CoR
    assert default.best.node_id == 4 and default.params["relations"] == "paper"
    on = beam_search(stacked_graph(), q, ["adj"], types=["on"], rel=True)
    assert on.best.node_id == 3 and on.params["relations"] == "rel"  # the mug on a box, not the better-looking one
    assert beam_search(stacked_graph(), q, ["adj"], types=["beside"], rel=True).best.node_id == 4
    under = beam_search(stacked_graph(), np.stack([QB, QA]), ["adj"], types=["under"], rel=True)
    assert [s.node_id for s in under.best.path] == [3, 1]  # the box under the mug
    paper = beam_search(stacked_graph(), q, ["adj"], types=["on"], rel=False)
    assert paper.best.node_id == 4 and paper.params["relations"] == "paper"
    fallback = beam_search(stacked_graph(with_rel=False), q, ["adj"], types=["on"], rel=True)
    assert fallback.best.node_id == 4 and fallback.params["relations"] == "paper"
    with pytest.raises(QueryError, match="do not fit the relations"):
        beam_search(stacked_graph(), q, ["hier"], types=["on"], rel=True)


def test_inside_steps_through_rel_edges_and_the_hierarchy():
    g = graph([(1, 1, None, vec((QA, 1.0), k=5)), (2, 2, 1, vec((QB, 0.9), k=6)),
               (3, 1, None, vec((QB, 0.95), k=7))], adj=[(1, 3)])
    g = SceneGraph.from_table(g.table, g.adjacency(), rel=(np.array([[3, 1]]), ["inside"]))
    r = beam_search(g, np.stack([QA, QB]), ["hier"], types=["inside"], beam=4, rel=True)
    assert sorted(h.node_id for h in r.results if h.path[0].node_id == 1) == [2, 3] and r.best.node_id == 3


def test_did_you_mean_suggests_label_words_for_unknown_ones():
    r = query(kitchen(), "the hanlde of the pitchr")
    assert r.did_you_mean == {"hanlde": "handle", "pitchr": "pitcher"} and r.to_json()["did_you_mean"] == r.did_you_mean
    assert query(kitchen(), "the handles of the pitcher").did_you_mean == {}  # known, plural or not
    assert query(kitchen(), "asdf qwerty").did_you_mean == {}  # nothing close
    unlabelled = SceneGraph([Node(id=1, level=1, embeddings={MODEL: np.ones(DIM, np.float32)})])
    assert query(unlabelled, "hanlde").did_you_mean == {}
