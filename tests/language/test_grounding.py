"""Optimal view selection and grounding (Sec 3.3) on a hand-built 2x4-pixel, two-view case.

Tree (7 Gaussians): root 0; level 1: node 1 = {0, 1, 2, 6}, node 2 = {3, 4}; level 2: node 3 = {0, 1}
(under 1), node 4 = {3} (under 2). Gaussian 5 is in no segment, Gaussian 6 is never visible.

View 0, top-2 contributors (id weight) per pixel, and the level-1 / level-2 projected labels:

    (0,0) 0 .9 | 3 .05 -> 1 / 3    (0,1) 1 .8        -> 1 / 3    (0,2) 3 .6 | 0 .3 -> 2 / 4   (0,3) 5 .9      -> - / -
    (1,0) 2 .7         -> 1 / -    (1,1) 2 .3 | 4 .3 -> - / -    (1,2) nothing     -> - / -   (1,3) 4 .4 | 3 .4 -> 2 / -

SAM masks of view 0: M0 = left 2x2 block, M1 = {(0,2), (0,3), (1,3)}, M2 = {(0,0), (0,1)}.
View 1: every pixel is Gaussian 3 with weight 1; one SAM mask, the whole image.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from fixtures.tiny_clip import tiny_clip_dir  # noqa: F401 (fixture)
from lego.errors import ConfigError, MaskError, RunDirError
from lego.language.clip_onnx import ClipEncoder
from lego.language.grounding import Grounding, ViewScores, ground_segments, project_segments, view_scores
from lego.masks.maskset import MaskSet
from lego.render.contributions import Contributions
from lego.segment import SegmentNode, SegmentTree

H, W = 2, 4


def _tree() -> SegmentTree:
    g = lambda *ids: np.array(ids, np.int64)  # noqa: E731
    return SegmentTree([
        SegmentNode(0, 0, None, g(0, 1, 2, 3, 4, 5, 6)), SegmentNode(1, 1, 0, g(0, 1, 2, 6)),
        SegmentNode(2, 1, 0, g(3, 4)), SegmentNode(3, 2, 1, g(0, 1)), SegmentNode(4, 2, 2, g(3)),
    ], n_gaussians=7)


def _contrib(pixels: dict[tuple[int, int], list[tuple[int, float]]], K: int = 2) -> Contributions:
    ids = torch.full((H, W, K), -1, dtype=torch.int32)
    w = torch.zeros((H, W, K))
    for (r, c), slots in pixels.items():
        for k, (g, wt) in enumerate(slots):
            ids[r, c, k], w[r, c, k] = g, wt
    return Contributions(ids, w, torch.ones(H, W), w.sum(-1))


def _masks(*cells_per_mask) -> MaskSet:
    m = np.zeros((len(cells_per_mask), H, W), bool)
    for i, cells in enumerate(cells_per_mask):
        for r, c in cells:
            m[i, r, c] = True
    return MaskSet(m, np.zeros(len(m), np.int8), np.ones(len(m), np.float32))


VIEW0 = _contrib({(0, 0): [(0, .9), (3, .05)], (0, 1): [(1, .8)], (0, 2): [(3, .6), (0, .3)], (0, 3): [(5, .9)],
                  (1, 0): [(2, .7)], (1, 1): [(2, .3), (4, .3)], (1, 3): [(4, .4), (3, .4)]})
VIEW1 = _contrib({(r, c): [(3, 1.0)] for r in range(H) for c in range(W)})
MASKS0 = _masks([(0, 0), (0, 1), (1, 0), (1, 1)], [(0, 2), (0, 3), (1, 3)], [(0, 0), (0, 1)])
MASKS1 = _masks([(r, c) for r in range(H) for c in range(W)])
IMAGES = [np.arange(H * W * 3, dtype=np.float32).reshape(H, W, 3) / (H * W * 3), np.full((H, W, 3), 0.25, np.float32)]


class ColourEncoder:
    """A hand-checkable encoder: a crop's embedding is its mean colour plus a constant, normalised."""

    model_id, dim = "colour", 4

    def encode_crops(self, crops):
        rows = np.array([[*c.image.reshape(-1, 3).mean(0), 1.0] for c in crops], np.float32)
        return rows / np.linalg.norm(rows, axis=1, keepdims=True)

    def encode_texts(self, texts):
        raise AssertionError("not used")


