"""lego_graph.store: opening (and refusing) files, migrations, commit/checkout, refs, tags, delete,
vacuum, diff, stored indexes. Real SQLite files in tmp_path."""

from __future__ import annotations

import sqlite3
import warnings

import numpy as np
import pytest
from graph_helpers import MODEL, assert_same_graph, table_graph

from lego_graph import store
from lego_graph.errors import (
    DatabaseNotFound,
    DimensionMismatch,
    GraphValidationError,
    IndexError_,
    InvalidName,
    NotADatabase,
    RefNotFound,
    SchemaTooNew,
    StoreError,
    TagExists,
    VersionInUse,
)
from lego_graph.index import IndexParams
from lego_graph.model import Node, SceneGraph
from lego_graph.synthetic import random_graph


@pytest.fixture
def db(tmp_path):
    with store.open(tmp_path / "g.db", create=True) as database:
        yield database


def _count(database, table: str) -> int:
    return database.conn.execute(f"SELECT COUNT(*) FROM {table}").fetchone()[0]


# -- opening -----------------------------------------------------------------------------------------
def test_a_missing_path_is_not_created(tmp_path):
    with pytest.raises(DatabaseNotFound, match="no database at .*missing.db"):
        store.open(tmp_path / "missing.db")
    with pytest.raises(DatabaseNotFound, match="directory .* does not exist"):
        store.open(tmp_path / "no" / "dir.db", create=True)
    assert list(tmp_path.iterdir()) == []


def test_a_new_database(tmp_path):
    path = tmp_path / "new.db"
    with store.open(path, create=True) as database:
        assert database.schema_version == store.SCHEMA_VERSION == len(store.MIGRATIONS)
        assert database.conn.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
        assert database._meta("format") == "lego-graph-db" and database.versions() == []
        assert database.integrity_check() == ["ok"]
    with store.open(path) as again:  # reopening does not migrate or change anything
        assert again.schema_version == store.SCHEMA_VERSION and again.scenes() == []


@pytest.mark.parametrize("content, message", [
    (b"hello, not a database at all" * 10, "is not a SQLite database"),
    (b"", "is an empty file"),
])
def test_files_that_are_not_databases(tmp_path, content, message):
    path = tmp_path / "x.db"
    path.write_bytes(content)
    with pytest.raises(NotADatabase, match=message):
        store.open(path)
    assert path.read_bytes() == content and sorted(p.name for p in tmp_path.iterdir()) == ["x.db"]


def test_a_directory_and_other_sqlite_databases(tmp_path):
    with pytest.raises(NotADatabase, match="is a directory"):
        store.open(tmp_path)
    other = tmp_path / "other.db"
    conn = sqlite3.connect(other)
    conn.execute("CREATE TABLE customers (name TEXT)")
    conn.commit()
    conn.close()
    with pytest.raises(NotADatabase, match=r"SQLite database but not a lego_graph one \(it has tables \['customers'\]"):
        store.open(other, create=True)
    blank = tmp_path / "blank.db"
    conn = sqlite3.connect(blank)
    conn.execute("CREATE TABLE t (x)")
    conn.execute("DROP TABLE t")  # a valid SQLite file with no tables
    conn.commit()
    conn.close()
    with pytest.raises(NotADatabase, match="empty SQLite database"):
        store.open(blank)


def test_a_newer_schema_is_refused(tmp_path):
    path = tmp_path / "new.db"
    store.open(path, create=True).close()
    conn = sqlite3.connect(path)
    conn.execute(f"PRAGMA user_version = {store.SCHEMA_VERSION + 1}")
    conn.commit()
    conn.close()
    with pytest.raises(SchemaTooNew, match=f"schema version {store.SCHEMA_VERSION + 1}.*upgrade lego_graph"):
        store.open(path)


def test_migrations_run_in_order_on_open(tmp_path, monkeypatch):
    path = tmp_path / "old.db"
    with store.open(path, create=True) as database:
        database.commit("s", table_graph(), "v1 data")

    def add_notes(db):
        db.execute("CREATE TABLE notes (version INTEGER, text TEXT)")

    monkeypatch.setattr(store, "MIGRATIONS", [*store.MIGRATIONS, add_notes])
    monkeypatch.setattr(store, "SCHEMA_VERSION", len(store.MIGRATIONS))
    with store.open(path) as database:
        assert database.schema_version == 2 and database._meta("schema_version") == "2"
        assert "notes" in database.db.table_names()
        assert_same_graph(database.checkout(1), table_graph())


