"""lego_graph.index: exact and IVF search, level restriction, nprobe calibration, serialisation."""

from __future__ import annotations

import numpy as np
import pytest

from lego_graph.errors import DimensionMismatch, IndexError_
from lego_graph.index import IndexParams, NodeIndex, normalise_rows
from lego_graph.synthetic import clustered_vectors, uniform_vectors

# three 2-D nodes: 10 along x, 20 at 45 degrees, 30 along y; levels 1, 2, 2
IDS = np.array([10, 20, 30])
VECS = np.array([[2.0, 0.0], [1.0, 1.0], [0.0, 3.0]])  # not unit: normalised by the index
LEVELS = np.array([1, 2, 2])


def recall(found: np.ndarray, truth: np.ndarray) -> float:
    return float(np.mean([len(set(f) & set(t)) / len(t) for f, t in zip(found, truth)]))


def test_exact_search_by_hand():
    index = NodeIndex(IDS, VECS, LEVELS)
    assert index.exact and index.kind == "flat" and len(index) == 3 and index.dim == 2
    ids, scores = index.search(np.array([1.0, 0.2]), 2)  # a [d] query
    assert ids.tolist() == [[10, 20]]
    c = 1 / np.sqrt(1.04)
    assert scores[0] == pytest.approx([c, c * 1.2 / np.sqrt(2)], abs=1e-6)
    ids, scores = index.search(np.array([[0.0, 1.0], [1.0, 0.0]]), 5)  # k > n pads
    assert ids.tolist() == [[30, 20, 10, -1, -1], [10, 20, 30, -1, -1]]
    assert np.isneginf(scores[:, 3:]).all()
    assert index.search(np.array([1.0, 0.0]), 2, levels=[2])[0].tolist() == [[20, 30]]
    assert index.search(np.array([1.0, 0.0]), 2, levels=[5])[0].tolist() == [[-1, -1]]
    assert index.scores(np.array([0.0, 2.0]), np.array([30, 10])) == pytest.approx([1.0, 0.0], abs=1e-6)


def test_bad_queries_and_inputs():
    index = NodeIndex(IDS, VECS, LEVELS)
    with pytest.raises(DimensionMismatch, match="query vectors have 3 dimensions, the index has 2"):
        index.search(np.ones(3), 1)
    with pytest.raises(IndexError_, match="k must be an int >= 1"):
        index.search(np.ones(2), 0)
    with pytest.raises(IndexError_, match=r"nodes \[99\] are not in the index"):
        index.scores(np.ones(2), np.array([10, 99]))
    with pytest.raises(DimensionMismatch, match="query vector has 3 dimensions"):
        index.scores(np.ones(3), np.array([10]))
    with pytest.raises(IndexError_, match="3 ids, 2 levels and 3 vectors"):
        NodeIndex(IDS, VECS, LEVELS[:2])
    with pytest.raises(DimensionMismatch, match="vectors must have shape"):
        NodeIndex(IDS, VECS[0], LEVELS)
    with pytest.raises(IndexError_, match="IndexParams.nlist must be an int >= 0"):
        IndexParams(nlist=-1)
    with pytest.raises(IndexError_, match="target_recall must be in"):
        IndexParams(target_recall=0)


def test_empty_index():
    index = NodeIndex(np.zeros(0), np.zeros((0, 4)), np.zeros(0))
    ids, scores = index.search(np.ones(4), 3)
    assert ids.tolist() == [[-1, -1, -1]] and np.isneginf(scores).all()
    assert index.scores(np.ones(4), np.zeros(0, np.int64)).shape == (0,)
    with pytest.raises(IndexError_, match="it is empty"):
        index.scores(np.ones(4), np.array([1]))
    assert NodeIndex.from_bytes(index.to_bytes(), np.zeros((0, 4))).search(np.ones(4), 1)[0].tolist() == [[-1]]


N = 4000


@pytest.fixture(scope="module")
def clustered():
    x, centres = clustered_vectors(N, 32, n_centres=200, seed=1)
    q, _ = clustered_vectors(100, 32, centres=centres, spread=0.8, seed=2)
    levels = np.arange(N) % 4 + 1
    return x, q, levels


@pytest.fixture(scope="module")
def ivf(clustered):
    x, _, levels = clustered
    return NodeIndex(np.arange(N) * 3, x, levels, IndexParams(exact_threshold=1000))  # ids need not be positions