def test_projected_label_map():
    labels = np.array([0, 0, 0, 1, 1, -1, 0])  # level 1: node 1 -> 0, node 2 -> 1
    expected = [[0, 0, 1, -1], [0, -1, -1, 1]]
    np.testing.assert_array_equal(project_segments(VIEW0, labels), expected)
    # a lower threshold lets the 0.3 / 0.3 pixel go to the first of the tied labels
    assert project_segments(VIEW0, labels, min_weight=0.3)[1, 1] == 0


def test_view_scores_by_hand():
    s = view_scores(_tree(), [VIEW0, VIEW1], [MASKS0, MASKS1])
    # view 0, level 1: node 1 sees 3 of 4 Gaussians, covers 3/8, best mask M0 (IoU 3/4);
    # node 2 sees 2/2, covers 2/8, best mask M1 (IoU 2/3)
    np.testing.assert_allclose(s.visibility[1:, 0], [3 / 4, 1, 1, 1])
    np.testing.assert_allclose(s.coverage[1:, 0], [3 / 8, 2 / 8, 2 / 8, 1 / 8])
    np.testing.assert_allclose(s.iou[1:, 0], [3 / 4, 2 / 3, 1, 1 / 3], rtol=1e-6)
    np.testing.assert_array_equal(s.best_mask[1:, 0], [0, 1, 2, 1])
    np.testing.assert_allclose(s.score[1:, 0], [3 / 4 * 3 / 8 * 3 / 4, 2 / 8 * 2 / 3, 2 / 8, 1 / 8 / 3], rtol=1e-6)
    # view 1: node 2 half visible, full coverage, IoU 1; node 4 all of it; node 1 and 3 unseen
    np.testing.assert_allclose(s.score[1:, 1], [0, 1 / 2, 0, 1])
    np.testing.assert_array_equal(s.best_mask[1:, 1], [-1, 0, -1, 0])
    assert (s.score[0] == 0).all()  # the root is never scored
    np.testing.assert_array_equal(s.top_views(3)[1:], [[0, -1], [1, 0], [0, -1], [1, 0]])
    # every pixel of these 2 x 4 views is on the border: a segment is cut wherever it is projected
    np.testing.assert_array_equal(s.cut[1:], s.coverage[1:] > 0)


def test_complete_views_rank_before_views_that_cut_the_segment():
    score = np.array([[0, 0, 0], [0.5, 0.2, 0.1], [0.5, 0.2, 0.0]], np.float32)
    cut = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 1]], bool)  # node 1: its best view is a close-up
    zeros = np.zeros_like(score)
    s = ViewScores(score, zeros, zeros, zeros, np.zeros(score.shape, np.int32), cut)
    np.testing.assert_array_equal(s.top_views(2)[1:], [[1, 2], [0, 1]])  # node 2: all cut, S order
    np.testing.assert_array_equal(s.top_views(3)[1:], [[1, 2, 0], [0, 1, -1]])
    np.testing.assert_array_equal(s.top_views(2, complete_first=False)[1:], [[0, 1], [0, 1]])


def test_views_whose_mask_misses_the_segment_are_not_used():
    s = view_scores(_tree(), [VIEW0, VIEW1], [MASKS0, MASKS1])
    # IoU with m*: node 2 = 2/3 (view 0) and 1 (view 1); node 4 = 1/3 (view 0) and 1 (view 1)
    np.testing.assert_array_equal(s.top_views(2, min_iou=0.5)[1:], [[0, -1], [1, 0], [0, -1], [1, -1]])
    np.testing.assert_array_equal(s.top_views(2, min_iou=0.8)[1:], [[-1, -1], [1, -1], [0, -1], [1, -1]])
    g = ground_segments(_tree(), [VIEW0, VIEW1], [MASKS0, MASKS1], IMAGES, ColourEncoder(), min_iou=0.8)
    np.testing.assert_array_equal(g.node_ids, [2, 3, 4])  # node 1 (IoU 3/4 at best) gets no embedding
    assert g.views[1] == () and [c.view for c in g.views[4]] == [1]


