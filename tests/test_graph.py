"""`lego.graph`: node geometry, the E_hier / E_adj rules (Sec 3.3, Supp A.3), labels, build_graph."""

from __future__ import annotations

import numpy as np
import pytest

from lego.errors import ConfigError
from lego.graph import (adjacency_pairs, build_graph, label_nodes, load_vocabulary, node_geometry, relation_edges,
                        up_direction)
from lego.language.grounding import Grounding, ViewChoice, ViewScores
from lego.segment import SegmentNode, SegmentTree, segment_body

# rows: 0 A, 1 B, 2 C, 7 D at level 1; 3 A1, 4 A2 (under A), 5 B1 (under B) at level 2; 6 A2a (under A2) at level 3
CENTROID = np.array([[0, 0, 0], [2.5, 0, 0], [10, 0, 0], [-1, 0, 0], [1.2, 0, 0], [2, 0, 0], [1.2, 0, 0], [10, 0, 1.5]], float)
RADIUS = np.array([2, 1, 1, .5, .5, .5, .1, 1], float)
LEVEL = np.array([1, 1, 1, 2, 2, 2, 3, 1])
PARENT = np.array([-1, -1, -1, 0, 0, 1, 4, -1])


def _pairs(mode: str) -> set[tuple[int, int]]:
    return {tuple(p) for p in adjacency_pairs(CENTROID, RADIUS, LEVEL, PARENT, mode).tolist()}


def test_adjacency_rules():
    # A-B: 2.5 <= 2 + 1; C-D: 1.5 <= 2 (along z); A2-B1: 0.8 <= 1 (level 2); across levels A-B1: 2 <= 2.5,
    # B-A2: 1.3 <= 1.5. Intersecting ancestor pairs A-A1, A-A2, A-A2a (grandparent), A2-A2a, B-B1 are not
    # adjacent; nor are disjoint spheres (A1-A2: 2.2 > 1, A2a-B1: 0.8 > 0.6, B-C ...).
    assert _pairs("all-levels") == {(0, 1), (2, 7), (4, 5), (0, 5), (1, 4)}
    assert _pairs("same-level") == {(0, 1), (2, 7), (4, 5)}


def test_adjacency_touching_spheres_and_degenerate_inputs():
    c = np.array([[0, 0, 0], [3, 0, 0], [0, 0, 0]], float)
    r = np.array([1, 2, 0], float)
    lv, par = np.ones(3, int), np.full(3, -1)
    assert adjacency_pairs(c, r, lv, par).tolist() == [[0, 1], [0, 2]]  # touching counts; 2 lies inside 0
    assert adjacency_pairs(c[:1], r[:1], lv[:1], par[:1]).shape == (0, 2)
    with pytest.raises(ConfigError, match="adjacency must be one of"):
        adjacency_pairs(c, r, lv, par, "all")


def test_geometry_encloses_the_body_and_leaves_out_stray_fragments():
    grid = np.stack(np.meshgrid(np.arange(10.0), np.arange(10.0), [0.0]), -1).reshape(-1, 3)  # 100 pts, spacing 1
    stray = np.array([[50.0, 0, 0], [51.0, 0, 0], [50.0, 1, 0]])  # 3 % of the node, far away
    twin = grid + [30.0, 0, 0]  # a second lobe as large as the first: part of the body
    means = np.concatenate([grid, stray, twin])
    body_and_stray = np.arange(103)
    c, r, lo, hi = node_geometry(means, [body_and_stray, np.arange(100)])
    np.testing.assert_allclose(c, [[4.5, 4.5, 0], [4.5, 4.5, 0]])
    np.testing.assert_allclose(r, [np.hypot(4.5, 4.5)] * 2)  # the enclosing sphere of the grid alone
    np.testing.assert_allclose(hi[0], [9, 9, 0])
    assert segment_body(means[body_and_stray], 0.05).sum() == 100
    # min_fragment=0 encloses every member, the stray fragment too
    c0, r0, _, hi0 = node_geometry(means, [body_and_stray], min_fragment=0.0)
    assert r0[0] > 40 and hi0[0][0] == 51
    # two lobes of one segment (its body has two fragments) are both enclosed
    both = np.concatenate([np.arange(100), np.arange(103, 203)])
    _, r2, lo2, hi2 = node_geometry(means, [both])
    np.testing.assert_allclose([lo2[0][0], hi2[0][0]], [0, 39])
    assert r2[0] > 19
    tiny = node_geometry(means, [np.array([100, 101])])  # too few points to have fragments
    np.testing.assert_allclose(tiny[0], [[50.5, 0, 0]])
    with pytest.raises(ConfigError, match="min_fragment"):
        node_geometry(means, [body_and_stray], min_fragment=1.0)


