"""`lego-query` database commands through typer's CliRunner on real database files: every command's
normal use, and every bad input the issue lists -> ``Error: ...`` on stderr, exit code 2, nothing
written (and a read command never creates a database)."""

from __future__ import annotations

import json
import sqlite3
from pathlib import Path

import pytest
from graph_helpers import table_graph
from typer.testing import CliRunner

from lego_cli.lego_query import app
from lego_graph import store
from lego_graph.export import to_json


def run(*args):
    result = CliRunner().invoke(app, [str(a) for a in args])
    return result.exit_code, result.stdout, result.stderr


def files(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir())}


@pytest.fixture
def graph_file(tmp_path):
    path = tmp_path / "table.json"
    path.write_text(to_json(table_graph(), scene="kitchen", message="from a file", params={"k": 1},
                            with_embeddings=True, with_members=True), encoding="utf-8")
    return path


@pytest.fixture
def db(tmp_path, graph_file):
    path = tmp_path / "g.db"
    code, out, err = run("import", graph_file, "--db", path, "--json")
    assert code == 0, err
    assert json.loads(out)["id"] == 1
    with store.open(path) as database:
        database.commit("kitchen", table_graph().subgraph([0, 1, 2, 4]), "smaller")
    return path


def test_import_creates_the_database_and_reads_the_file_metadata(tmp_path, graph_file):
    path = tmp_path / "new.db"
    code, out, _ = run("import", graph_file, "--db", path)
    assert code == 0 and "imported" in out and "version 1 of kitchen (6 nodes)" in out
    code, out, _ = run("import", graph_file, "--db", path, "--scene", "garden", "-m", "renamed", "--json")
    v = json.loads(out)
    assert code == 0 and (v["id"], v["scene"], v["message"], v["params"], v["parent"]) == (2, "garden", "renamed", {"k": 1}, None)
    with store.open(path) as database:
        assert [x.message for x in database.versions()] == ["from a file", "renamed"]


def test_versions_and_show(db):
    code, out, _ = run("versions", db, "--json")
    assert code == 0 and [v["id"] for v in json.loads(out)] == [1, 2]
    assert [v["parent"] for v in json.loads(out)] == [None, 1]
    code, out, _ = run("versions", db, "--scene", "kitchen")
    assert code == 0 and "from a file" in out and "smaller" in out
    code, out, _ = run("show", db, "kitchen@latest", "--json")
    assert code == 0 and json.loads(out)["stats"]["n_nodes"] == 4
    code, out, _ = run("show", db, "1")
    assert code == 0 and "nodes per level" in out and "k" in out
    code, out, _ = run("show", db, "1", "3", "--json")
    node = json.loads(out)["node"]
    assert (node["id"], node["label"], node["parent"], node["children"]) == (3, "leg", 0, [5])
    assert node["adj"] == [4] and node["ancestors"] == [0] and node["embedding_models"] == ["toy"]
    code, out, _ = run("show", db, "1", "0")
    assert code == 0 and "table" in out and "a.png" in out


def test_tag_diff_export(db, tmp_path):
    assert run("tag", db, "1", "baseline")[0] == 0
    code, out, _ = run("diff", db, "baseline", "latest", "--json")
    d = json.loads(out)
    assert code == 0 and (d["a"], d["b"], d["removed"], d["added"]) == (1, 2, [3, 5], [])
    assert d["edges_removed"]["adj"] == [[3, 4]]
    code, out, _ = run("diff", db, "1", "2", "--threshold", "0.9")
    assert code == 0 and "removed (ids in 1): 3, 5" in out
    out_file = tmp_path / "out.json"
    code, out, _ = run("export", db, "kitchen@baseline", "--out", out_file, "--with-embeddings", "--with-members")
    assert code == 0 and "wrote kitchen@1" in out
    assert out_file.read_text() == (tmp_path / "table.json").read_text()  # export -> import -> export
    for fmt, check in (("node-link", lambda t: json.loads(t)["nodes"]), ("graphml", lambda t: "<graphml" in t)):
        target = tmp_path / f"out.{fmt}"
        code, out, _ = run("export", db, "2", "-o", target, "--format", fmt, "--json")
        assert code == 0 and json.loads(out)["nodes"] == 4 and check(target.read_text())


