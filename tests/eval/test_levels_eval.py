"""Level metrics (lego.eval.levels) and `lego eval levels` on the hand-built planar world, where the
right answer is known: A1 and A11 are each seen by a far and a near view, and SAM tags them
differently in the two."""

from __future__ import annotations

import json

import numpy as np
import pytest
from planar_world import near_far_scene, planar_truth, write_planar_scene
from sklearn.metrics import adjusted_mutual_info_score
from typer.testing import CliRunner

from lego.eval.levels import evaluate_levels, granularity_levels, match_masks, score_levels, truth_levels
from lego.errors import ConfigError, SceneError
from lego_cli.lego import app


@pytest.fixture(scope="module")
def world():
    cams, names, masks, contribs, means = near_far_scene()
    return cams, names, masks, contribs, means, planar_truth(cams)


def test_masks_match_their_squares(world):
    cams, names, masks, contribs, means, truth = world
    ids = {n.label: n.id for n in truth.nodes}
    matches = match_masks(masks, truth)
    for v in range(2):
        assert matches[v].tolist() == [ids[n] for n in names[v]]
    spurious = masks[0].masks.copy()
    spurious[0] = False
    spurious[0, :3, :3] = True  # background only
    from lego.masks.maskset import MaskSet

    bad = match_masks([MaskSet(spurious, masks[0].granularity, masks[0].scores)], truth)
    assert bad[0][0] == -1


def test_scores_by_hand(world):
    cams, names, masks, contribs, means, truth = world
    matches = match_masks(masks, truth)
    depth = [1, 2, 3, 2, 1, 2, 2, 3]  # A A1 A11 A2 B B1 | A1 A11
    perfect = score_levels([np.array(depth[:6]), np.array(depth[6:])], matches, truth, "perfect")
    assert (perfect.view_consistency, perfect.level_agreement, perfect.depth_accuracy) == (1.0, 1.0, 1.0)
    assert perfect.n_nodes == 2 and perfect.n_masks == 8 and perfect.n_levels == 3
    gran = score_levels(granularity_levels(masks), matches, truth, "granularity")
    # A1 gets 2 far, 1 near; A11 gets 3 far, 2 near: half of each node's masks share its modal level
    assert gran.view_consistency == 0.5 and gran.view_consistency_pooled == 0.5
    assert gran.depth_accuracy == 6 / 8
    assert gran.level_agreement == pytest.approx(adjusted_mutual_info_score(depth, [1, 2, 3, 2, 1, 2, 1, 2]))
    dropped = score_levels([np.array([1, 2, 3, 2, 1, 2]), np.array([0, 3])], matches, truth)
    assert dropped.n_dropped == 1 and dropped.n_masks == 7 and dropped.n_nodes == 1  # A1 now seen once


def test_truth_levels_are_the_matched_depths(world, tmp_path):
    cams, names, masks, contribs, means, truth = world
    matches = match_masks(masks, truth)
    matches[1][1] = -1  # the near view's A11 matches nothing: it keeps the level it was given
    given = [np.full(6, 7), np.full(2, 7)]
    assert [lv.tolist() for lv in truth_levels(given, matches, truth)] == [[1, 2, 3, 2, 1, 2], [2, 7]]
    with pytest.raises(SceneError, match="1 level arrays for 2 views"):
        truth_levels(given[:1], matches, truth)

    from lego.eval.segments import load_segment_inputs

    write_planar_scene(tmp_path / "scene")
    inputs = load_segment_inputs(tmp_path / "scene", levels="truth")
    assert [lv.tolist() for lv in inputs.levels] == [[1, 2, 3, 2, 1, 2], [2, 3]] and inputs.n_levels == 3
    with pytest.raises(ConfigError, match="levels must be one of lego, truth"):
        load_segment_inputs(tmp_path / "scene", levels="oracle")


def test_lego_beats_the_granularity_baseline(world):
    cams, names, masks, contribs, means, truth = world
    report = evaluate_levels(masks, contribs, cams, means, truth)
    assert report.metrics["lego"].view_consistency == 1.0
    assert report.metrics["lego"].depth_accuracy == 1.0
    assert report.metrics["granularity"].view_consistency == 0.5
    assert report.n_masks == report.n_matched == 8 and report.n_levels == 3
    assert report.masks_per_second > 0 and len(report.thresholds) >= 1
    assert set(report.to_json()["metrics"]) == {"lego", "granularity", "scale"}


