"""Many scenes in one database (`lego_graph.scenes`, `lego-query scenes`, `lego-query query --all-scenes`):
a real store holding the hand-built kitchen and a garage, embedded with the word-table encoder."""

from __future__ import annotations

import json

import numpy as np
import pytest
from query_world import MODEL, WordEncoder, garage, kitchen, words  # noqa: F401 (words: an autouse fixture)
from typer.testing import CliRunner

from lego_cli.lego_query import app
from lego_graph import store
from lego_graph.errors import QueryError, RefNotFound
from lego_graph.scenes import query_scenes, scene_summaries


@pytest.fixture
def db(tmp_path):
    path = tmp_path / "scenes.db"
    with store.open(path, create=True) as st:
        st.commit("kitchen", kitchen(), "first kitchen", {})
        st.commit("garage", garage(), "garage", {})
        st.commit("kitchen", kitchen(), "second kitchen", {})
    return path


def test_scene_summaries_give_each_scene_its_latest_version_and_size(db):
    with store.open(db, readonly=True) as st:
        rows = scene_summaries(st)
    assert [(r["scene"], r["versions"], r["latest"]) for r in rows] == [("garage", 1, 2), ("kitchen", 2, 3)]
    garage_row = rows[0]
    assert garage_row["nodes"] == 4 and garage_row["levels"] == {"1": 2, "2": 2}
    assert garage_row["edges"] == {"hier": 2, "adj": 2, "rel": 0} and garage_row["models"] == {MODEL: 32}


@pytest.mark.parametrize("text, first, node", [
    ("bicycle", "garage", 1),
    ("pitcher", "kitchen", 2),
    ("the saddle of the bicycle", "garage", 4),
    ("the handle of the pitcher beside the rolling pin", "kitchen", 11),
])
def test_a_query_unique_to_one_scene_ranks_that_scene_first(db, text, first, node):
    with store.open(db, readonly=True) as st:
        ranked = query_scenes(st, text)
    assert [a.scene for a in ranked.answers][0] == first and len(ranked.answers) == 2
    assert ranked.answers[0].result.best.node_id == node
    assert ranked.answers[0].version == (2 if first == "garage" else 3)  # each scene's latest version
    scores = [a.score for a in ranked.answers if a.score is not None]
    assert scores == sorted(scores, reverse=True)


def test_options_reach_every_scene_and_unknown_scenes_are_refused(db):
    with store.open(db, readonly=True) as st:
        ranked = query_scenes(st, "handle", top=2, scenes=["kitchen"])
        assert [a.scene for a in ranked.answers] == ["kitchen"] and len(ranked.answers[0].result.results) == 2
        with pytest.raises(RefNotFound, match="no scene 'attic'"):
            query_scenes(st, "handle", scenes=["attic"])


def test_scenes_of_another_model_need_a_choice_and_are_then_skipped(db):
    with store.open(db) as st:
        st.commit("shed", garage("words:16", 16), "shed", {})
    with store.open(db, readonly=True) as st:
        with pytest.raises(QueryError, match="several models"):
            query_scenes(st, "bicycle")
        ranked = query_scenes(st, "bicycle", model_id=MODEL)
    assert [a.scene for a in ranked.answers] == ["garage", "kitchen"]
    assert ranked.skipped == {"shed": f"version 4 holds no {MODEL} embeddings"}


def run(*args):
    result = CliRunner().invoke(app, [str(a) for a in args])
    return result.exit_code, result.stdout, result.stderr


def test_lego_query_scenes_lists_the_scenes_with_their_sizes(db):
    code, out, err = run("scenes", db, "--json")
    assert code == 0, err
    assert [(r["scene"], r["nodes"], r["versions"]) for r in json.loads(out)] == [("garage", 4, 1), ("kitchen", 8, 2)]
    code, out, err = run("scenes", db)
    assert code == 0 and "garage" in out and "kitchen" in out and "hier 2" in out, err


def test_lego_query_all_scenes_names_the_scene_of_each_answer(db):
    code, out, err = run("query", db, "the saddle of the bicycle", "--all-scenes", "--json")
    assert code == 0, err
    data = json.loads(out)
    assert [a["scene"] for a in data["answers"]] == ["garage", "kitchen"] and data["model"] == MODEL
    assert data["answers"][0]["results"][0]["node"] == 4 and data["answers"][0]["mode"] == "chain"
    code, out, err = run("query", db, "bicycle", "--all-scenes")
    assert code == 0 and out.index("garage") < out.index("kitchen"), err
    code, out, err = run("query", db, "bicycle", "--all-scenes", "--jsonl")
    rows = [json.loads(line) for line in out.splitlines()]
    assert code == 0 and rows[0]["scene_rank"] == 1 and rows[0]["scene"] == "garage" and rows[0]["node"] == 1, err
    assert {r["scene"] for r in rows} == {"garage", "kitchen"} and all(r["rank"] >= 1 for r in rows)
    code, out, err = run("query", db, "bicycle", "--all-scenes", "--version", "1")
    assert code == 2 and "leave out --version" in err and not out, err


def test_the_flat_scores_are_the_per_scene_cosines(db):
    with store.open(db, readonly=True) as st:
        ranked = query_scenes(st, "wheel", mode="flat")
        q = WordEncoder().encode(["wheel"])[0]
        for answer in ranked.answers:
            graph = st.checkout(answer.version)
            best = max(float(graph.node(int(i)).embeddings[MODEL] @ q) for i in graph.ids)
            assert answer.score == pytest.approx(best, abs=1e-5)
    assert np.isclose(ranked.answers[0].score, 1.0, atol=1e-5) and ranked.answers[0].scene == "garage"