class TableEncoder:
    """Texts are embedded by a fixed table (hand-checkable cosines)."""

    model_id, dim = "table", 3
    TABLE = {"red mug": [1, 0, 0], "green leaf": [0, 1, 0], "blue box": [0, 0, 1]}

    def encode_texts(self, texts):
        return np.array([self.TABLE[t] for t in texts], np.float32)

    def encode_crops(self, crops):
        raise AssertionError("not used")


def _tree_and_means():
    """Root; level 1: node 1 = {0, 1} around x=0, node 2 = {2, 3} around x=3; level 2: node 3 = {0} under 1."""
    tree = SegmentTree([SegmentNode(0, 0, None, np.arange(4)), SegmentNode(1, 1, 0, np.array([0, 1])),
                        SegmentNode(2, 1, 0, np.array([2, 3])), SegmentNode(3, 2, 1, np.array([0]))], n_gaussians=4)
    means = np.array([[-1, 0, 0], [1, 0, 0], [2.5, 0, 0], [3.5, 0, 0]], float)
    return tree, means


def _grounding() -> Grounding:
    emb = np.array([[0.6, 0.8, 0], [0, 0, 1]], np.float32)  # nodes 1 and 3; node 2 was never seen
    choice = ViewChoice(view=1, score=0.5, visibility=1.0, coverage=0.5, iou=1.0, mask=2, box=(0, 0, 4, 2))
    zeros = np.zeros((4, 2), np.float32)
    scores = ViewScores(zeros, zeros, zeros, zeros, np.full((4, 2), -1, np.int32), np.zeros((4, 2), bool))
    return Grounding("table", 3, np.array([1, 3]), emb, {1: (choice,), 2: (), 3: ()}, scores)


def test_build_graph_nodes_edges_views_and_embeddings():
    tree, means = _tree_and_means()
    g = build_graph(tree, means, _grounding(), view_names=["a.png", "b.png"], min_fragment=0.0)
    assert list(g.ids) == [1, 2, 3] and g.levels == [1, 2]
    n1, n2, n3 = g.node(1), g.node(2), g.node(3)
    assert (n1.parent, n2.parent, n3.parent) == (None, None, 1)
    np.testing.assert_allclose(n2.centroid, [3, 0, 0])
    assert n2.radius == pytest.approx(0.5) and n1.radius == pytest.approx(1.0)
    np.testing.assert_array_equal(n1.members, [0, 1])
    assert n1.members.dtype == np.uint32 and n1.n_gaussians == 2
    # spheres of 1 (x=0, r=1) and 2 (x=3, r=0.5) do not meet; 3 is a point inside 1 (its parent)
    assert [(e.src, e.dst, e.kind) for e in g.edges] == [(1, 3, "hier")]
    assert n1.best_views[0].view == 1 and n1.best_views[0].name == "b.png" and n1.best_views[0].score == 0.5
    assert n1.attrs["views"][0]["mask"] == 2 and n2.best_views == ()
    np.testing.assert_allclose(n1.embeddings["table"], [0.6, 0.8, 0])
    assert "table" not in n2.embeddings and g.embedding_dims == {"table": 3}
    assert n1.label is None and n1.score is None
    # node 2 = {0.5, 3.5}: centroid 2, radius 1.5 reaches node 1's sphere (2 <= 1 + 1.5), not node 3 (x=-1)
    means2 = means.copy()
    means2[2] = [0.5, 0, 0]
    g2 = build_graph(tree, means2, _grounding(), min_fragment=0.0)
    assert {(e.src, e.dst) for e in g2.edges_of("adj")} == {(1, 2)}


