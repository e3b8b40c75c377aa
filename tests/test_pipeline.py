"""End to end on a tiny synthetic scene: lego synth -> lego build (commit) -> lego-query, a rerun that
reuses every stage and the version, and lego eval scene. Everything runs for real (rasterizer,
levels, features, HDBSCAN, MiniLM, SQLite, FAISS); only the scene and the iteration count are small."""

from __future__ import annotations

import json
import warnings

import pytest
from typer.testing import CliRunner

from fixtures.tiny_clip import tiny_clip_dir  # noqa: F401 (fixture)
from lego_cli.lego import app as lego_app
from lego_cli.lego_query import app as query_app

ITERATIONS = "300"


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    root = tmp_path_factory.mktemp("pipeline")
    scene, db, run = root / "scene", root / "scene.db", root / "run"
    r = CliRunner().invoke(lego_app, ["synth", "--preset", "tiny", "--out", str(scene), "--quiet", "--sam-profile", "mild",
                                      "--encoder-profile", "mild"])
    assert r.exit_code == 0, r.output
    r = CliRunner().invoke(lego_app, ["build", str(scene), "--db", str(db), "--run-dir", str(run), "--masks",
                                      "synthetic", "--encoder", "synthetic", "--iterations", ITERATIONS, "--json"])
    assert r.exit_code == 0, r.output
    return scene, db, run, json.loads(r.stdout)


def test_build_commits_a_version_with_every_stage(built):
    _, _, run, out = built
    assert out["version"]["id"] == 1 and not out["reused_version"]
    assert [s["stage"] for s in out["stages"]] == [
        "contributions", "masks", "levels", "features", "tree", "grounding", "graph"]
    assert not any(s["skipped"] for s in out["stages"])
    assert out["graph"]["n_nodes"] > 4 and out["graph"]["n_edges"]["hier"] > 0
    assert out["version"]["models"] == {"synthetic-minilm": 384}
    assert out["graph"]["coverage"]["gaussians"] == 1.0 and out["graph"]["coverage"]["opacity"] == 1.0
    for stage in ("levels", "features", "tree"):
        manifest = json.loads((run / stage / "manifest.json").read_text())
        assert manifest["stage"] == stage and manifest["outputs"]


def test_a_rerun_skips_every_stage_and_reuses_the_version(built):
    scene, db, run, _ = built
    r = CliRunner().invoke(lego_app, ["build", str(scene), "--db", str(db), "--run-dir", str(run), "--masks",
                                      "synthetic", "--encoder", "synthetic", "--iterations", ITERATIONS, "--json"])
    assert r.exit_code == 0, r.output
    out = json.loads(r.stdout)
    assert all(s["skipped"] for s in out["stages"]) and out["reused_version"] and out["version"]["id"] == 1
    r = CliRunner().invoke(lego_app, ["build", str(scene), "--db", str(db), "--run-dir", str(run), "--masks",
                                      "synthetic", "--encoder", "synthetic", "--iterations", ITERATIONS, "-q"])
    assert r.exit_code == 0 and "stages: contributions reused, masks reused" in r.stderr, r.output


def _rebuild_a_copy(built, tmp_path, *args) -> dict:
    """`lego build --json` of the built scene into a copy of its run directory (``tmp_path/run``), with `args`."""
    import shutil

    scene, _, run, _ = built
    shutil.copytree(run, tmp_path / "run")
    r = CliRunner().invoke(lego_app, ["build", str(scene), "--db", str(tmp_path / "x.db"), "--run-dir",
                                      str(tmp_path / "run"), "--masks", "synthetic", "--encoder", "synthetic",
                                      "--iterations", ITERATIONS, *args, "--json"])
    assert r.exit_code == 0, r.output
    return json.loads(r.stdout)


def test_another_train_seed_retrains_only_the_features_and_the_tree(built, tmp_path):
    import numpy as np

    run = built[2]
    skipped = {s["stage"]: s["skipped"] for s in _rebuild_a_copy(built, tmp_path, "--train-seed", "1")["stages"]}
    assert skipped == {"contributions": True, "masks": True, "levels": True, "features": False, "tree": False,
                       "grounding": False, "graph": False}
    before, after = (np.load(d / "features" / "features.npy") for d in (run, tmp_path / "run"))
    assert before.shape == after.shape and not np.allclose(before, after)