# -- commit and checkout -----------------------------------------------------------------------------
def test_commit_and_checkout_round_trip(db):
    g = table_graph()
    v = db.commit("kitchen", g, "first build", {"min_cluster_size": 20, "levels": [1, 2]})
    assert (v.id, v.scene, v.parent, v.message) == (1, "kitchen", None, "first build")
    assert v.params == {"min_cluster_size": 20, "levels": [1, 2]} and v.models == {MODEL: 4}
    assert v.stats["n_nodes"] == 6 and v.stats["levels"] == {"1": 2, "2": 3, "3": 1} and v.tags == ()
    assert v.created.endswith("+00:00")
    back = db.checkout(1)
    assert_same_graph(back, g)
    assert back.node(0).attrs == {"colour": "oak"} and dict(back.edge_attrs(0, 1, "adj")) == {"gap": 0.25}
    assert db.resolve(1) == v and db.versions() == [v]


def test_degenerate_graphs_round_trip(db):
    for graph in (SceneGraph([]), SceneGraph([Node(0, 1)]), random_graph(50, 3, dim=0)):
        v = db.commit("odd", graph)
        assert_same_graph(db.checkout(v.id), graph)


def test_large_arrays_are_chunked(db, monkeypatch):
    monkeypatch.setattr(store, "CHUNK_BYTES", 1000)
    g = random_graph(300, 4, dim=16, seed=3)
    v = db.commit("big", g)
    assert db.conn.execute("SELECT MAX(chunk) FROM embeddings WHERE name = 'vectors'").fetchone()[0] == 300 * 16 * 4 // 1000
    assert_same_graph(db.checkout(v.id), g)


def test_parents_default_to_the_scene_latest(db):
    g = table_graph()
    a = db.commit("kitchen", g)
    b = db.commit("kitchen", g)
    c = db.commit("garden", g)
    d = db.commit("kitchen", g, parent=a.id)
    assert (b.parent, c.parent, d.parent) == (a.id, None, a.id)
    with pytest.raises(StoreError, match="parent version 3 belongs to scene 'garden', not 'kitchen'"):
        db.commit("kitchen", g, parent=c.id)
    with pytest.raises(RefNotFound):
        db.commit("kitchen", g, parent="nope")
    assert [v.id for v in db.versions("kitchen")] == [1, 2, 4] and db.scenes() == ["garden", "kitchen"]


@pytest.mark.parametrize("name", ["", "x@y", "latest", "42", " padded", "tab\there", "x" * 201, 7])
def test_bad_scene_and_tag_names(db, name):
    with pytest.raises(InvalidName):
        db.commit(name, table_graph())
    db_version = db.commit("ok", table_graph())
    with pytest.raises(InvalidName):
        db.tag(db_version.id, name)


def test_names_may_hold_spaces_and_unicode(db):
    v = db.commit("salle à manger", table_graph())
    db.tag(v.id, "v1.0 final")
    assert db.resolve("salle à manger@v1.0 final").id == v.id == db.resolve("v1.0 final").id


def test_rejected_commits_write_nothing(db):
    db.commit("s", table_graph())
    before = {t: _count(db, t) for t in ("versions", "nodes", "embeddings", "scenes")}
    with pytest.raises(StoreError, match="params must be JSON-serialisable"):
        db.commit("s", table_graph(), params={"x": object()})
    with pytest.raises(StoreError, match="params must be JSON-serialisable"):
        db.commit("s", table_graph(), params={"x": float("nan")})
    bad_attrs = SceneGraph([Node(0, 1), Node(1, 1, attrs={"when": {1, 2}})])
    with pytest.raises(GraphValidationError, match="node 1: attrs must be JSON data"):
        db.commit("s", bad_attrs)
    tuple_attrs = SceneGraph([Node(0, 1, attrs={"pair": (1, 2)})])  # would read back as a list
    with pytest.raises(GraphValidationError, match="node 0: attrs must be JSON data that reads back the same"):
        db.commit("s", tuple_attrs)
    wider = SceneGraph([Node(0, 1, embeddings={MODEL: np.ones(8)})])
    with pytest.raises(DimensionMismatch, match="'toy' has 8 dimensions in this graph, but 4 in"):
        db.commit("other-scene", wider)
    with pytest.raises(StoreError, match="needs a SceneGraph"):
        db.commit("s", [Node(0, 1)])
    assert {t: _count(db, t) for t in before} == before