def test_delete_and_vacuum(db):
    code, _, err = run("delete", db, "1")
    assert code == 2 and "Error: version 1 is the parent of version(s) 2" in err
    code, out, _ = run("delete", db, "1", "--reparent", "--json")
    assert code == 0 and json.loads(out)["reparented"] == [2]
    code, out, _ = run("vacuum", db, "--json")
    assert code == 0 and set(json.loads(out)) == {"before", "after"}
    assert [v["id"] for v in json.loads(run("versions", db, "--json")[1])] == [2]


# -- bad input: Error, exit 2, nothing written --------------------------------------------------------
READ_COMMANDS = [
    ["versions", "{db}"], ["show", "{db}", "latest"], ["diff", "{db}", "1", "2"], ["tag", "{db}", "1", "x"],
    ["export", "{db}", "1", "--out", "{dir}/e.json"], ["delete", "{db}", "1"], ["vacuum", "{db}"],
]


@pytest.mark.parametrize("command", READ_COMMANDS, ids=lambda c: c[0])
def test_a_missing_database_is_never_created(tmp_path, command):
    missing = tmp_path / "missing.db"
    code, out, err = run(*(a.format(db=missing, dir=tmp_path) for a in command))
    assert code == 2 and err.startswith(f"Error: no database at {missing}") and out == ""
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("command", READ_COMMANDS, ids=lambda c: c[0])
def test_a_file_that_is_not_sqlite(tmp_path, command):
    path = tmp_path / "notes.txt"
    path.write_text("shopping list: eggs, milk\n" * 20)
    before = files(tmp_path)
    code, _, err = run(*(a.format(db=path, dir=tmp_path) for a in command))
    assert code == 2 and "Error:" in err and "is not a SQLite database" in err
    assert files(tmp_path) == before


def test_a_newer_schema(db, graph_file):
    conn = sqlite3.connect(db)
    conn.execute(f"PRAGMA user_version = {store.SCHEMA_VERSION + 1}")
    conn.commit()
    conn.close()
    before = files(db.parent)
    for args in (["versions", db], ["import", graph_file, "--db", db]):
        code, _, err = run(*args)
        assert code == 2 and f"Error: {db} has schema version {store.SCHEMA_VERSION + 1}" in err
    assert files(db.parent) == before


@pytest.mark.parametrize("args, message", [
    (["show", "{db}", "nope"], "Error: unknown ref 'nope'"),
    (["show", "{db}", "kitchen@nope"], "scene 'kitchen' has no version or tag 'nope'"),
    (["show", "{db}", "attic@latest"], "there is no scene 'attic'"),
    (["show", "{db}", "1", "99"], "Error: version 1 has no node 99"),
    (["diff", "{db}", "1", "7"], "there is no version 7"),
    (["versions", "{db}", "--scene", "attic"], "Error: no scene 'attic'"),
    (["export", "{db}", "7", "--out", "{dir}/e.json"], "there is no version 7"),
    (["export", "{db}", "1", "--out", "{dir}/no/e.json"], "Error: the folder to write into does not exist"),
    (["delete", "{db}", "latest@x"], "there is no scene 'latest'"),
    (["tag", "{db}", "1", "bad@name"], "Error: tag name 'bad@name' is not allowed"),
    (["diff", "{db}", "1", "2", "--threshold", "0"], "the IoU threshold must be in (0, 1]"),
    (["show", "{db}", "\u00b2"], "no version, tag or scene@... by that name"),  # a digit to isdigit, not to int
    (["show", "{db}", "kitchen@\u00b2"], "scene 'kitchen' has no version or tag"),
    (["show", "{db}", "99999999999999999999"], "there is no version 99999999999999999999"),
    (["show", "{db}", "1", "99999999999999999999"], "version 1 has no node 99999999999999999999"),
    (["export", "{db}", "1", "--out", "{db}"], "is the database being exported"),
    (["export", "{db}", "1", "--out", "{dir}"], "a folder is in the way"),
])
def test_unknown_refs_and_bad_arguments(db, tmp_path, args, message):
    before = files(tmp_path)
    code, out, err = run(*(a.format(db=db, dir=tmp_path) for a in args))
    assert code == 2 and message in err and out == ""
    assert files(tmp_path) == before