def test_ivf_above_the_threshold_reaches_the_target_recall(clustered, ivf):
    x, q, levels = clustered
    ids = np.arange(N) * 3
    exact = NodeIndex(ids, x, levels)
    assert exact.kind == "flat" and ivf.kind == "ivf" and not ivf.exact
    assert len(ivf._centroids) == 64  # the power of two nearest sqrt(4000) = 63
    assert 1 <= ivf.nprobe < 64  # calibrated: clustered data needs few lists
    truth, truth_scores = exact.search(q, 10)
    found, found_scores = ivf.search(q, 10)
    assert recall(found, truth) >= 0.95
    agree = found == truth
    assert np.allclose(found_scores[agree], truth_scores[agree], atol=1e-5)  # IVF-Flat scores are exact


def test_structureless_vectors_fall_back_to_exact_search(clustered, ivf):
    _, q, levels = clustered
    u = uniform_vectors(N, 32, seed=3)
    index = NodeIndex(np.arange(N), u, levels, ivf.params)  # needs more than 1/8 of the lists: exact instead
    assert index.kind == "flat" and index.nprobe == 0 and ivf.nprobe * 8 <= 64
    assert np.array_equal(index.search(q, 10)[0], NodeIndex(np.arange(N), u, levels).search(q, 10)[0])
    assert NodeIndex.from_bytes(index.to_bytes(), u).kind == "flat"


def test_explicit_ivf_parameters(clustered):
    x, q, levels = clustered
    every = NodeIndex(np.arange(N), x, levels, IndexParams(exact_threshold=10, nlist=16, nprobe=16))
    assert len(every._centroids) == 16 and every.nprobe == 16  # all lists: exact
    truth = NodeIndex(np.arange(N), x, levels).search(q, 10)[0]
    assert recall(every.search(q, 10)[0], truth) == 1.0


def test_level_restricted_ivf_search(clustered, ivf):
    x, q, levels = clustered
    exact = NodeIndex(ivf.ids, x, levels)
    # a level set of more than exact_threshold (1000) nodes is searched in the IVF with a selector ...
    found = ivf.search(q, 10, levels=[1, 2])[0]
    assert set(levels[found.ravel() // 3]) <= {1, 2}
    assert recall(found, exact.search(q, 10, levels=[1, 2])[0]) >= 0.9
    # ... a smaller one (1000 nodes) exactly over its rows
    assert np.array_equal(ivf.search(q, 10, levels=[3])[0], exact.search(q, 10, levels=[3])[0])
    assert np.array_equal(ivf.search(q, 7, levels=[1, 2, 3, 4])[0], ivf.search(q, 7)[0])


@pytest.mark.parametrize("kind", ["flat", "ivf"])
def test_serialisation_round_trip(clustered, ivf, kind):
    x, q, levels = clustered
    index = ivf if kind == "ivf" else NodeIndex(ivf.ids, x, levels)
    blob = index.to_bytes()
    assert len(blob) < x.nbytes / 4  # the vectors are not in the blob
    again = NodeIndex.from_bytes(blob, x)
    assert again.kind == index.kind and again.nprobe == index.nprobe and again.params == index.params
    assert np.array_equal(again.search(q, 10)[0], index.search(q, 10)[0])
    assert np.array_equal(again.search(q, 5, levels=[2])[0], index.search(q, 5, levels=[2])[0])
    assert NodeIndex.checksum(blob) == NodeIndex.checksum(again.to_bytes())


def test_from_bytes_refuses_garbage_and_mismatched_vectors(clustered, ivf):
    x, _, _ = clustered
    blob = ivf.to_bytes()
    with pytest.raises(IndexError_, match="serialised index is unreadable"):
        NodeIndex.from_bytes(b"not an index", x)
    with pytest.raises(IndexError_, match="serialised index is unreadable"):
        NodeIndex.from_bytes(blob[: len(blob) // 2], x)
    with pytest.raises(IndexError_, match=r"holds 4000 ids of 32 dimensions, the embeddings are \[10, 32\]"):
        NodeIndex.from_bytes(blob, x[:10])
    with pytest.raises(IndexError_, match="the embeddings are"):
        NodeIndex.from_bytes(blob, x[:, :16])
    assert NodeIndex.checksum(blob) != NodeIndex.checksum(blob[:-1] + bytes([blob[-1] ^ 1]))


def test_normalise_rows_keeps_zero_rows():
    out = normalise_rows(np.array([[3.0, 4.0], [0.0, 0.0]]))
    assert out.dtype == np.float32 and np.allclose(out, [[0.6, 0.8], [0, 0]])