def test_memberships_hold_every_gaussian_with_its_confidence_and_geometry_the_clustered():
    """Gaussian 4 (far out at x=20) was not clustered and was placed in node 2 with confidence 0.3: it
    is a member, the sphere ignores it, and the coverage counts it."""
    tree = SegmentTree([SegmentNode(0, 0, None, np.arange(6)), SegmentNode(1, 1, 0, np.array([0, 1])),
                        SegmentNode(2, 1, 0, np.array([2, 3, 4]), np.array([1, 1, 0.3], np.float32)),
                        SegmentNode(3, 2, 1, np.array([0]))], n_gaussians=6,
                       clustered=np.array([1, 1, 1, 1, 0, 0], bool))
    means = np.array([[-1, 0, 0], [1, 0, 0], [2.5, 0, 0], [3.5, 0, 0], [20, 0, 0], [40, 0, 0]], float)
    g = build_graph(tree, means, _grounding(), opacities=np.array([1, 1, 1, 1, 0.5, 0.5]), min_fragment=0.0)
    n2 = g.node(2)
    np.testing.assert_array_equal(n2.members, [2, 3, 4])
    np.testing.assert_allclose(n2.member_confidence, [1, 1, 0.3])
    np.testing.assert_allclose(n2.centroid, [3, 0, 0])
    assert n2.radius == pytest.approx(0.5)
    assert g.attrs["n_gaussians"] == 6
    assert g.stats()["coverage"] == pytest.approx({"gaussians": 5 / 6, "opacity": 4.5 / 5})


def test_sphere_margin_grows_the_adjacency_test_not_the_spheres():
    tree, means = _tree_and_means()
    # nodes 1 (x=0, r=1) and 2 (x=3, r=0.5) miss by 1.5: radii grown by 90% still miss, by 100% they touch
    for margin, adjacent in ((0.0, False), (0.9, False), (1.0, True)):
        g = build_graph(tree, means, _grounding(), min_fragment=0.0, sphere_margin=margin)
        assert ((1, 2) in {(e.src, e.dst) for e in g.edges_of("adj")}) == adjacent
        assert (g.node(1).radius, g.node(2).radius) == pytest.approx((1.0, 0.5))
        assert g.attrs["sphere_margin"] == margin
    with pytest.raises(ConfigError, match="sphere_margin"):
        build_graph(tree, means, _grounding(), sphere_margin=-0.1)


def test_labels_from_a_vocabulary_file(tmp_path):
    vocab = tmp_path / "vocab.txt"
    vocab.write_text("# labels\nred mug\n\ngreen leaf\nblue box\nred mug\n")
    assert load_vocabulary(vocab) == ["red mug", "green leaf", "blue box"]
    tree, means = _tree_and_means()
    g = build_graph(tree, means, _grounding(), vocabulary=vocab, encoder=TableEncoder())
    # node 1 = (0.6, 0.8, 0): cos 0.6 with "red mug", 0.8 with "green leaf"; node 3 = "blue box" exactly
    assert (g.node(1).label, g.node(3).label, g.node(2).label) == ("green leaf", "blue box", None)
    assert g.node(1).score == pytest.approx(0.8) and g.node(3).score == pytest.approx(1.0)
    labels, scores = label_nodes(np.eye(3, dtype=np.float32), ["red mug", "blue box"], TableEncoder())
    assert labels == ["red mug", "red mug", "blue box"] and scores.tolist() == [1, 0, 1]


def test_label_and_input_errors(tmp_path):
    tree, means = _tree_and_means()
    with pytest.raises(ConfigError, match="holds no labels"):
        load_vocabulary(["", "  "])
    with pytest.raises(ConfigError, match="cannot read vocabulary file"):
        load_vocabulary(tmp_path / "missing.txt")
    with pytest.raises(ConfigError, match="need the grounding and its encoder"):
        build_graph(tree, means, _grounding(), vocabulary=["red mug"])
    other = TableEncoder()
    other.model_id = "clip-onnx:other"
    with pytest.raises(ConfigError, match="label encoder is 'clip-onnx:other'"):
        build_graph(tree, means, _grounding(), vocabulary=["red mug"], encoder=other)
    with pytest.raises(ConfigError, match=r"means must be \[4, 3\]"):
        build_graph(tree, means[:3])
    with pytest.raises(ConfigError, match="prompt"):
        label_nodes(np.eye(3, dtype=np.float32), ["red mug"], TableEncoder(), prompt="a photo")


def test_labels_with_tiny_clip_match_the_query_side(tmp_path, monkeypatch):
    from fixtures.tiny_clip import make_tiny_clip
    from lego.language.clip_onnx import ClipEncoder
    from lego_graph.encoders import resolve_text_encoder

    enc = ClipEncoder(make_tiny_clip(tmp_path / "tiny-clip-graph", name="tiny-clip-graph", seed=1))
    tree, means = _tree_and_means()
    crops_emb = enc.encode_images([np.full((8, 8, 3), c, np.float32) for c in (0.2, 0.8)])
    g0 = _grounding()
    grounding = Grounding(enc.model_id, enc.dim, g0.node_ids, crops_emb, g0.views, g0.scores)
    vocab = ["red mug", "green leaf", "bicycle", "flowerpot"]
    g = build_graph(tree, means, grounding, vocabulary=vocab, encoder=enc, prompt="a photo of a {}")
    monkeypatch.setenv("LEGO_MODELS", str(tmp_path))
    text = resolve_text_encoder(enc.model_id).encode([f"a photo of a {v}" for v in vocab])
    for node_id, e in zip((1, 3), crops_emb):
        sims = text @ e
        assert g.node(node_id).label == vocab[int(sims.argmax())]
        assert g.node(node_id).score == pytest.approx(float(sims.max()), abs=1e-5)
    np.testing.assert_allclose(g.node(3).embeddings[enc.model_id], crops_emb[1])