def test_a_set_override_reruns_only_its_stage_and_is_recorded(built, tmp_path):
    from lego_graph import store

    out = _rebuild_a_copy(built, tmp_path, "--set", "graph.sphere_margin=0")
    assert [s["stage"] for s in out["stages"] if not s["skipped"]] == ["graph"]
    manifest = json.loads((tmp_path / "run" / "graph" / "manifest.json").read_text())
    assert manifest["params"]["sphere_margin"] == 0.0
    settings = json.loads((tmp_path / "run" / "settings.json").read_text())
    assert settings["preset"] == "default" and settings["overrides"] == ["graph.sphere_margin=0"]
    assert settings["graph"]["sphere_margin"] == 0.0 and settings["features"]["iterations"] == int(ITERATIONS)
    with store.open(tmp_path / "x.db") as st:
        params = st.resolve("scene@latest").params
    assert params["build"]["overrides"] == ["graph.sphere_margin=0"] and params["build"]["preset"] == "default"


def test_a_negative_train_seed_is_refused_before_anything_is_written(built, tmp_path):
    r = CliRunner().invoke(lego_app, ["build", str(built[0]), "--db", str(tmp_path / "x.db"), "--run-dir",
                                      str(tmp_path / "run"), "--train-seed", "-1"])
    assert r.exit_code == 2 and "seed must be" in r.output, r.output
    assert not any(tmp_path.iterdir())


def test_lego_query_answers_flat_and_compound_queries(built):
    _, db, _, _ = built
    flat = CliRunner().invoke(query_app, ["query", str(db), "mug", "--json"])
    assert flat.exit_code == 0, flat.output
    flat = json.loads(flat.stdout)
    assert flat["mode"] == "flat" and flat["results"]
    chain = CliRunner().invoke(query_app, [str(db), "the handle of the mug on the table", "--json"])
    chain_exit = chain.exit_code
    chain = json.loads(chain.stdout)
    assert chain["mode"] == "chain" and chain["chain"]["objects"] == ["table", "mug", "handle"]
    assert chain_exit == (1 if chain["no_match"] else 0), chain  # no match: exit 1 and says why
    if chain["no_match"]:
        assert chain["no_match_reason"]
    else:  # a path exists: it follows the parsed relations
        path = chain["results"][0]["path"]
        assert [s["object"] for s in path] == ["table", "mug", "handle"]


def test_eval_scene_scores_every_stage(built):
    scene, db, run, _ = built
    r = CliRunner().invoke(lego_app, ["eval", str(scene), "--db", str(db), "--ref", "scene@latest", "--run-dir",
                                      str(run), "--json"])
    assert r.exit_code == 0, r.output
    report = json.loads(r.stdout)
    assert report["graph"] == {"db": str(db), "scene": "scene", "version": 1}  # which graph was scored
    assert report["settings"] == {"build": {"preset": "default", "overrides": []}, "query": {
        "beam": 8, "descend": 1, "flat_levels": 3, "ratio": 0.9, "rel": False}, "preset": "default", "overrides": []}
    assert 0 <= report["levels"]["lego"]["view_consistency"] <= 1
    assert report["segments"]["levels"][0]["level"] == 1
    assert set(report["levels"]) == {"lego", "granularity", "scale"}  # the level stage beside both baselines
    seg = report["segments"]
    assert len(seg["levels"]) == max(seg["tree_depth"], seg["gt_depth"])
    assert all(0 <= s["precision"] <= 1 and s["miou3d"] <= s["miou3d_clustered"] + 1e-9 for s in seg["levels"])
    assert report["coverage"]["gaussians"] == 1.0 and report["segments"]["clustered"] < 1.0
    summary = report["queries"]["summary"]
    assert summary["queries"] > 0 and 0 <= summary["cor"]["mIoU"] <= 1
    assert summary["negatives"] > 0 and 0 <= summary["cor"]["false_positives"] <= summary["negatives"]
    plain = [q for q in report["queries"]["queries"]  # "the P of the O", "the A on the B", "the A next to the B"
             if (q["form"], q["phrasing"]) in {("part-of", 0), ("sub-part", 0), ("on", 0), ("near", 0)}]
    assert plain and all(q["parsed_as_meant"] for q in plain)
    table = CliRunner().invoke(lego_app, ["eval", str(scene), "--db", str(db), "--run-dir", str(run), "--queries", "12"],
                               env={"COLUMNS": "300"})  # one line per header
    assert table.exit_code == 0, table.output
    for column in ("granularity", "scale", "over the better baseline", "precision", "recall", "clustered",
                   "no-match precision", "FP"):
        assert column in table.stdout, column


