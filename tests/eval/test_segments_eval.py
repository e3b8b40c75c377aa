"""Segmentation metrics (lego.eval.segments) on a hand-made ground truth, the per-level renders
(lego.viz), and `lego eval segments` end to end on the tiny synthetic scene (slow)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from lego.eval.segments import match_clusters, render_labels, score_tree
from lego.render.contributions import Contributions
from lego.segment import SegmentNode, SegmentTree
from lego.synthetic.groundtruth import GroundTruth, GTNode
from lego.viz import node_colors, render_segments, save_segment_renders


def _truth() -> GroundTruth:
    """Object A (parts A1, A2) and object B (a leaf); Gaussians [A1, A1, A2, A2, B, B]; one 1 x 6 view
    whose pixel p shows Gaussian p."""
    nodes = [GTNode(0, "scene", 0, None, None, -1), GTNode(1, "a", 1, 0, "t", 1), GTNode(2, "a1", 2, 1, "t", 1),
             GTNode(3, "a2", 2, 1, "t", 1), GTNode(4, "b", 1, 0, "t", 4)]
    ids = np.array([[0, 1, 2], [0, 1, 2], [0, 1, 3], [0, 1, 3], [0, 4, 4], [0, 4, 4]])
    maps = np.stack([np.zeros(6), [1, 1, 1, 1, 4, 4], [2, 2, 3, 3, 4, 4]]).reshape(3, 1, 6).astype(np.int32)
    return GroundTruth(nodes, [], [], ids, ["v0"], maps={0: maps})


def _view() -> Contributions:
    ids = torch.tensor([[p, -1] for p in range(6)], dtype=torch.int32).reshape(1, 6, 2)
    w = torch.tensor([[1.0, 0.0]] * 6).reshape(1, 6, 2)
    return Contributions(ids, w, torch.ones(1, 6), torch.ones(1, 6))


def _tree(split_a: bool, n: int = 6, b=(4, 5)) -> SegmentTree:
    nodes = [SegmentNode(0, 0, None, np.arange(n)), SegmentNode(1, 1, 0, np.arange(4)),
             SegmentNode(2, 1, 0, np.array(b))]
    if split_a:
        nodes += [SegmentNode(3, 2, 1, np.array([0, 1])), SegmentNode(4, 2, 1, np.array([2, 3]))]
    return SegmentTree(nodes, n)


def test_match_clusters_is_one_to_one_and_never_matches_the_root():
    truth = np.array([5, 5, 5, 6, 6, 7])
    pred = np.array([1, 1, 2, 2, 2, 0])
    match, iou = match_clusters(pred, truth)
    assert match == {5: 1, 6: 2}  # 5 -> 1 (IoU 2/3); 6 -> 2 (IoU 2/3); 7 only overlaps the root
    assert iou == pytest.approx({5: 2 / 3, 6: 2 / 3, 7: 0.0})


def test_perfect_tree_scores_one():
    m = score_tree(_tree(True), _truth(), np.ones(6, bool), [_view()])
    assert [s.miou3d for s in m.levels] == [1.0, 1.0]
    assert [s.miou2d for s in m.levels] == [1.0, 1.0]
    assert [(s.precision, s.recall, s.miou3d_clustered) for s in m.levels] == [(1.0, 1.0, 1.0)] * 2
    assert (m.tree_depth, m.gt_depth, m.clustered) == (2, 2, 1.0)


def test_an_unsplit_parent_loses_one_part():
    m = score_tree(_tree(False), _truth(), np.ones(6, bool), [_view()])
    assert m.levels[0].miou3d == 1.0
    # depth 2 cells {A1, A2, B} against {A, B}: B 1.0, one of A1/A2 gets A (IoU 0.5), the other 0
    assert m.levels[1].miou3d == pytest.approx(0.5) and m.levels[1].miou2d == pytest.approx(0.5)
    # both tree cells are matched at IoU >= 0.5, but only two of the three parts: under-segmentation
    # costs the recall, not the precision
    assert (m.levels[1].precision, m.levels[1].recall) == (1.0, pytest.approx(2 / 3))
    assert m.tree_depth == 1


def test_an_over_segmented_level_has_a_precision_below_one():
    nodes = [SegmentNode(0, 0, None, np.arange(6)), SegmentNode(1, 1, 0, np.arange(4)),
             SegmentNode(2, 1, 0, np.array([4])), SegmentNode(3, 1, 0, np.array([5])),
             SegmentNode(4, 2, 1, np.array([0, 1])), SegmentNode(5, 2, 1, np.array([2, 3]))]
    m = score_tree(SegmentTree(nodes, 6), _truth(), np.ones(6, bool), [_view()])
    # level 1 cells {A, B', B''} against {A, B}: A 1.0, B matched to one half (IoU 0.5), the other half
    # matches nothing
    assert m.levels[0].precision == pytest.approx(2 / 3) and m.levels[0].recall == 1.0
    assert m.levels[0].miou3d == pytest.approx((1.0 + 0.5) / 2)
    assert m.levels[0].clusters == 3 and m.levels[0].gt_nodes == 2


def test_a_tree_deeper_than_the_ground_truth_is_scored_against_its_deepest_level():
    nodes = [SegmentNode(0, 0, None, np.arange(6)), SegmentNode(1, 1, 0, np.arange(4)),
             SegmentNode(2, 1, 0, np.array([4, 5])), SegmentNode(3, 2, 1, np.array([0, 1])),
             SegmentNode(4, 2, 1, np.array([2, 3])), SegmentNode(5, 3, 3, np.array([0])),
             SegmentNode(6, 3, 3, np.array([1]))]
    m = score_tree(SegmentTree(nodes, 6), _truth(), np.ones(6, bool), [_view()])
    assert [s.level for s in m.levels] == [1, 2, 3] and (m.tree_depth, m.gt_depth) == (3, 2)
    # level 3 cells {a1', a1'', A2, B} against depth 2 {A1, A2, B}: A1 matched at 0.5
    assert m.levels[2].miou3d == pytest.approx((0.5 + 1 + 1) / 3)
    assert m.levels[2].precision == pytest.approx(3 / 4) and m.levels[2].recall == 1.0
    assert m.mean_miou3d == pytest.approx((1 + 1 + 2.5 / 3) / 3)


def test_a_gaussian_without_a_segment_lowers_the_iou():
    include = np.array([True] * 5 + [False])
    m = score_tree(_tree(True, b=(4,)), _truth(), include, [_view()])
    assert m.levels[0].miou3d == pytest.approx((1.0 + 0.5) / 2)  # Gaussian 5 (of B) is in the root
    assert m.levels[0].miou3d_clustered == 1.0  # the secondary figure does not see it
    assert m.levels[0].precision == 1.0 and m.levels[0].recall == 1.0  # B's cell still has IoU 0.5
    assert m.levels[0].miou2d == pytest.approx((1.0 + 0.5) / 2)  # pixel 5 renders the root
    assert m.clustered == pytest.approx(5 / 6)


def test_render_labels_votes_by_summed_weight():
    ids = torch.tensor([[[0, 1, 2], [2, -1, -1], [-1, -1, -1]]], dtype=torch.int32)  # 1 x 3, K = 3
    w = torch.tensor([[[0.4, 0.35, 0.25], [0.9, 0.0, 0.0], [0.0, 0.0, 0.0]]])
    c = Contributions(ids, w, torch.ones(1, 3), w.sum(-1))
    labels = np.array([7, 8, 8])
    assert render_labels(labels, c).tolist() == [[8, 8, -1]]


def test_segment_renders(tmp_path):
    tree, view = _tree(True), _view()
    rgb = render_segments(tree, view, 2)
    colors = node_colors(len(tree))
    assert np.allclose(rgb[0, 0], colors[3]) and np.allclose(rgb[0, 2], colors[4]) and np.allclose(rgb[0, 4], colors[2])
    assert len({tuple(c) for c in colors.round(3)}) == len(tree)
    path = save_segment_renders(tmp_path / "seg.png", tree, [view, view], images=[np.zeros((1, 6, 3))] * 2)
    from PIL import Image

    with Image.open(path) as im:
        assert im.size[0] == 3 * (6 + 2) * 2 and im.size[1] > 2 * (1 + 2) * 2


@pytest.mark.slow
def test_cli_on_the_tiny_synthetic_scene(tmp_path):
    from lego.synthetic import synthesize
    from lego_cli.lego import app

    scene = tmp_path / "scene"
    synthesize(scene, "tiny", 0, quiet=True, sam_profile="mild", encoder_profile="mild")  # figures measured at mild
    result = CliRunner().invoke(app, ["eval", "segments", str(scene), "--iterations", "300", "--json",
                                      "--out", str(tmp_path / "run"), "--set", "levels.view_stacking=false"])
    assert result.exit_code == 0, result.output
    report = json.loads(result.stdout)
    assert report["level_params"]["view_stacking"] is False
    assert report["settings"] == {"preset": "default", "overrides": ["levels.view_stacking=false"]}
    metrics = report["rows"]["full"]["metrics"]
    assert len(metrics["levels"]) == max(report["gt_depth"], metrics["tree_depth"])
    assert metrics["levels"][0]["miou3d"] > 0.5
    assert metrics["levels"][0]["miou3d"] <= metrics["levels"][0]["miou3d_clustered"] + 1e-9
    assert (tmp_path / "run" / "full" / "segment_tree.npz").exists()
    assert (tmp_path / "run" / "full" / "segments.png").exists()


def test_cli_rejects_a_bad_scene(tmp_path):
    from lego.synthetic import synthesize
    from lego_cli.lego import app

    result = CliRunner().invoke(app, ["eval", "segments", str(tmp_path / "missing")])
    assert result.exit_code == 2 and "Error:" in result.output
    synthesize(tmp_path / "scene", "tiny", 0, quiet=True)
    for option, value, message in [("--levels", "oracle", "levels must be one of lego, truth"),
                                   ("--set", "features.min_inherit_pixels=-1", "min_inherit_pixels must be >= 0"),
                                   ("--set", "tree.small_part_min=-1", "small_part_min must be >= 0"),
                                   ("--set", "tree.deeper_share=2", "deeper_share must be in [0, 1]"),
                                   ("--set", "tree.carried_mixing=-1", "carried_mixing must be >= 0"),
                                   ("--set", "nope=1", "expected STAGE.FIELD=VALUE"),
                                   ("--set", "query.beam=2", "valid stages: levels, features, tree"),
                                   ("--set", "tree.nope=1", "valid fields: min_cluster_fraction"),
                                   ("--set", "tree.small_part_min=a", "takes an integer")]:
        result = CliRunner().invoke(app, ["eval", "segments", str(tmp_path / "scene"), option, value,
                                          "--out", str(tmp_path / "run")])
        assert result.exit_code == 2 and message in result.output, option
    assert not (tmp_path / "run").exists()
    (tmp_path / "afile").write_text("mine")
    result = CliRunner().invoke(app, ["eval", "segments", str(tmp_path / "scene"), "--out", str(tmp_path / "afile")])
    assert result.exit_code == 2 and "is a file; give a folder" in result.output
    assert (tmp_path / "afile").read_text() == "mine"