def test_grounding_crops_views_and_mean_embedding():
    enc = ColourEncoder()
    g = ground_segments(_tree(), [VIEW0, VIEW1], [MASKS0, MASKS1], IMAGES, enc, tau=3)
    assert g.model_id == "colour" and g.dim == 4
    np.testing.assert_array_equal(g.node_ids, [1, 2, 3, 4])
    assert [c.view for c in g.views[2]] == [1, 0] and [c.view for c in g.views[1]] == [0]
    c = g.views[2][1]
    assert (c.mask, c.box) == (1, (2, 0, 4, 2)) and c.score == pytest.approx(1 / 6)
    # node 2: mean of the embeddings of its view-1 crop (all 0.25) and its view-0 crop by M1,
    # whose pixel (1, 2) lies outside M1 and is filled with white
    crop0 = IMAGES[0][0:2, 2:4].copy()
    crop0[1, 0] = 1.0
    e = lambda img: np.array([*img.reshape(-1, 3).mean(0), 1.0]) / np.linalg.norm([*img.reshape(-1, 3).mean(0), 1.0])  # noqa: E731
    expected = e(IMAGES[1]) + e(crop0)
    np.testing.assert_allclose(g.embedding(2), expected / np.linalg.norm(expected), rtol=1e-5)
    np.testing.assert_allclose(np.linalg.norm(g.embeddings, axis=1), 1.0, atol=1e-6)
    # tau = 1 keeps only the best view
    g1 = ground_segments(_tree(), [VIEW0, VIEW1], [MASKS0, MASKS1], IMAGES, enc, tau=1)
    assert [c.view for c in g1.views[2]] == [1]
    np.testing.assert_allclose(g1.embedding(2), e(IMAGES[1]), rtol=1e-5)


def test_grounding_save_load_round_trip(tmp_path):
    g = ground_segments(_tree(), [VIEW0, VIEW1], [MASKS0, MASKS1], IMAGES, ColourEncoder())
    g.save(tmp_path / "grounding.npz")
    back = Grounding.load(tmp_path / "grounding.npz")
    assert (back.model_id, back.dim, back.views) == (g.model_id, g.dim, g.views)
    np.testing.assert_array_equal(back.node_ids, g.node_ids)
    np.testing.assert_array_equal(back.embeddings, g.embeddings)
    np.testing.assert_array_equal(back.scores.best_mask, g.scores.best_mask)
    np.testing.assert_array_equal(back.scores.score, g.scores.score)
    (tmp_path / "other.npz").write_bytes(b"not a grounding")
    with pytest.raises(RunDirError, match="cannot read grounding file"):
        Grounding.load(tmp_path / "other.npz")


def test_unseen_segment_gets_no_embedding():
    g = ground_segments(_tree(), [VIEW1], [MASKS1], IMAGES[1:], ColourEncoder())
    np.testing.assert_array_equal(g.node_ids, [2, 4])
    assert g.embedding(1) is None and g.views[1] == ()


def test_grounding_with_tiny_clip(tiny_clip_dir):
    enc = ClipEncoder(tiny_clip_dir)
    g = ground_segments(_tree(), [VIEW0, VIEW1], [MASKS0, MASKS1], lambda v: IMAGES[v], enc, batch_size=2)
    assert g.model_id == "clip-onnx:tiny-clip" and g.embeddings.shape == (4, 16)
    np.testing.assert_allclose(np.linalg.norm(g.embeddings, axis=1), 1.0, atol=1e-5)
    again = ground_segments(_tree(), [VIEW0, VIEW1], [MASKS0, MASKS1], IMAGES, enc, batch_size=64)
    np.testing.assert_allclose(g.embeddings, again.embeddings, atol=1e-5)


def test_bad_inputs_are_refused():
    tree = _tree()
    with pytest.raises(ConfigError, match="one of each per view"):
        view_scores(tree, [VIEW0], [MASKS0, MASKS1])
    with pytest.raises(MaskError, match="view 0: masks are 3x4"):
        view_scores(tree, [VIEW0], [MaskSet.empty(3, 4)])
    with pytest.raises(ConfigError, match="tau"):
        ground_segments(tree, [VIEW0], [MASKS0], IMAGES, ColourEncoder(), tau=0)
    with pytest.raises(ConfigError, match="background"):
        ground_segments(tree, [VIEW0], [MASKS0], IMAGES, ColourEncoder(), background=(0, 0, 255))
    with pytest.raises(ConfigError, match="min_iou"):
        ground_segments(tree, [VIEW0], [MASKS0], IMAGES, ColourEncoder(), min_iou=1.5)
