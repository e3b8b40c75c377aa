"""`lego batch` end to end on a local Ray cluster of 2 CPUs: four tiny synthetic scenes and one whose
masks folder holds a damaged file, then a rerun, then a changed masks folder; and every refusal of a
bad manifest, before any work. Everything runs for real (Ray, the pipeline, SQLite, FAISS, MiniLM);
only the scenes and the iteration count are small, and the simulated sensors are the mild ones (these
tests are about the batch, not the sensors).

The tiny preset always holds a table, a flowerpot, a pitcher and a mug, so one scene's ground truth
calls its mug a bicycle: the synthetic image encoder then embeds that object as a bicycle, and a query
for a bicycle has exactly one right scene.
"""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from typer.testing import CliRunner

from lego_cli.lego import app as lego_app
from lego_cli.lego_query import app as query_app

SEEDS = (0, 1, 2, 3)


def lego(*args):
    r = CliRunner().invoke(lego_app, [str(a) for a in args])
    return r.exit_code, r.stdout, r.stderr


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    from lego.synthetic.io import synthesize

    root = tmp_path_factory.mktemp("batch")
    for seed in SEEDS:
        synthesize(root / "scans" / f"tiny-{seed}", "tiny", seed, sam_profile="mild", encoder_profile="mild",
                   quiet=True)
    gt = root / "scans" / "tiny-3" / "gt.json"
    truth = json.loads(gt.read_text())
    for node in truth["nodes"]:
        if node["label"] == "mug":
            node["label"] = "bicycle"
    gt.write_text(json.dumps(truth))
    shutil.copytree(root / "scans" / "tiny-0", root / "broken")
    (root / "broken" / "masks" / "view_0003.npz").write_text("not a mask file")
    manifest = root / "scenes.txt"
    manifest.write_text("# the four tiny scans, a scene with a damaged mask file, one shrunk to no pixel\n"
                        "scans/tiny-*\n"
                        "broken   scene=damaged\n"
                        "scans/tiny-1 scene=shrunk downscale=1000 run-dir=shrunk-run\n")
    db = root / "scenes.db"
    first = lego("batch", manifest, "--db", db, "--workers", "2", "--set", "features.iterations=300", "--json")
    return root, manifest, db, first


def outcomes(out: str) -> dict[str, dict]:
    return {s["scene"]: s for s in json.loads(out)["scenes"]}


def test_every_scene_is_committed_and_the_failed_one_is_reported(world):
    root, _, db, (code, out, err) = world
    assert code == 1, err  # two scenes failed
    got = outcomes(out)
    assert json.loads(out)["committed"] == 4 and json.loads(out)["failed"] == 2
    for seed in SEEDS:
        s = got[f"tiny-{seed}"]
        assert s["status"] == "committed" and s["parent"] is None and s["nodes"] > 2
        assert s["stages_run"] == ["contributions", "masks", "levels", "features", "tree", "grounding", "graph"]
        assert (root / "scans" / f"tiny-{seed}" / "lego-run" / "graph" / "manifest.json").is_file()
    for name in ("damaged", "shrunk"):  # refused by the input checks on the driver, never built
        assert got[name]["status"] == "failed" and "checked before any work" in got[name]["error"]
    assert "view_0003.npz" in got["damaged"]["error"] and not (root / "broken" / "lego-run").exists()
    assert "downscale" in got["shrunk"]["error"] and not (root / "shrunk-run").exists()
    assert "[6/6," in err and "damaged: failed" in err  # progress per scene and overall, on stderr
    from lego_graph import store

    with store.open(db, readonly=True) as st:
        assert st.scenes() == [f"tiny-{seed}" for seed in SEEDS]
        assert sorted(got[f"tiny-{seed}"]["version"] for seed in SEEDS) == [v.id for v in st.versions()]


def test_a_query_unique_to_one_scene_ranks_that_scene_first(world):
    _, _, db, _ = world
    r = CliRunner().invoke(query_app, ["query", str(db), "bicycle", "--all-scenes", "--json"])
    assert r.exit_code == 0, r.output
    answers = json.loads(r.stdout)["answers"]
    assert [a["scene"] for a in answers][0] == "tiny-3" and len(answers) == 4
    assert answers[0]["results"][0]["score"] > answers[1]["results"][0]["score"] + 0.2
    r = CliRunner().invoke(query_app, ["scenes", str(db), "--json"])
    assert r.exit_code == 0 and [s["scene"] for s in json.loads(r.stdout)] == [f"tiny-{s}" for s in SEEDS]


def test_a_rerun_does_nothing_and_changed_masks_rerun_only_what_reads_them(world):
    import ray

    root, manifest, db, (_, first, _) = world
    before = outcomes(first)
    ray.init(num_cpus=2, num_gpus=0, include_dashboard=False, log_to_driver=False, configure_logging=False)
    try:  # both runs on this one cluster (lego batch uses the cluster of a process that joined one)
        rerun_then_change(root, manifest, db, before)
    finally:
        ray.shutdown()


