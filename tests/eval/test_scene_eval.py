"""`lego eval scene` (lego.eval.scene) and the query generator's limit, on the planar world with a run
directory made by hand (its tree is the ground truth), so nothing is trained: the graph scored must be
one of this scene (the real pipeline test checks that the report names it)."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
from planar_world import near_far_scene, planar_truth, write_planar_scene
from typer.testing import CliRunner

from lego.errors import ConfigError, SceneError
from lego.eval.queries import generate_queries
from lego.eval.scene import evaluate_scene
from lego_cli.lego import app


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    """The planar scene, a run directory whose tree is its ground truth, and a database with that
    run's graph ("scene") and the graph of the same tree on Gaussians moved 5 units ("other"), also
    alone in a second database."""
    from lego.graph import build_graph
    from lego.scene.loaders import load_scene
    from lego.segment import SegmentNode, SegmentTree
    from lego.synthetic import load_ground_truth
    from lego_graph import store
    from lego_graph.export import to_json, write_atomic

    root = tmp_path_factory.mktemp("scene_eval")
    scene, run = root / "scene", root / "run"
    write_planar_scene(scene)
    truth = load_ground_truth(scene)
    for stage in ("masks", "contributions"):
        shutil.copytree(scene / stage, run / stage)
    (run / "levels").mkdir()
    np.savez(run / "levels" / "levels.npz", v0=np.array([1, 2, 3, 2, 1, 2]), v1=np.array([2, 3]))
    np.savez(run / "levels" / "scales.npz", v0=np.array([0.8, 0.3, 0.1, 0.2, 0.7, 0.3]), v1=np.array([0.3, 0.1]))
    (run / "levels" / "levels.json").write_text('{"n_levels": 3}')
    nodes = [SegmentNode(n.id, n.depth, n.parent, np.flatnonzero(truth.gaussian_ids[:, n.depth] == n.id))
             for n in truth.nodes]
    tree = SegmentTree(nodes, truth.n_gaussians)
    (run / "tree").mkdir()
    tree.save(run / "tree" / "tree.npz")
    for stage in ("masks", "levels", "contributions", "tree"):
        (run / stage / "manifest.json").write_text("{}")
    means = load_scene(scene).gaussians.means
    graph, other = build_graph(tree, means), build_graph(tree, means + 5.0)
    (run / "graph").mkdir()
    write_atomic(run / "graph" / "graph.json", to_json(graph, with_members=True))
    with store.open(root / "both.db", create=True) as st:
        st.commit("scene", graph)
        st.commit("other", other)
    with store.open(root / "other.db", create=True) as st:
        st.commit("other", other)
    return scene, run, root


def test_the_query_limit_must_be_positive():
    truth = planar_truth(near_far_scene()[0])
    every = generate_queries(truth)
    assert len(every) > 2 and generate_queries(truth, limit=2) == every[:2]
    assert generate_queries(truth, limit=len(every) + 5) == every
    for bad in (0, -1, True, 1.5):
        with pytest.raises(ConfigError, match="limit must be an integer >= 1"):
            generate_queries(truth, limit=bad)


def test_cli_refuses_a_query_count_below_one(built):
    scene, run, root = built
    for bad in ("0", "-1"):
        res = CliRunner().invoke(app, ["eval", "scene", str(scene), "--run-dir", str(run), "--queries", bad, "--json"])
        assert res.exit_code == 2 and "--queries" in res.output and res.stdout == "", res.output


def test_a_graph_of_other_gaussians_is_refused(built):
    scene, run, root = built
    n = planar_truth(near_far_scene()[0]).n_gaussians
    for db, ref, what in ((root / "both.db", "other@latest", "version 2 of scene 'other'"),
                          (root / "other.db", None, "version 1 of scene 'other'")):  # the database's only scene
        with pytest.raises(SceneError, match=f"{what} in .* was built from other Gaussians than .*"
                                             f"the ground truth has {n}.*--db / --ref"):
            evaluate_scene(scene, db=db, ref=ref, run_dir=run)
    res = CliRunner().invoke(app, ["eval", "scene", str(scene), "--db", str(root / "other.db"), "--run-dir", str(run),
                                   "--json"])
    assert res.exit_code == 2 and "Error:" in res.output and f"ground truth has {n}" in res.output
    assert res.stdout == "" and "Traceback" not in res.output


def test_a_graph_naming_gaussians_the_scene_lacks_is_refused(built, tmp_path):
    from lego.graph import build_graph
    from lego.segment import SegmentNode, SegmentTree
    from lego_graph import store

    scene, run, _ = built
    n = planar_truth(near_far_scene()[0]).n_gaussians
    tree = SegmentTree([SegmentNode(0, 0, None, np.arange(n + 10)), SegmentNode(1, 1, 0, np.arange(n, n + 10))], n + 10)
    with store.open(tmp_path / "big.db", create=True) as st:
        st.commit("scene", build_graph(tree, np.zeros((n + 10, 3))))
    with pytest.raises(SceneError, match=f"10 Gaussians with ids up to {n + 9}, the ground truth has {n}"):
        evaluate_scene(scene, db=tmp_path / "big.db", run_dir=run)