# -- refs and tags -----------------------------------------------------------------------------------
def test_refs(db):
    g = table_graph()
    k1, k2, g1 = db.commit("kitchen", g), db.commit("kitchen", g), db.commit("garden", g)
    db.tag(k1.id, "baseline")
    db.tag(g1.id, "best")
    db.tag(k2.id, "best")
    assert db.resolve(2).id == db.resolve("2").id == db.resolve(np.int64(2)).id == db.resolve(k2).id == 2
    assert db.resolve("latest").id == 3 and db.resolve("kitchen@latest").id == 2
    assert db.resolve("kitchen@best").id == 2 and db.resolve("garden@best").id == 3
    assert db.resolve("baseline").id == 1 and db.resolve("kitchen@1").id == 1
    assert db.resolve("kitchen@baseline").tags == ("baseline",)
    with pytest.raises(RefNotFound, match="tag 'best' exists in scenes garden, kitchen; say which, e.g. garden@best"):
        db.resolve("best")
    with pytest.raises(RefNotFound, match=r"unknown ref 'nope'.*Versions: 1, 2, 3; scenes: garden, kitchen; "
                                          r"tags: garden@best, kitchen@baseline, kitchen@best"):
        db.checkout("nope")
    for ref in ("9", "garden@1", "garden@baseline", "attic@latest", "", None, 2.5):
        with pytest.raises(RefNotFound):
            db.resolve(ref)


def test_an_empty_database_has_no_latest(db):
    with pytest.raises(RefNotFound, match="the database has no versions yet"):
        db.resolve("latest")
    with pytest.raises(RefNotFound, match="no scene 'kitchen'"):
        db.versions("kitchen")


def test_duplicate_tags_are_refused(db):
    v = db.commit("kitchen", table_graph())
    db.tag(v.id, "v1")
    with pytest.raises(TagExists, match="scene 'kitchen' already has a tag 'v1' \\(on version 1\\)"):
        db.tag("latest", "v1")
    assert db.commit("garden", table_graph()) and db.tag("garden@latest", "v1").tags == ("v1",)  # per scene


# -- delete, vacuum, diff ----------------------------------------------------------------------------
def test_delete_refuses_parents_unless_reparenting(db):
    g = table_graph()
    a, b, c = (db.commit("kitchen", g) for _ in range(3))
    db.tag(b.id, "middle")
    with pytest.raises(VersionInUse, match="version 2 is the parent of version\\(s\\) 3"):
        db.delete(b.id)
    assert len(db.versions()) == 3
    done = db.delete("kitchen@middle", reparent=True)
    assert done.version.id == 2 and done.reparented == (3,) and done.tags == ("middle",)
    assert db.resolve(3).parent == 1 and [v.id for v in db.versions()] == [1, 3]
    assert _count(db, "nodes") == 2 * len([r for r in db.conn.execute("SELECT DISTINCT name FROM nodes WHERE version = 1")])
    with pytest.raises(RefNotFound):
        db.resolve("middle")
    db.delete(3)
    db.delete(1)
    assert db.scenes() == [] and db.versions() == []
    assert db.commit("kitchen", g).id == 4  # ids are never reused
    assert db.integrity_check() == ["ok"]


def test_vacuum_reclaims_deleted_versions(db):
    db.commit("s", table_graph())
    db.commit("big", random_graph(4000, 5, dim=128, seed=1))  # 2 MB of embeddings alone
    before = db.vacuum()["after"]
    db.delete("big@latest")
    sizes = db.vacuum()
    assert sizes["before"] >= before and sizes["after"] < before - 2_000_000 and db.integrity_check() == ["ok"]
    assert_same_graph(db.checkout(1), table_graph())


def test_diff_through_the_store(db):
    g = table_graph()
    db.commit("kitchen", g)
    db.commit("kitchen", g.subgraph([0, 1, 2, 4]))
    d = db.diff(1, "latest")
    assert (d.a, d.b) == (1, 2) and d.removed.tolist() == [3, 5] and d.added.tolist() == []
    assert d.edges_removed["adj"].tolist() == [[3, 4]] and d.edges_removed["hier"].tolist() == [[0, 3], [3, 5]]


# -- indexes -----------------------------------------------------------------------------------------
def test_the_stored_index_loads_without_rebuilding(db):
    v = db.commit("kitchen", table_graph())
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        index = db.index(v.id)
    assert index.kind == "flat" and index.search(np.array([1, 0, 0, 0.0]), 1)[0].tolist() == [[0]]
    assert db.conn.execute("SELECT kind, length(checksum) FROM indexes").fetchall() == [("flat", 64)]


def _stored_kinds(db) -> list[str]:
    return [k for (k,) in db.conn.execute("SELECT kind FROM indexes ORDER BY version, chunk")]