def rerun_then_change(root, manifest, db, before):
    from lego.masks.maskset import MaskSet
    from lego_graph import store

    code, out, err = lego("batch", manifest, "--db", db, "--workers", "2")
    assert code == 2 and "already runs Ray" in err and not out, err  # --workers would size no cluster
    code, out, err = lego("batch", manifest, "--db", db, "--gpus-per-scene", "1")
    assert code == 2 and "asks for 1 GPUs but the Ray cluster has 0" in err and not out, err
    code, out, err = lego("batch", manifest, "--db", db, "--cpus-per-scene", "3")
    assert code == 2 and "asks for 3 CPUs but the Ray cluster has 2" in err and not out, err
    code, out, err = lego("batch", manifest, "--db", db, "--set", "features.iterations=300", "--json")
    assert code == 1, err
    again = outcomes(out)
    for seed in SEEDS:
        s = again[f"tiny-{seed}"]
        assert s["status"] == "unchanged" and s["stages_run"] == [] and s["version"] == before[s["scene"]]["version"]
    with store.open(db, readonly=True) as st:
        assert len(st.versions()) == 4

    for view in range(0, 14, 2):  # drop the smallest mask of every other view of one scene
        path = root / "scans" / "tiny-0" / "masks" / f"view_{view:04d}.npz"
        masks = MaskSet.load(path)
        masks.select(np.arange(len(masks)) != int(np.argmin(masks.areas))).save(path)
    code, out, err = lego("batch", manifest, "--db", db, "--set", "features.iterations=300", "--json")
    assert code == 1, err
    changed = outcomes(out)
    s = changed["tiny-0"]
    assert s["status"] == "committed" and s["parent"] == before["tiny-0"]["version"], s["error"]
    assert s["stages_run"] == ["masks", "levels", "features", "tree", "grounding", "graph"]  # not contributions
    with store.open(db, readonly=True) as st:
        diff = st.diff(s["parent"], s["version"]).to_dict()
    assert s["diff"] == {k: diff[k] for k in ("nodes", "edges", "added", "removed", "changed")}
    assert s["diff"]["nodes"]["added"] + s["diff"]["nodes"]["removed"] + s["diff"]["nodes"]["changed"] > 0
    assert all(changed[f"tiny-{seed}"]["status"] == "unchanged" for seed in SEEDS if seed != 0)
    assert f"tiny-0: committed version {s['version']}" in err and f"against version {s['parent']}:" in err


# -- refusals, before any work ---------------------------------------------------------------------
@pytest.fixture
def site(tmp_path):
    """Two folders that parse as scenes (cameras only: a refusal must come before anything reads more)."""
    for name in ("a", "b"):
        (tmp_path / name).mkdir()
        (tmp_path / name / "transforms.json").write_text(json.dumps({
            "fl_x": 10, "fl_y": 10, "cx": 4, "cy": 4, "w": 8, "h": 8,
            "frames": [{"file_path": "images/a.png",
                        "transform_matrix": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 2], [0, 0, 0, 1]]}]}))
    (tmp_path / "notes").mkdir()
    return tmp_path


@pytest.mark.parametrize("manifest, extra, words", [
    (None, (), "cannot read the manifest"),
    ("a\nb 'unclosed\n", (), "line 2: No closing quotation"),
    ("a colour=red\n", (), "line 1: 'colour=red' is not KEY=VALUE"),
    ("a iterations\n", (), "'iterations' is not KEY=VALUE"),
    ("a\nscans/*\n", (), "line 2: no folder matches 'scans/*'"),
    ("a\nc\n", (), "line 2: no scene folder at 'c'"),
    ("[ab] scene=x\n", (), "scene= names one scene but '[ab]' is a glob"),
    ("a\nb scene=a\n", (), "lines 1 and 2 both build scene 'a'"),
    ("a run-dir=run\nb run-dir=run\n", (), "lines 1 and 2 share the run directory"),
    ("a iterations=0\n", (), "line 1: FeatureConfig.iterations must be >= 1"),
    ("a masks=paint\n", (), "unknown mask source 'paint'"),
    ("a encoder=clip\n", (), "unknown encoder 'clip'"),
    ("a gaussians=none.ply\n", (), "none.ply is not a file"),
    ("a scene=latest\n", (), "is not allowed"),
    ("# nothing\n\n", (), "names no scene"),
    ("a levels.nope=1\n", (), "line 1: --set 'levels.nope=1': levels has no field 'nope'"),
    ("a downscale=x\n", (), "build.downscale takes an integer"),
    ("a\n", ("--set", "scene=x"), "expected STAGE.FIELD=VALUE"),
    ("a\n", ("--set", "query.beam=2"), "unknown stage 'query' here"),
    ("a\n", ("--workers", "0"), "workers must be >= 1"),
    ("a\n", ("--workers", "2", "--address", "auto"), "a cluster at an address has its own CPUs"),
    ("a\n", ("--gpus-per-scene", "-1"), "gpus per scene must be >= 0"),
    ("a\n", ("--cpus-per-scene", "0"), "cpus per scene must be > 0"),
    ("a\n", ("--address", "127.0.0.1:1"), "no Ray cluster answers at 127.0.0.1:1"),
])
def test_a_bad_manifest_is_one_error_line_before_any_work(site, manifest, extra, words):
    path = site / "scenes.txt"
    if manifest is not None:
        path.write_text(manifest)
    code, out, err = lego("batch", path, "--db", site / "out.db", *extra)
    lines = err.strip().splitlines()
    assert code == 2 and len(lines) == 1 and lines[0].startswith("Error: ") and words in lines[0], err
    assert out == "" and not (site / "out.db").exists()
    assert not any((site / name / "lego-run").exists() for name in ("a", "b")) and not (site / "run").exists()


def test_a_folder_that_is_not_a_scene_is_named(site):
    (site / "scenes.txt").write_text("a\nnotes\n")
    code, _, err = lego("batch", site / "scenes.txt", "--db", site / "out.db")
    assert code == 2 and "line 2" in err and "is not a recognised scene" in err, err


def test_a_database_that_is_not_one_is_refused_before_any_work(site):
    (site / "scenes.txt").write_text("a\n")
    (site / "out.db").write_text("not a database")
    code, _, err = lego("batch", site / "scenes.txt", "--db", site / "out.db")
    assert code == 2 and err.startswith("Error: ") and not (site / "a" / "lego-run").exists(), err
