"""`lego build --encoder none` (the structure without embeddings) and an encoder plugin found through a
real entry point of the group ``lego_graph.encoders`` (a distribution written by the test onto
sys.path), on a tiny synthetic scene; the plugin then embeds the queries of the graph it built."""

from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner

from lego_cli.lego import app as lego_app
from lego_cli.lego_query import app as query_app

ITERATIONS = "300"

PLUGIN = '''
"""A colour encoder: a crop's mean colour inside its mask; "red", "green", "blue" as the axes."""
import numpy as np

AXES = {"red": [1.0, 0.0, 0.0], "green": [0.0, 1.0, 0.0], "blue": [0.0, 0.0, 1.0]}


class ColourEncoder:
    dim = 3

    def __init__(self, arg):
        self.model_id = "colour" if arg is None else f"colour:{arg}"

    def encode_crops(self, crops):
        rows = np.array([c.image[c.mask].mean(0) if c.mask.any() else c.image.reshape(-1, 3).mean(0)
                         for c in crops], np.float32) + 1e-3
        return rows / np.linalg.norm(rows, axis=1, keepdims=True)

    def encode_texts(self, texts):
        rows = np.array([AXES.get(t.strip().lower(), [1.0, 1.0, 1.0]) for t in texts], np.float32)
        return rows / np.linalg.norm(rows, axis=1, keepdims=True)


def factory(arg):
    return ColourEncoder(arg)
'''


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    root = tmp_path_factory.mktemp("encoders")
    r = CliRunner().invoke(lego_app, ["synth", "--preset", "tiny", "--out", str(root / "scene"), "--quiet",
                                      "--sam-profile", "mild", "--encoder-profile", "mild"])  # about the encoders, not the sensors
    assert r.exit_code == 0, r.output
    return root


@pytest.fixture
def colour_plugin(tmp_path, monkeypatch):
    """Install the colour encoder as a distribution with an entry point (importlib.metadata finds it)."""
    (tmp_path / "colourplug.py").write_text(PLUGIN)
    info = tmp_path / "colourplug-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: colourplug\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text("[lego_graph.encoders]\ncolour = colourplug:factory\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    yield
    from lego_graph.encoders import unregister_text_encoder

    unregister_text_encoder("colour")  # forgets the encoders cached for it


def _build(root, encoder: str, *extra: str):
    return CliRunner().invoke(lego_app, ["build", str(root / "scene"), "--db", str(root / "scene.db"), "--run-dir",
                                         str(root / "run"), "--masks", "synthetic", "--encoder", encoder,
                                         "--iterations", ITERATIONS, "--json", *extra])


def test_encoder_none_commits_the_structure_and_queries_say_why_they_cannot_run(scene):
    r = _build(scene, "none")
    assert r.exit_code == 0, r.output
    out = json.loads(r.stdout)
    assert [s["stage"] for s in out["stages"]] == ["contributions", "masks", "levels", "features", "tree", "graph"]
    assert out["version"]["models"] == {} and out["graph"]["n_nodes"] > 4 and out["graph"]["n_edges"]["hier"] > 0
    q = CliRunner().invoke(query_app, ["query", str(scene / "scene.db"), "mug"])
    assert q.exit_code == 2 and "built with --encoder none" in q.output and "Traceback" not in q.output, q.output
    (scene / "vocabulary.txt").write_text("mug\nbox\n")
    r = _build(scene, "none", "--vocabulary", str(scene / "vocabulary.txt"))
    assert r.exit_code == 2 and "it needs an encoder" in r.output, r.output


def test_a_plugin_encoder_builds_and_answers_queries(scene, colour_plugin):
    r = _build(scene, "colour:v1")
    assert r.exit_code == 0, r.output
    out = json.loads(r.stdout)
    skipped = {s["stage"]: s["skipped"] for s in out["stages"]}
    assert skipped == {"contributions": True, "masks": True, "levels": True, "features": True, "tree": True,
                       "grounding": False, "graph": False}  # only the language stages rerun
    assert out["version"]["models"] == {"colour:v1": 3}
    q = CliRunner().invoke(query_app, ["query", str(scene / "scene.db"), "red", "--json"])
    assert q.exit_code in (0, 1), q.output  # 1: the calibrated no-match (a greyish scene is not "red")
    answer = json.loads(q.stdout)
    assert answer["model"] == "colour:v1" and answer["results"]

    from lego_graph import store

    with store.open(scene / "scene.db") as st:
        graph = st.checkout("scene@latest")
    best = graph.node(answer["results"][0]["node"])
    level = [n for n in graph.at_level(best.level) if "colour:v1" in n.embeddings]
    assert best.embeddings["colour:v1"][0] == pytest.approx(max(n.embeddings["colour:v1"][0] for n in level))


def test_unknown_and_text_only_encoders_are_refused_before_any_work(scene, tmp_path):
    for spec, message in [("nosuch:x", "unknown encoder 'nosuch:x'"),
                          ("synthetic-minilm", "image-and-text encoder")]:
        r = CliRunner().invoke(lego_app, ["build", str(scene / "scene"), "--run-dir", str(tmp_path / "run"),
                                          "--masks", "synthetic", "--encoder", spec])
        assert r.exit_code == 2 and message in r.output, r.output
        assert not (tmp_path / "run").exists()

