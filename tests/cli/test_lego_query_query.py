"""`lego-query query`, the `lego-query DB TEXT` shorthand, and `lego-query parse`, with typer's runner
on a real database (the store) holding the hand-built kitchen graph."""

from __future__ import annotations

import json

import pytest
from query_world import kitchen, unregister_words, words  # noqa: F401 (words: an autouse fixture)
from typer.testing import CliRunner

from lego_cli.lego_query import app

TEXT = "Find the handle of the pitcher beside the rolling pin"


@pytest.fixture
def db(tmp_path):
    from lego_graph import store

    path = tmp_path / "kitchen.db"
    database = store.open(path, create=True)
    database.commit("kitchen", kitchen(), "hand-built kitchen", {})
    return path


def run(*args):
    result = CliRunner().invoke(app, [str(a) for a in args])
    return result.exit_code, result.stdout, result.stderr


def test_a_compound_query_runs_the_chain(db):
    code, out, err = run("query", db, TEXT, "--json")
    assert code == 0, err
    data = json.loads(out)
    assert data["mode"] == "chain" and data["version"] == {"ref": "latest", "id": 1, "scene": "kitchen"}
    assert data["chain"] == {"objects": ["rolling pin", "pitcher", "handle"], "relations": ["adj", "hier"],
                             "types": ["beside", None]}
    best = data["results"][0]
    assert best["node"] == 11 and best["label"] == "handle" and best["level"] == 2
    assert [(s["node"], s["object"]) for s in best["path"]] == [(1, "rolling pin"), (2, "pitcher"), (11, "handle")]
    assert best["score"] == pytest.approx(sum(s["score"] for s in best["path"]) / 3, abs=1e-5)  # the mean
    assert data["no_match"] is False and best["match"] is True


def test_a_calibrated_no_match_exits_with_status_1(db):
    code, out, err = run("query", db, "bicycle", "--json")  # no kitchen node is closer to it than to "stuff"
    data = json.loads(out)
    assert code == 1 and data["no_match"] is True
    assert data["no_match_reason"] == "nothing in this scene matches 'bicycle'" and data["results"]
    code, out, err = run("query", db, "the saddle of the pitcher")
    assert code == 1 and "no match: nothing in this scene matches 'saddle'" in out  # the result, on stdout
    assert "Exit status: 0 done; 1" in run("--help")[1] and "2 bad input" in run("query", "--help")[1]
    code, _, err = run("query", db, "hanlde")
    assert "did you mean 'handle' for 'hanlde'?" in err


def test_a_single_phrase_runs_flat_and_the_options_apply(db):
    data = json.loads(run("query", db, "the handles", "--json")[1])
    assert data["mode"] == "flat" and [r["node"] for r in data["results"]] == [13, 14]
    assert [r["node"] for r in json.loads(run("query", db, "handle", "--top", 3, "--json")[1])["results"]] == [13, 14, 11]
    assert [r["node"] for r in json.loads(run("query", db, "handle", "--ratio", 0.8, "--json")[1])["results"]] == [13, 14, 11]
    assert json.loads(run("query", db, "pitcher", "--levels", "2", "--json")[1])["params"]["levels"] == [2]
    bag = json.loads(run("query", db, TEXT, "--flat", "--json")[1])
    assert bag["mode"] == "flat" and bag["chain"] is None and bag["results"][0]["node"] != 11
    chain = json.loads(run("query", db, TEXT, "--beam", 2, "--top", 1, "--descend", 2, "--json")[1])
    assert chain["params"]["beam"] == 2 and chain["params"]["descend"] == 2 and len(chain["results"]) == 1


def test_the_shorthand_is_the_query_command(db):
    code, out, err = run(db, TEXT, "--json")
    assert code == 0, err
    assert json.loads(out)["results"][0]["node"] == 11
    code, _, err = run("no-such-command-or-file", "text")
    assert code == 2 and "No such command" in err
    code, _, err = run(db.parent / "missing.db", "text")  # reads as a path: the query says what is wrong
    assert code == 2 and "no database at" in err


def test_the_human_table_goes_to_stdout(db):
    code, out, err = run("query", db, TEXT)
    assert code == 0 and err == ""
    assert "rolling pin -beside-> pitcher -hier-> handle" in out and "handle -> #11" in out


def test_answers_as_json_lines_and_csv(db):
    import csv
    import io

    lines = run("query", db, TEXT, "--jsonl")[1].splitlines()
    rows = [json.loads(line) for line in lines]
    assert rows[0]["rank"] == 1 and rows[0]["node"] == 11 and rows[0]["scene"] == "kitchen"
    assert [s["node"] for s in rows[0]["path"]] == [1, 2, 11]
    table = list(csv.DictReader(io.StringIO(run("query", db, "handle", "--top", 3, "--csv")[1])))
    assert [r["node"] for r in table] == ["13", "14", "11"] and table[0]["path"] == "handle #13"
    chain = list(csv.DictReader(io.StringIO(run("query", db, TEXT, "--csv")[1])))
    assert chain[0]["path"] == "rolling pin #1 > pitcher #2 > handle #11"
    code, out, err = run("query", db, TEXT, "--csv", "--json")
    assert code == 2 and "choose one of" in err and out == ""