def test_an_ivf_index_is_built_at_commit_when_asked_and_stored(db):
    g = random_graph(400, 4, dim=16, seed=2)
    v = db.commit("s", g, index_params=IndexParams(exact_threshold=100, nprobe=2), build_index="now")
    assert _stored_kinds(db) == ["ivf"]
    index = db.index(v.id)
    assert index.kind == "ivf" and index.params.exact_threshold == 100
    ids, mat = g.embedding_matrix("synthetic-clip")
    assert index.search(mat[:20], 1)[0].ravel().tolist() == ids[:20].tolist()


def test_by_default_an_ivf_index_is_built_by_the_first_query_without_a_warning(db):
    g = random_graph(400, 4, dim=16, seed=2)
    v = db.commit("s", g, index_params=IndexParams(exact_threshold=100, nprobe=2))
    assert _stored_kinds(db) == ["deferred"]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        first = db.index(v.id)
        assert _stored_kinds(db) == ["ivf"] and first.params.exact_threshold == 100
        again = db.index(v.id)
    mat = g.embedding_matrix("synthetic-clip")[1][:10]
    assert np.array_equal(first.search(mat, 3)[0], again.search(mat, 3)[0])


def test_lazy_builds_even_exact_indexes_on_first_use(db):
    v = db.commit("kitchen", table_graph(), build_index="lazy")
    assert _stored_kinds(db) == ["deferred"]
    assert db.index(v.id).kind == "flat" and _stored_kinds(db) == ["flat"]
    with pytest.raises(StoreError, match="build_index must be"):
        db.commit("kitchen", table_graph(), build_index="later")


@pytest.mark.parametrize("damage, problem", [
    ("UPDATE indexes SET data = zeroblob(100)", "is corrupt \\(checksum mismatch\\)"),
    ("DELETE FROM indexes", "is missing"),
])
def test_a_missing_or_corrupt_index_is_rebuilt_with_a_warning(db, damage, problem):
    g = random_graph(400, 4, dim=16, seed=2)
    v = db.commit("s", g, index_params=IndexParams(exact_threshold=100, nprobe=2), build_index="now")
    expected = db.index(v.id).search(g.embedding_matrix("synthetic-clip")[1][:5], 3)[0]
    with db._write():
        db.conn.execute(damage)
    with pytest.warns(UserWarning, match=problem + ": rebuilding it from the embeddings"):
        rebuilt = db.index(v.id)
    assert rebuilt.kind == ("ivf" if "corrupt" in problem else "flat")  # the stored params survive corruption
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # stored again: no second warning
        again = db.index(v.id)
    assert again.kind == rebuilt.kind
    if rebuilt.kind == "ivf":
        assert np.array_equal(again.search(g.embedding_matrix("synthetic-clip")[1][:5], 3)[0], expected)


def test_index_of_a_checked_out_graph(db):
    g = random_graph(300, 4, dim=16, seed=5)
    v = db.commit("s", g, index_params=IndexParams(exact_threshold=100, nprobe=2), build_index="now")
    back = db.checkout(v.id)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        index = db.index(v.id, graph=back)
    assert index.kind == "ivf" and np.array_equal(index.ids, back.embedding_matrix("synthetic-clip")[0])
    with pytest.raises(IndexError_, match="the graph given is not version 1"):
        db.index(v.id, graph=table_graph())


def test_index_model_choice(db):
    two = SceneGraph([Node(0, 1, embeddings={"a": [1.0, 0.0], "b": [0.0, 1.0, 0.0]})])
    v = db.commit("s", two)
    with pytest.raises(IndexError_, match="has embeddings of a, b: say which model"):
        db.index(v.id)
    with pytest.raises(IndexError_, match="has no embeddings of model 'c'; it has: a, b"):
        db.index(v.id, "c")
    assert db.index(v.id, "b").dim == 3
    assert db.index(v.id, "a", params=IndexParams(exact_threshold=0)).kind == "ivf"  # asked for: rebuilt, stored
    assert db.index(v.id, "a").kind == "ivf"


def test_rel_edges_are_stored_and_checked_out(db):
    from test_model import rel_graph

    g = rel_graph()
    db.commit("kitchen", g, "with relations", {})
    back = db.checkout(1)
    assert_same_graph(back, g)
    assert back.related(4, ["on"], "src") == (2,) and dict(back.edge_attrs(2, 4, "rel")) == {"gap": 0.1}
    assert db.resolve(1).stats["n_edges"]["rel"] == 3