def test_a_duplicate_tag(db, tmp_path):
    assert run("tag", db, "1", "v1")[0] == 0
    before = files(tmp_path)
    code, _, err = run("tag", db, "2", "v1")
    assert code == 2 and "Error: scene 'kitchen' already has a tag 'v1' (on version 1)" in err
    assert files(tmp_path) == before


def test_export_rejects_an_unknown_format(db, tmp_path):
    code, _, err = run("export", db, "1", "--out", tmp_path / "e.csv", "--format", "csv")
    assert code == 2 and "choose one of json, node-link, graphml" in err and not (tmp_path / "e.csv").exists()


def _variant(graph_file: Path, change) -> Path:
    doc = json.loads(graph_file.read_text())
    change(doc)
    bad = graph_file.with_name("bad.json")
    bad.write_text(json.dumps(doc))
    return bad


@pytest.mark.parametrize("change, message", [
    (lambda d: d["nodes"][2]["embeddings"].update(toy="AACAPwAAAAA="),
     "node 2: embedding 'toy' has 2 values, but embedding_models gives 4 dimensions"),
    (lambda d: d["nodes"][1].update(radius="big"), "nodes[1] (node 1).radius: 'big' is not of type 'number'"),
    (lambda d: d["nodes"][5].update(parent=9), "node 5 names parent 9, which does not exist"),
    (lambda d: d.update(version=3), "has format version 3"),
    (lambda d: d["nodes"][0].update(children=[]), "node 0: children [] disagree with the parents of the other "
                                                   "nodes, which give [2, 3]"),
])
def test_import_refuses_bad_files_and_writes_nothing(tmp_path, graph_file, db, change, message):
    bad = _variant(graph_file, change)
    for target in (db, tmp_path / "fresh.db"):
        before = files(tmp_path)
        code, out, err = run("import", bad, "--db", target)
        assert code == 2 and err.startswith("Error: ") and message in err and out == ""
        assert files(tmp_path) == before  # neither the existing database nor a new one is touched


@pytest.mark.parametrize("text, message", [
    ('{"format": "lego-graph", "id": 1%s}' % ("0" * 5000), "cannot be read as JSON data"),  # int of > 4,300 digits
    ("[" * 100_000, "cannot be read as JSON data"),  # nested too deeply for the parser
])
def test_import_refuses_json_that_python_cannot_read(tmp_path, text, message):
    (tmp_path / "odd.json").write_text(text)
    code, out, err = run("import", tmp_path / "odd.json", "--db", tmp_path / "x.db")
    assert code == 2 and message in err and out == ""
    assert sorted(p.name for p in tmp_path.iterdir()) == ["odd.json"]


def test_import_refuses_numbers_beyond_64_bits(tmp_path, graph_file):
    for change in (lambda d: d["nodes"][5].update(id=10**30), lambda d: d["nodes"][1].update(score=10**400)):
        bad = _variant(graph_file, change)
        code, _, err = run("import", bad, "--db", tmp_path / "x.db")
        assert code == 2 and "a number is out of range" in err
        assert not (tmp_path / "x.db").exists()


def test_a_database_locked_by_another_writer(db, tmp_path, monkeypatch):
    monkeypatch.setattr(store, "_BUSY_TIMEOUT_S", 0.1)
    holder = sqlite3.connect(db)
    holder.execute("BEGIN IMMEDIATE")  # a real write lock, held by another connection
    data = {p.name: p.read_bytes() for p in (db, Path(f"{db}-wal")) if p.exists()}  # (readers touch the -shm)
    try:
        code, _, err = run("tag", db, "1", "v1")
        assert code == 2 and "is locked by another writer" in err and "Traceback" not in err
        assert {p.name: p.read_bytes() for p in (db, Path(f"{db}-wal")) if p.exists()} == data
    finally:
        holder.rollback()
        holder.close()
    assert run("tag", db, "1", "v1")[0] == 0  # once the lock is gone