def test_verbose_times_go_to_stderr_and_quiet_silences_warnings(db, monkeypatch):
    code, out, err = run("--verbose", "query", db, TEXT, "--json")
    assert code == 0 and json.loads(out)["results"][0]["node"] == 11
    assert "open and checkout" in err and "ms" in err
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    monkeypatch.setenv("LEGO_LLM_BASE_URL", f"http://127.0.0.1:{port}/v1")
    code, out, err = run("-q", "parse", TEXT, "--parser", "openai", "--json")
    assert code == 0 and err == "" and json.loads(out)["objects"] == ["rolling pin", "pitcher", "handle"]


@pytest.mark.parametrize(("args", "message"), [
    (("query", "{missing}", "mug"), "Error:"),
    (("query", "{db}", "mug", "--version", "no-such-tag"), "Error:"),
    (("query", "{db}", "   "), "Error: the query is empty"),
    (("query", "{db}", "mug", "--parser", "nope"), "Error: unknown query parser 'nope'"),
    (("query", "{db}", "on the"), "Error: in 'on the', 'on' has no object before it"),
    (("query", "{db}", "mug", "--levels", "0"), "levels are 1-based"),
    (("query", "{db}", "mug", "--beam", "0"), "Invalid value"),
])
def test_bad_input_is_an_error_with_exit_code_2(db, tmp_path, args, message):
    args = [a.format(db=db, missing=tmp_path / "absent.db") for a in args]
    code, out, err = run(*args)
    assert code == 2 and message in err and out == ""
    assert not (tmp_path / "absent.db").exists()


def test_an_unavailable_encoder_is_an_error(db):
    unregister_words()
    code, _, err = run("query", db, "mug")
    assert code == 2 and "Error: no text encoder is known for embedding model 'words'" in err


def test_parse_prints_the_chain():
    code, out, err = run("parse", TEXT)
    assert code == 0 and out.strip() == "rolling pin -beside-> pitcher -hier-> handle"
    code, out, _ = run("parse", "the dried flowers in the flowerpot", "--json")
    assert json.loads(out) == {"objects": ["flowerpot", "dried flower"], "relations": ["hier"], "types": ["inside"]}
    code, _, err = run("parse", "find the")
    assert code == 2 and err.startswith("Error: the query 'find the' names no object")
    code, _, err = run("parse", "mug", "--parser", "nope")
    assert code == 2 and "unknown query parser" in err


def test_an_unreachable_llm_falls_back_with_a_warning_line(monkeypatch):
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]  # closed again: nothing listens there
    monkeypatch.setenv("LEGO_LLM_BASE_URL", f"http://127.0.0.1:{port}/v1")
    code, out, err = run("parse", TEXT, "--parser", "openai", "--json")
    assert code == 0 and json.loads(out)["objects"] == ["rolling pin", "pitcher", "handle"]
    assert "Warning: LLM query parser" in err and "cannot connect" in err and "using the rules parser" in err


def test_queries_on_a_graph_imported_from_json(tmp_path):
    from lego_graph.export import to_json

    doc = tmp_path / "kitchen.json"
    doc.write_text(to_json(kitchen(), scene="kitchen", message="from JSON", with_embeddings=True))
    db = tmp_path / "imported.db"
    code, _, err = run("import", doc, "--db", db)
    assert code == 0, err
    code, out, err = run(db, TEXT, "--json")
    assert code == 0, err
    assert json.loads(out)["results"][0]["node"] == 11
    code, out, err = run("query", db, "handle", "--json")
    assert [r["node"] for r in json.loads(out)["results"]] == [13, 14]


def test_a_graph_imported_without_embeddings_says_why_it_cannot_be_queried(tmp_path):
    from lego_graph.export import to_json

    doc = tmp_path / "kitchen.json"
    doc.write_text(to_json(kitchen(), scene="kitchen", message="no embeddings"))
    db = tmp_path / "imported.db"
    code, _, err = run("import", doc, "--db", db)
    assert code == 0 and "Warning: it holds no node embeddings" in err
    code, out, err = run(db, TEXT)
    assert code == 2 and "Traceback" not in err and "Warning" not in err
    assert "nothing to retrieve from" in err and "--with-embeddings" in err


def test_render_without_the_builds_files_is_an_error_before_any_work(db, tmp_path):
    out = tmp_path / "answer.png"
    code, stdout, err = run("query", db, TEXT, "--render", out)
    assert code == 2 and "--render needs the build's files" in err and not out.exists() and stdout == ""
    code, _, err = run("query", db, TEXT, "--render", tmp_path / "answer.jpg")
    assert code == 2 and "give a path ending in .png" in err
