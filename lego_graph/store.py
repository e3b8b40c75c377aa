"""The versioned scene-graph database: one SQLite file (WAL mode) through sqlite-utils.

A database holds scenes; each scene has immutable *versions* (a parent, message, build parameters,
stats, the embedding models and their dimensions) and *tags* naming versions. A *ref* is a version
id (``3``), a tag (``best``; must be unique across scenes), ``latest``, ``scene@latest`` or
``scene@tag`` (``scene@3`` also works); in a database of one scene, ``@latest`` and ``@tag`` name it.

Layout (schema version `SCHEMA_VERSION`, kept in ``PRAGMA user_version`` and the ``meta`` table):

- ``meta(key, value)``, ``scenes(name, created)``, ``models(id, dim)`` (a model id has one
  dimension in a database), ``versions(id, scene, parent, created, message, params, stats, models,
  attrs, n_nodes)`` (JSON in the text columns; ids are AUTOINCREMENT so a deleted id never comes
  back), ``tags(scene, name, version, created)``.
- Per-version arrays, one row per chunk (at most `CHUNK_BYTES`) of one column of the version's
  `NodeTable`: ``nodes`` (ids, level, parent, centroid, radius, bbox_min, bbox_max, n_gaussians,
  score as little-endian binary; label, caption, attrs as JSON arrays), ``members`` (offsets,
  the uint32 Gaussian ids and, when any is below 1, the float32 ``confidence`` of each membership:
  a row that versions written before it simply lack, read as every member at 1, so the schema
  version did not change), ``best_views`` (offsets, view, score, name), ``edges`` (per kind: the
  ``adj`` pairs and edge attributes; ``hier`` edges are the parents, so only their attributes are
  stored), ``embeddings`` (per model: node ids and float32 vectors) and ``indexes`` (per model: a
  `NodeIndex` blob with its SHA-256).
  Measured (``bench/bench_store.py --rows``, 100k nodes): one row per node for the scalar columns
  alone takes 0.8 s to insert and 0.5 s to fetch (before conversion to arrays), half the 1 s
  checkout budget before a single embedding is read; column blobs write and read at disk speed
  (the whole 273 MB version: commit ~2 s, checkout ~0.7 s on the same loaded 2-core machine).

Guarantees: a version is written in one ``BEGIN IMMEDIATE`` transaction (``synchronous=FULL``) and
becomes visible only when it commits; a process killed mid-commit leaves the database as it was
(tests/lego_graph/test_store_crash.py). Readers in other processes read consistent snapshots (each
read is one transaction) and never see a half-written version. The expensive part of a commit that
does not need the database, building approximate indexes, runs before the write lock is taken.
A read-only open (``open(path, readonly=True)``, what the CLI's reading commands use) writes nothing:
no index row, no ``-wal``/``-shm`` left beside a file that cannot be written; `Store.repair` stores
the indexes a read could only rebuild in memory. Opening checks every table and column of the
schema, and a damaged page or table met later raises `NotADatabase` saying what to do.

Migrations: `MIGRATIONS[v]` upgrades schema v to v+1 (``MIGRATIONS[0]`` creates the schema); `open`
applies the missing ones in one transaction. A database with a newer schema raises `SchemaTooNew`.
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
import sqlite3
import warnings
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any
from urllib.parse import quote

import numpy as np
import sqlite_utils

from lego_graph import __version__
from lego_graph.diff import GraphDiff, diff_graphs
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
from lego_graph.index import IndexParams, NodeIndex
from lego_graph.model import NodeTable, SceneGraph

__all__ = ["SCHEMA_VERSION", "MIGRATIONS", "CHUNK_BYTES", "Version", "Deleted", "Store", "open", "check_name"]

DB_FORMAT = "lego-graph-db"
CHUNK_BYTES = 256 << 20  # SQLite refuses blobs over 1e9 bytes; 1M x 512 float32 embeddings are 2 GB
_PAGE_SIZE = 65536  # large blobs read and write faster in large pages (set when the file is created)
_BUSY_TIMEOUT_S = 60.0

_BAD_NAME = re.compile(r"@|[\x00-\x1f\x7f]|^\s|\s$")  # '@' splits refs; control characters; edge spaces
_MAX_ID = 2**63 - 1  # SQLite's largest INTEGER


def _is_id(text: str) -> bool:
    """`text` is an ASCII version id ('²' is a digit to `str.isdigit` but not to `int`)."""
    return text.isascii() and text.isdigit()


def _damaged_file(path: Path, detail: str) -> NotADatabase:
    return NotADatabase(f"{path} is damaged ({detail}): restore the file from a backup, or import its versions "
                        "again from exports (`lego-query export` of a sound copy)")


@contextmanager
def _storage_errors(path: Path) -> Iterator[None]:
    """SQLite failing on the file (read-only, locked, disk full, damaged pages or tables) as a user-facing
    `StoreError`."""
    try:
        yield
    except sqlite3.DatabaseError as exc:
        text = str(exc)
        if "malformed" in text or "no such table" in text or "no such column" in text or "not a database" in text:
            raise _damaged_file(path, text) from None
        if not isinstance(exc, sqlite3.OperationalError):
            raise _damaged_file(path, text) from None
        if "readonly" in text:
            raise StoreError(f"cannot write to {path}: it or its folder is read-only ({text}); make both "
                             "writable, or copy the database into a writable folder") from None
        if "locked" in text or "busy" in text:
            raise StoreError(f"{path} is locked by another writer ({text}): try again when it has finished") from None
        if "disk" in text or "full" in text:
            raise StoreError(f"cannot write to {path} ({text}): free some space and try again") from None
        raise


def _expected_schema() -> dict[str, set[str]]:
    """Table -> columns of a database made by `MIGRATIONS` (built in memory, so it follows every migration)."""
    conn = sqlite3.connect(":memory:")
    try:
        db = sqlite_utils.Database(conn, execute_plugins=False)
        for step in MIGRATIONS:
            step(db)
        return _schema_of(conn)
    finally:
        conn.close()


def _schema_of(conn: sqlite3.Connection) -> dict[str, set[str]]:
    tables = [r[0] for r in conn.execute("SELECT name FROM sqlite_master WHERE type = 'table' "
                                         "AND name NOT LIKE 'sqlite_%'")]
    return {t: {r[1] for r in conn.execute(f"PRAGMA table_info({json.dumps(t)})")} for t in tables}


def _cannot_write(path: Path) -> bool:
    """The file or its folder cannot be written (by permissions, even for a user who could override them)."""
    def writable(q: Path) -> bool:
        return os.access(q, os.W_OK) and bool(q.stat().st_mode & 0o222)

    return not (writable(path) and writable(path.parent))


_ARRAY_TABLES = ("nodes", "members", "best_views", "edges", "embeddings")


def _create_v1(db: sqlite_utils.Database) -> None:
    """Schema version 1."""
    columns = "chunk INTEGER NOT NULL, dtype TEXT NOT NULL, shape TEXT NOT NULL, data BLOB NOT NULL"
    db.executescript(f"""
        CREATE TABLE meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
        CREATE TABLE scenes (name TEXT PRIMARY KEY, created TEXT NOT NULL);
        CREATE TABLE models (id TEXT PRIMARY KEY, dim INTEGER NOT NULL);
        CREATE TABLE versions (
            id INTEGER PRIMARY KEY AUTOINCREMENT,
            scene TEXT NOT NULL REFERENCES scenes(name),
            parent INTEGER REFERENCES versions(id),
            created TEXT NOT NULL, message TEXT NOT NULL, params TEXT NOT NULL, stats TEXT NOT NULL,
            models TEXT NOT NULL, attrs TEXT NOT NULL, n_nodes INTEGER NOT NULL);
        CREATE INDEX versions_scene ON versions(scene, id);
        CREATE INDEX versions_parent ON versions(parent);
        CREATE TABLE tags (
            scene TEXT NOT NULL REFERENCES scenes(name), name TEXT NOT NULL,
            version INTEGER NOT NULL REFERENCES versions(id), created TEXT NOT NULL,
            PRIMARY KEY (scene, name));
        CREATE INDEX tags_version ON tags(version);
        CREATE TABLE nodes (version INTEGER NOT NULL REFERENCES versions(id), name TEXT NOT NULL, {columns});
        CREATE UNIQUE INDEX nodes_key ON nodes(version, name, chunk);
        CREATE TABLE members (version INTEGER NOT NULL REFERENCES versions(id), name TEXT NOT NULL, {columns});
        CREATE UNIQUE INDEX members_key ON members(version, name, chunk);
        CREATE TABLE best_views (version INTEGER NOT NULL REFERENCES versions(id), name TEXT NOT NULL, {columns});
        CREATE UNIQUE INDEX best_views_key ON best_views(version, name, chunk);
        CREATE TABLE edges (version INTEGER NOT NULL REFERENCES versions(id), kind TEXT NOT NULL,
                            name TEXT NOT NULL, {columns});
        CREATE UNIQUE INDEX edges_key ON edges(version, kind, name, chunk);
        CREATE TABLE embeddings (version INTEGER NOT NULL REFERENCES versions(id), model TEXT NOT NULL
                                 REFERENCES models(id), name TEXT NOT NULL, {columns});
        CREATE UNIQUE INDEX embeddings_key ON embeddings(version, model, name, chunk);
        CREATE TABLE indexes (version INTEGER NOT NULL REFERENCES versions(id), model TEXT NOT NULL
                              REFERENCES models(id), kind TEXT NOT NULL, params TEXT NOT NULL,
                              checksum TEXT NOT NULL, nbytes INTEGER NOT NULL, chunk INTEGER NOT NULL,
                              data BLOB NOT NULL);
        CREATE UNIQUE INDEX indexes_key ON indexes(version, model, chunk);
    """)


MIGRATIONS: list[Callable[[sqlite_utils.Database], None]] = [_create_v1]
SCHEMA_VERSION = len(MIGRATIONS)


@dataclass(frozen=True)
class Version:
    """One committed version of a scene (immutable)."""

    id: int
    scene: str
    parent: int | None
    created: str  # ISO 8601, UTC
    message: str
    params: Mapping[str, Any]
    stats: Mapping[str, Any]
    models: Mapping[str, int]  # embedding model id -> dimension
    tags: tuple[str, ...] = ()

    def to_dict(self) -> dict[str, Any]:
        return {"id": self.id, "scene": self.scene, "parent": self.parent, "created": self.created,
                "message": self.message, "params": dict(self.params), "stats": dict(self.stats),
                "models": dict(self.models), "tags": list(self.tags)}


@dataclass(frozen=True)
class Deleted:
    """What `Store.delete` did."""

    version: Version
    reparented: tuple[int, ...] = ()  # versions whose parent became ``version.parent``
    tags: tuple[str, ...] = ()  # tags removed with it


def _now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="microseconds")


def _json(value: Any, what: str) -> str:
    try:
        return json.dumps(value, allow_nan=False, ensure_ascii=False, sort_keys=True)
    except (TypeError, ValueError) as exc:
        raise StoreError(f"{what} must be JSON-serialisable (no NaN/infinity): {exc}") from None


def check_name(name: Any, what: str) -> str:
    """`name` if it can name a scene or tag (refs stay unambiguous), else `InvalidName`."""
    if not isinstance(name, str) or not name or len(name) > 200 or _BAD_NAME.search(name) \
            or name == "latest" or _is_id(name):
        raise InvalidName(
            f"{what} {name!r} is not allowed: it must be 1-200 characters without '@', control characters or "
            "leading/trailing spaces, not all digits and not 'latest'"
        )
    return name


def _le(dtype: str) -> np.dtype:
    return np.dtype(dtype).newbyteorder("<")


class Store:
    """A lego_graph database file. Use `open`; close it (or use ``with``) when done."""

    def __init__(self, path: str | Path, *, create: bool = False, readonly: bool = False) -> None:
        self.path = Path(path)
        self.readonly = readonly
        p = self.path
        if create and readonly:
            raise StoreError("a database cannot be both created and opened read-only")
        self._create = create
        fresh = not p.exists()
        if fresh:
            if not create:
                raise DatabaseNotFound(f"no database at {p}: check the path (a read never creates one)")
            if not p.parent.is_dir():
                raise DatabaseNotFound(f"cannot create {p}: directory {p.parent} does not exist")
        elif p.is_dir():
            raise NotADatabase(f"{p} is a directory, not a database file")
        else:
            with p.open("rb") as f:
                head = f.read(16)
            if head and head != b"SQLite format 3\x00":
                raise NotADatabase(f"{p} is not a SQLite database (it does not start with the SQLite header)")
            if not head and not create:
                raise NotADatabase(f"{p} is an empty file, not a lego_graph database")
        try:
            conn = sqlite3.connect(self._uri(), uri=True, timeout=_BUSY_TIMEOUT_S)
        except sqlite3.Error as exc:
            raise StoreError(f"cannot open {p}: {exc}") from None
        self.db = sqlite_utils.Database(conn, execute_plugins=False)
        self.conn = conn
        try:
            self._prepare(fresh or p.stat().st_size == 0, create)
        except sqlite3.DatabaseError as exc:
            conn.close()
            if "readonly" in str(exc) or "unable to open" in str(exc):
                raise StoreError(f"cannot open {p} for writing ({exc}): a database in WAL mode needs to write "
                                 f"{p.name}-wal and {p.name}-shm beside it; make its folder writable, or copy it "
                                 "into a writable folder (reading commands work as it is)") from None
            raise NotADatabase(f"{p} is not a usable SQLite database ({exc}): restore it from a backup, or import "
                               "its versions again from exports") from None
        except BaseException:
            conn.close()
            raise

    def _uri(self) -> str:
        """The SQLite URI to open: read-write (and create), or read-only. A read-only open of a file that
        cannot be written (or whose folder cannot) is ``immutable`` unless a ``-wal`` beside it holds
        commits, so it creates no ``-wal``/``-shm``; one of a writable file opens read-write with
        ``query_only`` set (`_prepare`), so SQLite removes its ``-wal``/``-shm`` on close, as after any
        use, and nothing of the database is written."""
        base = f"file:{quote(str(self.path.resolve()))}"
        if not self.readonly:
            return f"{base}?mode={'rwc' if self._create else 'rw'}"
        if _cannot_write(self.path):
            wal = Path(f"{self.path}-wal")
            return f"{base}?mode=ro" if wal.exists() and wal.stat().st_size else f"{base}?mode=ro&immutable=1"
        return f"{base}?mode=rw"

    # -- opening and migrations --------------------------------------------------------------------
    def _prepare(self, empty: bool, create: bool) -> None:
        conn = self.conn
        if self.readonly:
            conn.execute("PRAGMA query_only = ON")
        else:
            conn.execute("PRAGMA foreign_keys = ON")
            conn.execute("PRAGMA synchronous = FULL")
            conn.execute("PRAGMA journal_size_limit = 67108864")
        version = conn.execute("PRAGMA user_version").fetchone()[0]
        if version > SCHEMA_VERSION:
            raise SchemaTooNew(
                f"{self.path} has schema version {version}, but this lego_graph ({__version__}) reads up to "
                f"{SCHEMA_VERSION}: upgrade lego_graph to use it"
            )
        tables = set(self.db.table_names())
        if version == 0:
            if tables:
                raise NotADatabase(f"{self.path} is a SQLite database but not a lego_graph one "
                                   f"(it has tables {sorted(tables)[:5]} and no lego_graph schema)")
            if not create:
                raise NotADatabase(f"{self.path} is an empty SQLite database, not a lego_graph one")
            if empty:
                conn.execute(f"PRAGMA page_size = {_PAGE_SIZE}")
            self.db.enable_wal()
        elif "meta" not in tables or self._meta("format") != DB_FORMAT:
            raise NotADatabase(f"{self.path} is a SQLite database but not a lego_graph one (no lego_graph meta table)")
        if version < SCHEMA_VERSION:
            if self.readonly:
                raise StoreError(f"{self.path} has schema version {version}, older than this lego_graph's "
                                 f"{SCHEMA_VERSION}: upgrade it once with `lego-query repair {self.path}` (it "
                                 "writes the file), then read it")
            self._migrate()
        self._check_tables()

    def _check_tables(self) -> None:
        """`NotADatabase` naming what is missing when a table or column of the schema is absent."""
        found, expected = _schema_of(self.conn), _expected_schema()
        missing = sorted(set(expected) - set(found))
        columns = sorted(f"{t}.{c}" for t in expected if t in found for c in expected[t] - found[t])
        if missing or columns:
            what = ", ".join([*(f"table {t}" for t in missing), *(f"column {c}" for c in columns)])
            raise _damaged_file(self.path, f"it lacks {what} of the lego_graph schema")

    def _meta(self, key: str) -> str | None:
        row = self.conn.execute("SELECT value FROM meta WHERE key = ?", [key]).fetchone()
        return row[0] if row else None

    def _migrate(self) -> None:
        with self._write():
            version = self.conn.execute("PRAGMA user_version").fetchone()[0]  # another process may have migrated
            for step in range(version, SCHEMA_VERSION):
                MIGRATIONS[step](self.db)
            self.conn.execute(f"PRAGMA user_version = {SCHEMA_VERSION}")
            for key, value in (("format", DB_FORMAT), ("schema_version", str(SCHEMA_VERSION)),
                               ("written_by", f"lego_graph {__version__}")):
                self.conn.execute("INSERT OR REPLACE INTO meta (key, value) VALUES (?, ?)", [key, value])

    @property
    def schema_version(self) -> int:
        return int(self.conn.execute("PRAGMA user_version").fetchone()[0])

    # -- transactions ------------------------------------------------------------------------------
    @contextmanager
    def _write(self) -> Iterator[None]:
        """One write transaction, taking the write lock at once (other writers wait, readers do not).
        A read-only, locked or full file raises `StoreError`, with nothing written."""
        if self.readonly:
            raise StoreError(f"{self.path} was opened read-only: open it without readonly=True to change it")
        with _storage_errors(self.path):
            self.conn.execute("BEGIN IMMEDIATE")
            try:
                yield
            except BaseException:
                if self.conn.in_transaction:
                    self.conn.execute("ROLLBACK")
                raise
            self.conn.execute("COMMIT")

    @contextmanager
    def _read(self) -> Iterator[None]:
        """One read transaction: every query inside sees the same committed snapshot. A damaged file
        (a corrupt page, a dropped table) raises `NotADatabase` saying what to do."""
        with _storage_errors(self.path):
            if self.conn.in_transaction:
                yield
                return
            self.conn.execute("BEGIN")
            try:
                yield
            finally:
                self.conn.execute("COMMIT")

    def close(self) -> None:
        self.conn.close()

    def __enter__(self) -> "Store":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"Store({str(self.path)!r})"

    # -- versions and refs -------------------------------------------------------------------------
    def _version(self, row: Mapping[str, Any]) -> Version:
        tags = tuple(r[0] for r in self.conn.execute("SELECT name FROM tags WHERE version = ? ORDER BY name", [row["id"]]))
        try:
            params, stats, models = (json.loads(row[k]) for k in ("params", "stats", "models"))
        except (TypeError, ValueError) as exc:
            raise self._damaged(f"the record of version {row['id']}", exc) from None
        return Version(id=int(row["id"]), scene=row["scene"], parent=row["parent"], created=row["created"],
                       message=row["message"], params=params, stats=stats, models=models, tags=tags)

    def _damaged(self, what: str, exc: Exception) -> NotADatabase:
        return NotADatabase(f"{self.path} is damaged: {what} cannot be read ({exc}); restore the file from a "
                            "backup, or import the version again from an export")

    def _rows(self, sql: str, params: list) -> list[dict]:
        return list(self.db.query(sql, params))

    def scenes(self) -> list[str]:
        with self._read():
            return [r[0] for r in self.conn.execute("SELECT name FROM scenes ORDER BY name")]

    def versions(self, scene: str | None = None) -> list[Version]:
        """Every version (of `scene`), oldest first."""
        with self._read():
            if scene is None:
                rows = self._rows("SELECT * FROM versions ORDER BY id", [])
            else:
                if not self.conn.execute("SELECT 1 FROM scenes WHERE name = ?", [scene]).fetchone():
                    raise RefNotFound(f"no scene {scene!r} in {self.path}; scenes: {self._list(self.scenes())}")
                rows = self._rows("SELECT * FROM versions WHERE scene = ? ORDER BY id", [scene])
            return [self._version(r) for r in rows]

    @staticmethod
    def _list(items: list, limit: int = 12) -> str:
        if not items:
            return "none"
        shown = ", ".join(str(x) for x in items[:limit])
        return shown + (f", ... ({len(items)} in all)" if len(items) > limit else "")

    def _not_found(self, ref: Any, why: str) -> RefNotFound:
        ids = [r[0] for r in self.conn.execute("SELECT id FROM versions ORDER BY id")]
        tags = [f"{s}@{t}" for s, t in self.conn.execute("SELECT scene, name FROM tags ORDER BY scene, name")]
        return RefNotFound(
            f"unknown ref {str(ref)!r}: {why}. Versions: {self._list(ids)}; scenes: {self._list(self.scenes())}; "
            f"tags: {self._list(tags)}. A ref is a version id, a tag, latest, scene@latest or scene@tag"
        )

    def _one(self, sql: str, args: list) -> tuple | None:
        return self.conn.execute(sql, args).fetchone()

    def _resolve_id(self, ref: Any) -> int:
        if isinstance(ref, Version):
            ref = ref.id
        if isinstance(ref, (int, np.integer)) and not isinstance(ref, bool):
            ref = str(int(ref))
        if not isinstance(ref, str) or not ref.strip():
            raise self._not_found(ref, "a ref must be a non-empty string or a version id")
        ref = ref.strip()
        one = self._one
        if _is_id(ref):
            row = one("SELECT id FROM versions WHERE id = ?", [int(ref)]) if int(ref) <= _MAX_ID else None
            if not row:
                raise self._not_found(ref, f"there is no version {ref}")
            return int(row[0])
        if ref == "latest":
            row = one("SELECT MAX(id) FROM versions", [])
            if row[0] is None:
                raise self._not_found(ref, "the database has no versions yet")
            return int(row[0])
        if "@" in ref:
            scene, sel = ref.split("@", 1)
            if not scene:  # "@latest", "@tag": the database's only scene
                scenes = self.scenes()
                if len(scenes) != 1:
                    raise self._not_found(ref, f"'@{sel}' names no scene, which is allowed only in a database of "
                                               f"one scene; this one has {len(scenes)}: say which, e.g. "
                                               f"{(scenes or ['scene'])[0]}@{sel}")
                scene = scenes[0]
            if not one("SELECT 1 FROM scenes WHERE name = ?", [scene]):
                raise self._not_found(ref, f"there is no scene {scene!r}")
            if sel == "latest":
                row = one("SELECT MAX(id) FROM versions WHERE scene = ?", [scene])
            elif _is_id(sel):
                row = one("SELECT id FROM versions WHERE scene = ? AND id = ?", [scene, int(sel)]) if int(sel) <= _MAX_ID else None
            else:
                row = one("SELECT version FROM tags WHERE scene = ? AND name = ?", [scene, sel])
            if not row or row[0] is None:
                raise self._not_found(ref, f"scene {scene!r} has no version or tag {sel!r}")
            return int(row[0])
        rows = self.conn.execute("SELECT scene, version FROM tags WHERE name = ? ORDER BY scene", [ref]).fetchall()
        if len(rows) > 1:
            raise self._not_found(ref, f"tag {ref!r} exists in scenes {', '.join(r[0] for r in rows)}; "
                                       f"say which, e.g. {rows[0][0]}@{ref}")
        if not rows:
            raise self._not_found(ref, "no version, tag or scene@... by that name")
        return int(rows[0][1])

    def resolve(self, ref: Any) -> Version:
        """The `Version` a ref names; `RefNotFound` listing what exists otherwise."""
        with self._read():
            vid = self._resolve_id(ref)
            return self._version(self._rows("SELECT * FROM versions WHERE id = ?", [vid])[0])

    # -- arrays --------------------------------------------------------------------------------------
    def _put(self, table: str, version: int, keys: Mapping[str, str], name: str, value: Any) -> None:
        if isinstance(value, np.ndarray):
            arr = np.ascontiguousarray(value, dtype=_le(value.dtype.str))
            dtype, shape = arr.dtype.str, list(arr.shape)
            data = memoryview(arr.reshape(-1)).cast("B") if arr.size else b""
        else:
            dtype, shape = "json", []
            data = value.encode("utf-8")
        cols = ["version", *keys, "name", "chunk", "dtype", "shape", "data"]
        sql = f"INSERT INTO {table} ({', '.join(cols)}) VALUES ({', '.join('?' * len(cols))})"
        n = max(1, -(-len(data) // CHUNK_BYTES))
        self.conn.executemany(sql, ([version, *keys.values(), name, k, dtype, json.dumps(shape),
                                     data[k * CHUNK_BYTES:(k + 1) * CHUNK_BYTES]] for k in range(n)))

    def _get(self, table: str, version: int, keys: Mapping[str, str] | None = None,
             names: list[str] | None = None) -> dict[str, Any]:
        where = ["version = ?"] + [f"{k} = ?" for k in (keys or {})]
        args: list = [version, *(keys or {}).values()]
        if names is not None:
            where.append(f"name IN ({', '.join('?' * len(names))})")
            args += names
        rows = self.conn.execute(
            f"SELECT name, dtype, shape, data FROM {table} WHERE {' AND '.join(where)} ORDER BY name, chunk", args
        )
        parts: dict[str, list] = {}
        for name, dtype, shape, data in rows:
            parts.setdefault(name, [dtype, shape, []])[2].append(data)
        out = {}
        for name, (dtype, shape, chunks) in parts.items():
            raw = chunks[0] if len(chunks) == 1 else b"".join(chunks)
            try:
                if dtype == "json":
                    out[name] = json.loads(raw.decode("utf-8"))
                else:
                    out[name] = np.frombuffer(raw, dtype=_le(dtype)).reshape(json.loads(shape))
            except (TypeError, ValueError) as exc:
                raise self._damaged(f"{table} {name!r} of version {version}", exc) from None
        return out

    # -- commit --------------------------------------------------------------------------------------
    def commit(self, scene: str, graph: SceneGraph, message: str = "", params: Mapping[str, Any] | None = None,
               parent: Any = None, *, index_params: IndexParams = IndexParams(), build_index: str = "auto",
               quiet: bool = True) -> Version:
        """Store `graph` as a new version of `scene` (created if new) and return it.

        parent: a ref; None = the scene's latest version (none for its first). build_index: when the
        version's vector indexes are built — ``"now"``: before the write (approximate ones, above
        ``index_params.exact_threshold`` nodes, take seconds to minutes; a rich status shows on stderr
        unless `quiet`); ``"auto"`` (default): exact ones now (they cost nothing), approximate ones
        by the first `index` call, which stores them (so a commit stays fast and versions that are never
        queried cost nothing); ``"lazy"``: all by the first `index` call. Everything is written in one
        transaction.
        """
        if build_index not in ("auto", "now", "lazy"):
            raise StoreError(f"build_index must be 'auto', 'now' or 'lazy', got {build_index!r}")
        check_name(scene, "scene name")
        if not isinstance(graph, SceneGraph):
            raise StoreError(f"commit needs a SceneGraph, got {type(graph).__name__}")
        if not isinstance(message, str):
            raise StoreError(f"the message must be a string, got {type(message).__name__}")
        params_json = _json(dict(params or {}), "params")
        t = graph.table
        text = self._text_columns(graph)
        dims = dict(graph.embedding_dims)
        self._check_models(dims)
        indexes = self._build_indexes(graph, index_params, quiet, build_index)
        stats = _json(graph.stats(), "stats")
        with self._write():
            self._check_models(dims)
            parent_id = self._parent_for(scene, parent)
            now = _now()
            self.conn.execute("INSERT OR IGNORE INTO scenes (name, created) VALUES (?, ?)", [scene, now])
            for model, dim in dims.items():
                self.conn.execute("INSERT OR IGNORE INTO models (id, dim) VALUES (?, ?)", [model, dim])
            cur = self.conn.execute(
                "INSERT INTO versions (scene, parent, created, message, params, stats, models, attrs, n_nodes) "
                "VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)",
                [scene, parent_id, now, message, params_json, stats, _json(dims, "embedding dims"),
                 text["graph_attrs"], len(graph)],
            )
            vid = int(cur.lastrowid)
            for name in ("ids", "level", "parent", "centroid", "radius", "bbox_min", "bbox_max", "n_gaussians", "score"):
                self._put("nodes", vid, {}, name, np.asarray(getattr(t, name)))
            for name in ("label", "caption", "attrs"):
                self._put("nodes", vid, {}, name, text[name])
            self._put("members", vid, {}, "offsets", np.asarray(t.member_offsets, np.int64))
            self._put("members", vid, {}, "ids", np.asarray(t.members, np.uint32))
            if (np.asarray(t.member_confidence) < 1).any():
                self._put("members", vid, {}, "confidence", np.asarray(t.member_confidence, np.float32))
            self._put("best_views", vid, {}, "offsets", np.asarray(t.view_offsets, np.int64))
            self._put("best_views", vid, {}, "view", np.asarray(t.view_ids, np.int64))
            self._put("best_views", vid, {}, "score", np.asarray(t.view_scores, np.float64))
            self._put("best_views", vid, {}, "name", text["view_names"])
            self._put("edges", vid, {"kind": "adj"}, "pairs", graph.adjacency().astype(np.int64))
            rel_ids, rel_types = graph.relations()
            if len(rel_types):
                self._put("edges", vid, {"kind": "rel"}, "pairs", rel_ids.astype(np.int64))
                self._put("edges", vid, {"kind": "rel"}, "types", json.dumps(list(rel_types)))
            for kind, attrs_json in text["edge_attrs"].items():
                self._put("edges", vid, {"kind": kind}, "attrs", attrs_json)
            for model, (ids, mat) in t.embeddings.items():
                self._put("embeddings", vid, {"model": model}, "ids", np.asarray(ids, np.int64))
                self._put("embeddings", vid, {"model": model}, "vectors", np.asarray(mat, np.float32))
            for model in t.embeddings:
                if model in indexes:
                    self._put_index(vid, model, indexes[model])
                else:
                    self._put_deferred_index(vid, model, index_params)
            version = self._version(self._rows("SELECT * FROM versions WHERE id = ?", [vid])[0])
        return version

    @staticmethod
    def _text_columns(graph: SceneGraph) -> dict[str, Any]:
        """The JSON-encoded columns; names the node or edge whose attributes cannot be encoded."""
        t = graph.table
        out: dict[str, Any] = {}
        try:
            out["attrs"] = json.dumps(list(t.attrs), allow_nan=False, ensure_ascii=False, sort_keys=True)
            round_trip = json.loads(out["attrs"]) == list(t.attrs)
        except (TypeError, ValueError):
            round_trip = False
        if not round_trip:
            for nid, a in zip(t.ids, t.attrs):
                try:
                    ok = json.loads(json.dumps(a, allow_nan=False, sort_keys=True)) == a
                except (TypeError, ValueError):
                    ok = False
                if not ok:
                    raise GraphValidationError(
                        f"node {int(nid)}: attrs must be JSON data that reads back the same (string keys, lists "
                        f"not tuples, no NaN), got {a!r}"
                    )
        out["label"] = json.dumps(list(t.label), ensure_ascii=False)
        out["caption"] = json.dumps(list(t.caption), ensure_ascii=False)
        out["view_names"] = json.dumps(list(t.view_names), ensure_ascii=False)
        by_kind: dict[str, list] = {}
        for src, dst, kind in sorted(graph.edge_attributes):
            by_kind.setdefault(kind, []).append([src, dst, dict(graph.edge_attrs(src, dst, kind))])
        try:
            out["edge_attrs"] = {k: json.dumps(v, allow_nan=False, ensure_ascii=False, sort_keys=True)
                                 for k, v in by_kind.items()}
        except (TypeError, ValueError) as exc:
            raise GraphValidationError(f"edge attributes must be JSON-serialisable ({exc})") from None
        try:
            out["graph_attrs"] = json.dumps(dict(graph.attrs), allow_nan=False, ensure_ascii=False, sort_keys=True)
        except (TypeError, ValueError) as exc:
            raise GraphValidationError(f"graph attrs must be JSON-serialisable ({exc})") from None
        return out

    def _check_models(self, dims: Mapping[str, int]) -> None:
        known = dict(self.conn.execute("SELECT id, dim FROM models").fetchall())
        for model, dim in dims.items():
            if model in known and known[model] != dim:
                raise DimensionMismatch(
                    f"embedding model {model!r} has {dim} dimensions in this graph, but {known[model]} in {self.path}: "
                    "one model id names one embedding space; use another model id"
                )

    def _parent_for(self, scene: str, parent: Any) -> int | None:
        if parent is None:
            row = self.conn.execute("SELECT MAX(id) FROM versions WHERE scene = ?", [scene]).fetchone()
            return None if row[0] is None else int(row[0])
        pid = self._resolve_id(parent)
        owner = self.conn.execute("SELECT scene FROM versions WHERE id = ?", [pid]).fetchone()[0]
        if owner != scene:
            raise StoreError(f"parent version {pid} belongs to scene {owner!r}, not {scene!r}")
        return pid

    def _build_indexes(self, graph: SceneGraph, params: IndexParams, quiet: bool, when: str) -> dict[str, NodeIndex]:
        """The indexes to store with a new version now (see `commit`'s build_index)."""
        out = {}
        for model in graph.table.embeddings:
            ids, mat = graph.embedding_matrix(model)
            if when == "now" or (when == "auto" and params.kind_for(len(ids)) == "flat"):
                out[model] = self._index_blob(ids, mat, graph.level_of(ids), params, quiet, model)
        return out

    def _put_deferred_index(self, vid: int, model: str, params: IndexParams) -> None:
        """A placeholder row: the index of (vid, model) is built by the first `index` call."""
        self.conn.execute(
            "INSERT INTO indexes (version, model, kind, params, checksum, nbytes, chunk, data) "
            "VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
            [vid, model, _DEFERRED, json.dumps(dataclasses.asdict(params)), NodeIndex.checksum(b""), 0, 0, b""],
        )

    @staticmethod
    def _index_blob(ids, vectors, levels, params: IndexParams, quiet: bool, model: str) -> NodeIndex:
        if params.kind_for(len(ids)) == "ivf" and not quiet:
            from rich.console import Console

            with Console(stderr=True).status(f"building the IVF index of {len(ids)} {model!r} embeddings"):
                return NodeIndex(ids, vectors, levels, params)
        return NodeIndex(ids, vectors, levels, params)

    def _put_index(self, vid: int, model: str, index: NodeIndex) -> None:
        blob = index.to_bytes()
        self.conn.execute("DELETE FROM indexes WHERE version = ? AND model = ?", [vid, model])
        n = max(1, -(-len(blob) // CHUNK_BYTES))
        row = [vid, model, index.kind, json.dumps(dataclasses.asdict(index.params)), NodeIndex.checksum(blob), len(blob)]
        self.conn.executemany(
            "INSERT INTO indexes (version, model, kind, params, checksum, nbytes, chunk, data) "
            "VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
            ([*row, k, blob[k * CHUNK_BYTES:(k + 1) * CHUNK_BYTES]] for k in range(n)),
        )

    # -- checkout ------------------------------------------------------------------------------------
    def checkout(self, ref: Any) -> SceneGraph:
        """The `SceneGraph` of a version (validated on the way in)."""
        with self._read():
            vid = self._resolve_id(ref)
            row = self._rows("SELECT models, attrs FROM versions WHERE id = ?", [vid])[0]
            nodes = self._get("nodes", vid)
            members = self._get("members", vid)
            views = self._get("best_views", vid)
            edges = {kind: self._get("edges", vid, {"kind": kind}) for kind in ("hier", "adj", "rel")}
            models = json.loads(row["models"])
            embeddings = {}
            for (model,) in self.conn.execute("SELECT DISTINCT model FROM embeddings WHERE version = ? ORDER BY model", [vid]):
                e = self._get("embeddings", vid, {"model": model})
                embeddings[model] = (e["ids"], e["vectors"])
        table = NodeTable(
            ids=nodes["ids"], level=nodes["level"], parent=nodes["parent"], centroid=nodes["centroid"],
            radius=nodes["radius"], bbox_min=nodes["bbox_min"], bbox_max=nodes["bbox_max"],
            n_gaussians=nodes["n_gaussians"], member_offsets=members["offsets"], members=members["ids"],
            member_confidence=members.get("confidence"),
            embeddings=embeddings, view_offsets=views["offsets"], view_ids=views["view"],
            view_scores=views["score"], view_names=views["name"], label=nodes["label"], caption=nodes["caption"],
            score=nodes["score"], attrs=nodes["attrs"],
        )
        edge_attrs = {(int(s), int(d), kind): a for kind, e in edges.items() for s, d, a in e.get("attrs", [])}
        adj = edges["adj"].get("pairs", np.zeros((0, 2), np.int64))
        rel = (edges["rel"].get("pairs", np.zeros((0, 2), np.int64)).reshape(-1, 2), edges["rel"].get("types", []))
        try:
            return SceneGraph.from_table(table, adj.reshape(-1, 2), edge_attrs=edge_attrs, embedding_dims=models,
                                         attrs=json.loads(row["attrs"]), rel=rel)
        except GraphValidationError as exc:
            raise StoreError(f"version {vid} in {self.path} is damaged: {exc}") from None

    # -- tags, diff, delete, vacuum ------------------------------------------------------------------
    def tag(self, ref: Any, name: str) -> Version:
        """Name a version; `TagExists` if the scene already has a tag `name`."""
        check_name(name, "tag name")
        with self._write():
            vid = self._resolve_id(ref)
            scene = self.conn.execute("SELECT scene FROM versions WHERE id = ?", [vid]).fetchone()[0]
            existing = self.conn.execute("SELECT version FROM tags WHERE scene = ? AND name = ?", [scene, name]).fetchone()
            if existing:
                raise TagExists(f"scene {scene!r} already has a tag {name!r} (on version {existing[0]}): "
                                "choose another name")
            self.conn.execute("INSERT INTO tags (scene, name, version, created) VALUES (?, ?, ?, ?)",
                              [scene, name, vid, _now()])
            return self._version(self._rows("SELECT * FROM versions WHERE id = ?", [vid])[0])

    def diff(self, a: Any, b: Any, threshold: float = 0.5) -> GraphDiff:
        """Nodes and edges added / removed / changed from version `a` to `b` (see `lego_graph.diff`)."""
        va, vb = self.resolve(a), self.resolve(b)
        d = diff_graphs(self.checkout(va.id), self.checkout(vb.id), threshold)
        d.a, d.b = va.id, vb.id
        return d

    def delete(self, ref: Any, reparent: bool = False) -> Deleted:
        """Delete a version and its data. Refused with `VersionInUse` while other versions name it as
        parent, unless `reparent` (they then get its parent). Its tags go with it."""
        with self._write():
            vid = self._resolve_id(ref)
            version = self._version(self._rows("SELECT * FROM versions WHERE id = ?", [vid])[0])
            children = tuple(r[0] for r in self.conn.execute("SELECT id FROM versions WHERE parent = ? ORDER BY id", [vid]))
            if children and not reparent:
                raise VersionInUse(
                    f"version {vid} is the parent of version(s) {', '.join(map(str, children))}: delete those first, "
                    "or re-parent them onto its parent (delete --reparent)"
                )
            self.conn.execute("UPDATE versions SET parent = ? WHERE parent = ?", [version.parent, vid])
            for table in (*_ARRAY_TABLES, "indexes", "tags"):
                self.conn.execute(f"DELETE FROM {table} WHERE version = ?", [vid])
            self.conn.execute("DELETE FROM versions WHERE id = ?", [vid])
            if not self.conn.execute("SELECT 1 FROM versions WHERE scene = ?", [version.scene]).fetchone():
                self.conn.execute("DELETE FROM scenes WHERE name = ?", [version.scene])
        return Deleted(version=version, reparented=children, tags=version.tags)

    def vacuum(self) -> dict[str, int]:
        """Reclaim the space of deleted versions: ``{"before": bytes, "after": bytes}``."""
        def size() -> int:
            return sum(q.stat().st_size for q in (self.path, Path(f"{self.path}-wal")) if q.exists())

        before = size()
        with _storage_errors(self.path):
            self.conn.execute("PRAGMA wal_checkpoint(TRUNCATE)")
            self.conn.execute("VACUUM")
            self.conn.execute("PRAGMA wal_checkpoint(TRUNCATE)")
        return {"before": before, "after": size()}

    def integrity_check(self) -> list[str]:
        """SQLite's ``PRAGMA integrity_check``: ``["ok"]`` for a sound file."""
        return [r[0] for r in self.conn.execute("PRAGMA integrity_check")]

    # -- indexes -------------------------------------------------------------------------------------
    def index(self, ref: Any, model_id: str | None = None, *, params: IndexParams | None = None,
              graph: SceneGraph | None = None, quiet: bool = True) -> NodeIndex:
        """The `NodeIndex` of a version's `model_id` embeddings (the only model when None).

        Loads the stored index and verifies its checksum; when it is missing, corrupt or does not fit
        the embeddings, warns and rebuilds it from the embeddings (with `params`, or those it was stored
        with, or the defaults). A writable store stores the rebuilt index; a read-only one (``open(...,
        readonly=True)``) keeps it in memory and writes nothing (`repair` stores it).
        `graph`: the version's graph when already checked out, so its embeddings are not read again.
        An index whose build `commit` deferred is built here without a warning (stored when writable;
        a read-only store warns when it is an approximate one, which costs seconds to build each time);
        a rich status shows on stderr while an approximate one builds unless `quiet`.
        """
        with self._read():
            version = self.resolve(ref)
            if model_id is None:
                if len(version.models) != 1:
                    raise IndexError_(f"version {version.id} has embeddings of {self._list(sorted(version.models))}: "
                                      "say which model")
                model_id = next(iter(version.models))
            if model_id not in version.models:
                raise IndexError_(f"version {version.id} has no embeddings of model {model_id!r}; "
                                  f"it has: {self._list(sorted(version.models))}")
            state = self._stored_index(version, model_id, graph)
        stored, problem, deferred = state["stored"], state["problem"], state["deferred"]
        if stored is not None and (params is None or stored.params == params):
            return stored
        where = f"the index of version {version.id}, model {model_id!r}"
        if stored is None and not deferred and len(state["ids"]):  # an index of no embeddings is rebuilt silently
            warnings.warn(f"{where} {problem}: rebuilding it from the embeddings"
                          + (f" in memory (`lego-query repair {self.path}` stores it)" if self.readonly else ""),
                          stacklevel=2)
        index = self._rebuild(state, params, quiet, model_id)
        if self.readonly:
            if deferred and index.kind != "flat":
                warnings.warn(f"{where} was not built at commit: built in memory for this read; "
                              f"`lego-query repair {self.path}` stores it", stacklevel=2)
            return index
        try:
            with self._write():
                self._put_index(version.id, model_id, index)
        except StoreError as exc:
            warnings.warn(f"{where} was rebuilt but cannot be stored ({exc})", stacklevel=2)
        return index

    def _stored_index(self, version: Version, model_id: str, graph: SceneGraph | None) -> dict[str, Any]:
        """The stored index of (version, model) if sound, else why not; with the embeddings it indexes.
        Runs inside a read transaction."""
        if graph is None:
            e = self._get("embeddings", version.id, {"model": model_id})
            nodes = self._get("nodes", version.id, names=["ids", "level"])
        rows = self.conn.execute("SELECT checksum, nbytes, data, params, kind FROM indexes WHERE version = ? AND model = ? "
                                 "ORDER BY chunk", [version.id, model_id]).fetchall()
        if graph is not None:
            if len(graph) != version.stats.get("n_nodes") or dict(graph.embedding_dims) != dict(version.models):
                raise IndexError_(f"the graph given is not version {version.id} ({len(graph)} nodes, "
                                  f"the version has {version.stats.get('n_nodes')}): pass its checkout")
            ids, vectors = graph.embedding_matrix(model_id)
            levels = graph.level_of(ids)
        else:
            ids = e.get("ids", np.zeros(0, np.int64))
            dim = version.models[model_id]
            vectors = e.get("vectors", np.zeros((0, dim), np.float32))  # none: a version without embeddings
            if vectors.shape != (len(ids), dim):
                raise self._damaged(f"embeddings {model_id!r} of version {version.id}",
                                    ValueError(f"{vectors.shape} vectors for {len(ids)} nodes of {dim} dimensions"))
            levels = nodes["level"][np.searchsorted(nodes["ids"], ids)] if len(ids) else np.zeros(0, np.int64)
        stored, problem = None, "is missing"
        deferred = bool(rows) and rows[0][4] == _DEFERRED
        if rows and not deferred:
            blob = b"".join(r[2] for r in rows)
            if NodeIndex.checksum(blob) != rows[0][0] or len(blob) != rows[0][1]:
                problem = "is corrupt (checksum mismatch)"
            else:
                try:
                    stored = NodeIndex.from_bytes(blob, vectors)
                except IndexError_ as exc:
                    problem = f"is unreadable ({exc})"
                else:
                    if not (np.array_equal(stored.ids, ids) and np.array_equal(stored.levels, levels)):
                        stored, problem = None, "does not match the embeddings"
        return {"stored": stored, "problem": problem, "deferred": deferred, "ids": ids, "vectors": vectors,
                "levels": levels, "params": rows[0][3] if rows else None}

    def _rebuild(self, state: Mapping[str, Any], params: IndexParams | None, quiet: bool, model_id: str) -> NodeIndex:
        if params is None:
            params = _index_params(state["params"]) if state["params"] is not None else IndexParams()
        return self._index_blob(state["ids"], state["vectors"], state["levels"], params, quiet, model_id)

    def repair(self, quiet: bool = True) -> dict[str, Any]:
        """Check the file and store every index that is missing, corrupt, stale or not built yet.

        ``{"integrity": "ok", "rebuilt": [{"version", "model", "problem"}, ...]}``. A file whose pages
        fail ``PRAGMA integrity_check`` cannot be repaired here: `NotADatabase` says what to do.
        """
        if self.readonly:
            raise StoreError(f"{self.path} was opened read-only: open it writable to repair it")
        with _storage_errors(self.path):
            problems = self.integrity_check()
        if problems != ["ok"]:
            raise _damaged_file(self.path, f"PRAGMA integrity_check: {'; '.join(problems[:3])}")
        rebuilt = []
        for version in self.versions():
            for model_id in sorted(version.models):
                with self._read():
                    state = self._stored_index(version, model_id, None)
                if state["stored"] is not None:
                    continue
                index = self._rebuild(state, None, quiet, model_id)
                with self._write():
                    self._put_index(version.id, model_id, index)
                rebuilt.append({"version": version.id, "model": model_id,
                                "problem": "was not built yet" if state["deferred"] else state["problem"]})
        return {"integrity": "ok", "rebuilt": rebuilt}


_DEFERRED = "deferred"  # `indexes.kind` of a placeholder row: built by the first `Store.index` call


def _index_params(text: str) -> IndexParams:
    """The parameters recorded beside a stored index (the defaults when unreadable)."""
    try:
        return IndexParams(**json.loads(text))
    except (TypeError, ValueError, IndexError_):
        return IndexParams()


def open(path: str | Path, create: bool = False, readonly: bool = False) -> Store:  # noqa: A001 - sqlite-utils style
    """Open the database at `path`; with ``create=True`` make it (and its schema) if it does not exist;
    with ``readonly=True`` open it so that nothing of it is written (reads, queries, exports): a bad
    index is then rebuilt in memory with a warning and `Store.repair` is where it gets stored.

    Raises `DatabaseNotFound` (no file; nothing is created unless `create`), `NotADatabase`
    (not SQLite, or SQLite but not lego_graph), `SchemaTooNew` (written by a newer lego_graph).
    """
    return Store(path, create=create, readonly=readonly)
