"""Damaged and read-only databases through `lego-query` (typer's runner, real SQLite files): a dropped
table or a corrupt page is ``Error: ...`` (exit 2, one line first, no traceback) with nothing written;
a read never writes (a bad index is rebuilt in memory with a warning; `repair` stores it); a file or
folder that cannot be written is read without leaving ``-wal``/``-shm`` files."""

from __future__ import annotations

import json
import os
import shutil
import sqlite3
import stat
from pathlib import Path

import pytest
from graph_helpers import table_graph
from query_world import kitchen, words  # noqa: F401 (words: an autouse fixture)
from typer.testing import CliRunner

from lego_cli.lego_query import app
from lego_graph import store
from lego_graph.errors import NotADatabase
from lego_graph.export import to_json


def run(*args):
    result = CliRunner().invoke(app, [str(a) for a in args])
    return result.exit_code, result.stdout, result.stderr


def files(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir()) if p.is_file()}


def assert_refused(code: int, err: str, *needles: str) -> None:
    assert code == 2, err
    assert err.startswith("Error: ") and err.count("Error:") == 1 and "Traceback" not in err, err
    for needle in needles:
        assert needle in err.splitlines()[0], err


@pytest.fixture
def good(tmp_path):
    """A closed, checkpointed database holding the kitchen graph (queryable) and a second version."""
    path = tmp_path / "src" / "good.db"
    path.parent.mkdir()
    with store.open(path, create=True) as database:
        database.commit("kitchen", kitchen(), "hand-built kitchen")
        database.commit("kitchen", kitchen(), "again")
        database.conn.execute("PRAGMA wal_checkpoint(TRUNCATE)")
    return path


def _copy(good: Path, folder: Path, name: str) -> Path:
    folder.mkdir(exist_ok=True)
    path = folder / name
    shutil.copy(good, path)
    return path


def _corrupt_table(path: Path, table: str) -> None:
    """Overwrite the root page of `table` with junk, as a failing disk would."""
    conn = sqlite3.connect(path)
    page_size = conn.execute("PRAGMA page_size").fetchone()[0]
    root = conn.execute("SELECT rootpage FROM sqlite_master WHERE name = ?", [table]).fetchone()[0]
    conn.close()
    with path.open("r+b") as f:
        f.seek((root - 1) * page_size)
        f.write(bytes(range(7, 255)) * (page_size // 248))


MISSING_TABLE_COMMANDS = [["show", "{db}", "1"], ["query", "{db}", "handle"], ["versions", "{db}"], ["delete", "{db}", "2"]]


@pytest.mark.parametrize("table", ["nodes", "versions", "tags"])
@pytest.mark.parametrize("command", MISSING_TABLE_COMMANDS, ids=lambda c: c[0])
def test_a_database_missing_a_table(good, tmp_path, table, command):
    db = _copy(good, tmp_path / "case", "db.db")
    conn = sqlite3.connect(db)
    conn.execute(f"DROP TABLE {table}")
    conn.commit()
    conn.close()
    before = files(db.parent)
    code, out, err = run(*(a.format(db=db) for a in command))
    assert_refused(code, err, "is damaged", f"table {table}", "restore the file from a backup")
    assert out == "" and files(db.parent) == before


@pytest.mark.parametrize("command", [["export", "{db}", "1", "--out", "{dir}/e.json"], ["query", "{db}", "handle"],
                                     ["import", "{graph}", "--db", "{db}"]], ids=lambda c: c[0])
def test_a_corrupt_data_page(good, tmp_path, command):
    db = _copy(good, tmp_path / "case", "db.db")
    graph = tmp_path / "graph.json"
    graph.write_text(to_json(table_graph(), scene="kitchen"), encoding="utf-8")
    _corrupt_table(db, "nodes")
    before = files(db.parent)
    code, out, err = run(*(a.format(db=db, dir=db.parent, graph=graph) for a in command))
    assert_refused(code, err, "is damaged", "malformed")
    assert out == "" and files(db.parent) == before


def test_a_wrong_index_checksum_is_rebuilt_in_memory_by_a_query_and_stored_by_repair(good, tmp_path):
    db = _copy(good, tmp_path / "case", "db.db")
    conn = sqlite3.connect(db)
    conn.execute("UPDATE indexes SET checksum = 'not the checksum'")
    conn.commit()
    conn.close()
    before = files(db.parent)
    code, out, err = run("query", db, "handle", "--json")
    assert code == 0, err
    assert "Warning: the index of version 2, model 'words' is corrupt (checksum mismatch)" in err
    assert f"lego-query repair {db}" in err and json.loads(out)["results"]
    assert files(db.parent) == before  # nothing written, no -wal/-shm left
    code, out, err = run("repair", db, "--json")
    assert code == 0, err
    assert json.loads(out) == {"integrity": "ok", "rebuilt": [
        {"version": v, "model": "words", "problem": "is corrupt (checksum mismatch)"} for v in (1, 2)]}
    code, _, err = run("query", db, "handle")
    assert code == 0 and "Warning" not in err
    assert json.loads(run("repair", db, "--json")[1])["rebuilt"] == []


def test_repair_refuses_a_corrupt_file(good, tmp_path):
    db = _copy(good, tmp_path / "case", "db.db")
    _corrupt_table(db, "nodes")
    before = files(db.parent)
    code, _, err = run("repair", db)
    assert_refused(code, err, "is damaged")
    assert files(db.parent) == before


def _read_only(path: Path) -> None:
    path.chmod(stat.S_IRUSR | stat.S_IRGRP | stat.S_IROTH | (stat.S_IXUSR if path.is_dir() else 0))


@pytest.mark.parametrize("what", ["file", "folder"])
def test_reading_a_database_that_cannot_be_written_leaves_no_file(good, tmp_path, what):
    db = _copy(good, tmp_path / "ro", "db.db")
    _read_only(db if what == "file" else db.parent)
    try:
        before = files(db.parent)
        with store.open(db, readonly=True) as database:
            assert [v.id for v in database.versions()] == [1, 2] and len(database.checkout(2)) == len(kitchen())
            assert database.index(2).kind == "flat"
            assert sorted(p.name for p in db.parent.iterdir()) == ["db.db"]  # no -wal/-shm even while open
        for args in (["versions", db], ["query", db, "handle"], ["show", db, "1"]):
            code, _, err = run(*args)
            assert code == 0 and "Error" not in err, err
        assert files(db.parent) == before
    finally:
        db.parent.chmod(0o755)
        db.chmod(0o644)


def test_a_read_only_store_refuses_writes_and_a_commit_in_flight_is_seen(good, tmp_path):
    db = _copy(good, tmp_path / "case", "db.db")
    with store.open(db, readonly=True) as database:
        with pytest.raises(store.StoreError, match="opened read-only"):
            database.tag(1, "x")
        with store.open(db) as writer:
            writer.commit("kitchen", kitchen(), "third")
        assert [v.id for v in database.versions()] == [1, 2, 3]  # a writable file is read live, not frozen


def test_opening_checks_every_column(good, tmp_path):
    db = _copy(good, tmp_path / "case", "db.db")
    conn = sqlite3.connect(db)
    conn.execute("ALTER TABLE versions DROP COLUMN attrs")
    conn.commit()
    conn.close()
    with pytest.raises(NotADatabase, match="lacks column versions.attrs"):
        store.open(db, readonly=True)
    assert os.path.exists(db)