def test_cli(tmp_path):
    scene = tmp_path / "scene"
    write_planar_scene(scene)
    runner = CliRunner()
    res = runner.invoke(app, ["eval", "levels", str(scene), "--json", "--histogram", str(tmp_path / "h.png")])
    assert res.exit_code == 0, res.output
    out = json.loads(res.stdout)
    assert out["metrics"]["lego"]["view_consistency"] == 1.0
    assert out["params"]["lift"] == "depth" and (tmp_path / "h.png").stat().st_size > 0
    assert out["settings"] == {"preset": "default", "overrides": []}
    res = runner.invoke(app, ["eval", "levels", str(scene), "--set", "levels.lift=gaussian", "--set",
                              "levels.log_assignment=no", "--json"])
    assert res.exit_code == 0, res.output
    out = json.loads(res.stdout)
    assert out["params"]["lift"] == "gaussian" and out["params"]["log_assignment"] is False
    res = runner.invoke(app, ["eval", "levels", str(scene), "--paper", "--set", "levels.view_stacking=true", "--json"])
    assert res.exit_code == 0, res.output
    out = json.loads(res.stdout)
    assert out["params"]["consensus_level"] is False and out["params"]["view_stacking"] is True
    assert out["settings"] == {"preset": "paper", "overrides": ["levels.view_stacking=true"]}
    res = runner.invoke(app, ["eval", "levels", str(scene)])
    assert res.exit_code == 0 and "granularity" in res.output and "masks/s" in res.output
    for bad in (["--set", "levels.lift=mesh"], ["--set", "nope=1"], ["--set", "levels.erosion_radius=two"],
                ["--set", "tree.seed=1"], ["--min-iou", "0"]):
        res = runner.invoke(app, ["eval", "levels", str(scene), *bad])
        assert res.exit_code == 2 and "Error:" in res.output, bad
    res = runner.invoke(app, ["eval", "levels", str(tmp_path / "missing")])
    assert res.exit_code == 2 and "Error:" in res.output
    assert runner.invoke(app, ["eval", "levels", "--help"]).exit_code == 0


def test_cli_refuses_a_histogram_path_that_is_no_png_file(tmp_path):
    scene = tmp_path / "scene"
    write_planar_scene(scene)
    (tmp_path / "r").mkdir()
    runner = CliRunner()
    for bad, message in (("r", "path ending in .png"), ("h.jpg", "path ending in .png"), ("h", "path ending in .png")):
        res = runner.invoke(app, ["eval", "levels", str(scene), "--json", "--histogram", str(tmp_path / bad)])
        assert res.exit_code == 2 and message in res.output and res.stdout == "", (bad, res.output)
    (tmp_path / "d.png").mkdir()
    res = runner.invoke(app, ["eval", "levels", str(scene), "--histogram", str(tmp_path / "d.png")])
    assert res.exit_code == 2 and "is a folder" in res.output
    assert sorted(p.name for p in tmp_path.iterdir()) == ["d.png", "r", "scene"]  # nothing written
    res = runner.invoke(app, ["eval", "levels", str(scene), "--json", "--histogram", str(tmp_path / "new" / "h.png")])
    assert res.exit_code == 0, res.output
    assert json.loads(res.stdout)["histogram"] == str(tmp_path / "new" / "h.png") and (tmp_path / "new" / "h.png").is_file()


def test_cli_refuses_contributions_that_are_not_a_contributions_folder(tmp_path):
    scene = tmp_path / "scene"
    write_planar_scene(scene)
    (tmp_path / "empty").mkdir()
    (tmp_path / "half").mkdir()
    (scene / "contributions" / "far.npz").rename(tmp_path / "half" / "far.npz")  # the scene's own: renders now
    runner = CliRunner()
    for bad, message in (("empty", "lacks 2 of the 2 views' contributions"), ("half", "lacks 1 of the 2"),
                         ("half/far.npz", "is a file, not a folder"), ("missing", "does not exist")):
        res = runner.invoke(app, ["eval", "levels", str(scene), "--json", "--contributions", str(tmp_path / bad)])
        assert res.exit_code == 2 and f"contributions folder {tmp_path / bad} {message}" in res.output, res.output
        assert res.stdout == ""