def test_export_ply_labels_every_splat_of_the_built_field(built, tmp_path):
    import numpy as np

    from lego.scene.ply import read_ply

    scene, db, _, _ = built
    r = CliRunner().invoke(lego_app, ["export-ply", str(db), "scene@latest", "--out", str(tmp_path / "l.ply"), "--json"])
    assert r.exit_code == 0, r.output
    field, labelled = read_ply(scene / "gaussians.ply"), read_ply(tmp_path / "l.ply")
    assert len(labelled) == len(field) and json.loads(r.stdout)["coverage"]["gaussians"] == 1.0
    assert (labelled.extras["lego_segment_1"] >= 1).all()  # every splat is in a level-1 segment
    np.testing.assert_array_equal(labelled.means.numpy(), field.means.numpy())


def test_build_refuses_a_scene_without_gaussians(tmp_path):
    (tmp_path / "images").mkdir()
    (tmp_path / "transforms.json").write_text(json.dumps({
        "fl_x": 10, "fl_y": 10, "cx": 4, "cy": 4, "w": 8, "h": 8,
        "frames": [{"file_path": "images/a.png", "transform_matrix": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 2], [0, 0, 0, 1]]}],
    }))
    from PIL import Image

    Image.new("RGB", (8, 8)).save(tmp_path / "images" / "a.png")
    r = CliRunner().invoke(lego_app, ["build", str(tmp_path), "--db", str(tmp_path / "x.db")])
    assert r.exit_code == 2 and "no Gaussian field" in r.output and "lego fit" in r.output
    assert not (tmp_path / "x.db").exists() and not (tmp_path / "lego-run").exists()


@pytest.mark.parametrize("change", [("grounding", "tau", 0), ("grounding", "min_crop_iou", 1.5),
                                    ("graph", "sphere_margin", -0.2)])
def test_build_refuses_bad_options_before_writing_anything(tmp_path, change):
    from lego.errors import ConfigError
    from lego.config import BuildOptions, GraphConfig, GroundingConfig
    from lego.pipeline import build_scene

    stage, name, value = change
    kind = {"grounding": GroundingConfig, "graph": GraphConfig}[stage]
    with pytest.raises(ConfigError, match=name):
        build_scene(tmp_path / "missing-scene", db=tmp_path / "x.db", options=BuildOptions(**{stage: kind(**{name: value})}))
    assert not any(tmp_path.iterdir())


@pytest.mark.parametrize("args, message", [
    (["--encoder", "bogus"], "unknown encoder 'bogus'"),
    (["--masks", "bogus"], "unknown mask source 'bogus'"),
    (["--db", "{tmp}"], "is a directory, not a database file"),
    (["--db", "{tmp}/absent/x.db"], "folder {tmp}/absent does not exist"),
])
def test_build_checks_its_options_and_database_before_the_first_stage(built, tmp_path, args, message):
    scene = built[0]
    args = [a.format(tmp=tmp_path) for a in args]
    if "--db" not in args:
        args += ["--db", str(tmp_path / "x.db")]
    r = CliRunner().invoke(lego_app, ["build", str(scene), "--run-dir", str(tmp_path / "run"), *args])
    assert r.exit_code == 2 and message.format(tmp=tmp_path) in r.output, r.output
    assert not any(tmp_path.iterdir())  # no run directory, no database


def test_a_clip_model_lego_query_cannot_find_by_name_is_warned_about(tiny_clip_dir, monkeypatch, tmp_path):
    from lego.pipeline import _warn_if_unqueryable

    monkeypatch.setenv("LEGO_MODELS", str(tmp_path))  # the model folder is elsewhere
    monkeypatch.setenv("HOME", str(tmp_path))
    with pytest.warns(UserWarning, match="'clip-onnx:tiny-clip', which lego-query will not find.*LEGO_MODELS"):
        _warn_if_unqueryable("clip-onnx:tiny-clip")
    monkeypatch.setenv("LEGO_MODELS", str(tiny_clip_dir.parent))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        _warn_if_unqueryable("clip-onnx:tiny-clip")
        _warn_if_unqueryable("synthetic-minilm")


def test_a_field_that_misses_the_cameras_is_named_as_the_cause(built, tmp_path):
    import dataclasses

    from lego.scene.ply import read_ply, write_ply

    scene = built[0]
    field = read_ply(scene / "gaussians.ply")
    write_ply(tmp_path / "far.ply", dataclasses.replace(field, means=field.means + 100.0))  # another scene's place
    r = CliRunner().invoke(lego_app, ["build", str(scene), "--gaussians", str(tmp_path / "far.ply"), "--masks",
                                      "synthetic", "--run-dir", str(tmp_path / "run"), "--iterations", ITERATIONS])
    assert r.exit_code == 2 and "the Gaussian field covers only 0.0 % of the views' pixels" in r.output, r.output
    assert f"lego render {scene} --gaussians {tmp_path / 'far.ply'} --compare" in r.output