def test_a_database_with_damaged_contents(db):
    conn = sqlite3.connect(db)
    conn.execute("UPDATE nodes SET dtype = '|O' WHERE version = 1 AND name = 'level'")  # an object array
    conn.execute("UPDATE versions SET stats = '{not json' WHERE id = 2")
    conn.commit()
    conn.close()
    code, _, err = run("show", db, "1", "0")
    assert code == 2 and "is damaged: nodes 'level' of version 1 cannot be read" in err
    code, _, err = run("versions", db)
    assert code == 2 and "is damaged: the record of version 2 cannot be read" in err


def test_import_refuses_malformed_json_and_missing_files(tmp_path):
    (tmp_path / "broken.json").write_text('{"format": "lego-graph", ')
    code, _, err = run("import", tmp_path / "broken.json", "--db", tmp_path / "x.db")
    assert code == 2 and "is not valid JSON" in err
    code, _, err = run("import", tmp_path / "absent.json", "--db", tmp_path / "x.db")
    assert code == 2 and "Error: cannot read" in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["broken.json"]


def test_import_needs_a_valid_scene_name(tmp_path):
    unnamed = tmp_path / "unnamed.json"
    unnamed.write_text(to_json(table_graph()))
    code, _, err = run("import", unnamed, "--db", tmp_path / "x.db")
    assert code == 2 and "names no scene: pass --scene NAME" in err
    code, _, err = run("import", unnamed, "--db", tmp_path / "x.db", "--scene", "a@b")
    assert code == 2 and "scene name 'a@b' is not allowed" in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["unnamed.json"]


def test_an_embedding_size_other_than_the_database_has(db, tmp_path):
    narrow = tmp_path / "narrow.json"
    doc = json.loads(to_json(table_graph(), scene="kitchen", with_embeddings=True))
    doc["embedding_models"]["toy"] = 2
    for node in doc["nodes"]:
        if "embeddings" in node:
            node["embeddings"]["toy"] = "AACAPwAAAAA="  # [1.0, 0.0] as float32
    narrow.write_text(json.dumps(doc))
    before = files(tmp_path)
    code, _, err = run("import", narrow, "--db", db)
    assert code == 2 and "embedding model 'toy' has 2 dimensions in this graph, but 4 in" in err
    assert files(tmp_path) == before


def test_versions_as_json_lines_and_csv(db):
    import csv
    import io

    lines = [json.loads(x) for x in run("versions", db, "--jsonl")[1].splitlines()]
    assert [v["id"] for v in lines] == [1, 2] and lines[1]["message"] == "smaller"
    rows = list(csv.DictReader(io.StringIO(run("versions", db, "--csv")[1])))
    assert [r["id"] for r in rows] == ["1", "2"] and rows[0]["parent"] == "" and json.loads(rows[0]["params"]) == {"k": 1}


def test_at_latest_names_the_only_scene(db, tmp_path):
    code, out, _ = run("show", db, "@latest", "--json")
    assert code == 0 and json.loads(out)["id"] == 2
    with store.open(db) as database:
        database.commit("garden", table_graph(), "another scene")
    code, out, err = run("show", db, "@latest")
    assert code == 2 and "names no scene" in err and "garden@latest" in err and out == ""


def test_export_summary_to_stdout(db, tmp_path):
    code, out, err = run("export", db, "--format", "summary", "--level", "1")
    doc = json.loads(out)
    assert code == 0 and doc["format"] == "lego-graph-summary" and doc["graph_version"] == 2
    assert {r[1] for r in doc["nodes"]} == {1} and doc["labels"] == "given"
    code, out, err = run("export", db, "--format", "summary", "--max-tokens", "60")
    assert code == 0 and json.loads(out)["omitted"]["nodes"] > 0
    code, out, err = run("export", db, "1", "--max-tokens", "100")
    assert code == 2 and "apply only to --format summary" in err and out == ""
    code, out, err = run("export", db, "1", "--format", "summary", "--with-embeddings")
    assert code == 2 and "holds no embeddings" in err and out == ""