# -- directed relations --------------------------------------------------------------------------------
def _boxes(*boxes):
    return np.array([b[0] for b in boxes], float), np.array([b[1] for b in boxes], float)


def test_relations_from_boxes_in_the_up_frame():
    """A table (0), a box on it (1), a mug on the box (2), a mug beside the box (3), a lamp hanging
    high above the table (4) and a pen inside the box (5); z is up."""
    bmin, bmax = _boxes(((0, 0, 0), (10, 10, 4)), ((1, 1, 4), (4, 4, 7)), ((2, 2, 7.1), (3, 3, 8)),
                        ((5, 1, 4), (6, 2, 5.5)), ((4, 4, 9), (6, 6, 10)), ((2, 2, 5), (2.2, 2.2, 6.5)))
    pairs = np.array([[0, 1], [1, 2], [1, 3], [0, 4], [1, 5], [0, 3]])
    rows, types = relation_edges(bmin, bmax, pairs, np.array([0, 0, 1.0]))
    got = {(int(a), int(b)): t for (a, b), t in zip(rows, types)}
    assert got == {(1, 0): "on", (2, 1): "on", (1, 3): "beside", (4, 0): "above", (5, 1): "inside", (3, 0): "on"}
    # scale-free: the same scene 100 times larger, and turned so that the up direction is x
    big = relation_edges(100 * bmin, 100 * bmax, pairs, np.array([0, 0, 1.0]))
    assert dict(zip(map(tuple, big[0].tolist()), big[1])) == got
    turn = np.array([[0, 0, 1], [0, 1, 0], [-1, 0, 0]], float)  # z -> x
    tb = np.stack([bmin @ turn.T, bmax @ turn.T])
    tmin, tmax = tb.min(0), tb.max(0)
    turned = relation_edges(tmin, tmax, pairs, turn @ np.array([0, 0, 1.0]))
    assert dict(zip(map(tuple, turned[0].tolist()), turned[1])) == got
    # upside down, "on" becomes "under" read the other way: the table is on the box
    flipped = dict(zip(map(tuple, relation_edges(bmin, bmax, pairs, np.array([0, 0, -1.0]))[0].tolist()),
                       relation_edges(bmin, bmax, pairs, np.array([0, 0, -1.0]))[1]))
    assert flipped[(0, 1)] == "on" and flipped[(1, 2)] == "on"
    assert relation_edges(bmin, bmax, np.zeros((0, 2), np.int64), np.array([0, 0, 1.0]))[1] == []


def test_up_direction_is_the_mean_camera_up():
    def cam(up_world):  # an OpenCV camera whose -y axis is up_world
        y = -np.asarray(up_world, float)
        x = np.cross(y, [0.3, 0.5, 0.8])
        x /= np.linalg.norm(x)
        z = np.cross(x, y)
        m = np.eye(4)
        m[:3, :3] = np.stack([x, y, z])
        return m

    up, agreement = up_direction(np.stack([cam([0, 0, 1]), cam([0, 0.2, 0.98])]))
    assert up[2] > 0.99 and 0.99 < agreement <= 1
    with pytest.raises(ConfigError, match="cancel out"):
        up_direction(np.stack([cam([0, 0, 1]), cam([0, 0, -1])]))


def test_build_graph_stores_rel_edges_and_the_up_it_used():
    tree, means = _tree_and_means()
    means2 = means.copy()
    means2[2] = [0.5, 0, 0]  # nodes 1 and 2 adjacent (see above), side by side along x
    g = build_graph(tree, means2, _grounding(), min_fragment=0.0, up=(0, 0, 2))
    assert g.attrs["relations"] == {"up": [0.0, 0.0, 1.0], "up_source": "given"}
    assert build_graph(tree, means2, _grounding(), min_fragment=0.0).relations()[1] == ()
    with pytest.raises(ConfigError, match="up direction"):
        build_graph(tree, means2, _grounding(), up=(0, 0, 0))
