"""The operations of the query service over one database, shared by the HTTP routes and MCP tools.

Every method takes plain values (a ref, a node id, query options) and returns JSON data (dicts,
lists, numbers, strings); every refusal is a `LegoGraphError` whose message says what was wrong.
A ref of None means ``latest`` (with a database of one scene, that scene's newest version).

Caching: the graph of a version, its FAISS indexes and the parsers are loaded once and kept (the
`cache` most recently used versions); text encoders are cached by `lego_graph.encoders` for the
process. Versions are immutable, so a cached graph never goes stale; refs are resolved against the
database on every call (each read is its own transaction), so a version committed while the server
runs is seen at once. Each thread has its own read-only connection (nothing of the database is ever
written), opened on its first call, so requests in several threads never share one.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

from lego_graph import store
from lego_graph.encoders import resolve_text_encoder
from lego_graph.errors import NodeNotFound, QueryError
from lego_graph.export import node_detail
from lego_graph.index import NodeIndex
from lego_graph.model import EDGE_KINDS, SceneGraph
from lego_graph.parsers import get_parser
from lego_graph.query import default_model, query
from lego_graph.scenes import query_scenes, scene_summaries
from lego_graph.serve.render import plan_svg
from lego_graph.settings import QuerySettings
from lego_graph.store import Version
from lego_graph.summary import summary

__all__ = ["GraphService", "DEFAULT_CACHE"]

DEFAULT_CACHE = 4  # versions kept checked out


@dataclass
class _Loaded:
    version: Version
    graph: SceneGraph
    indexes: dict[str, NodeIndex] = field(default_factory=dict)
    lock: threading.Lock = field(default_factory=threading.Lock)


def _ref(ref: str | int | None) -> str | int:
    return "latest" if ref is None or (isinstance(ref, str) and not ref.strip()) else ref


class GraphService:
    """Scenes, versions, graphs and queries of the database at `db` (module docstring)."""

    def __init__(self, db: str | Path, *, cache: int = DEFAULT_CACHE) -> None:
        if cache < 1:
            raise QueryError(f"the version cache must hold at least 1 version, got {cache}")
        self.db = Path(db)
        self.cache = cache
        self._loaded: OrderedDict[int, _Loaded] = OrderedDict()
        self._lock = threading.Lock()
        self._parsers: dict[str, Any] = {}
        self._local = threading.local()
        self._open()  # fail now on a missing or foreign file

    def _open(self) -> store.Store:
        """This thread's read-only connection (opened once per thread: opening checks the schema)."""
        database = getattr(self._local, "store", None)
        if database is None:
            database = self._local.store = store.open(self.db, readonly=True)
        return database

    def _resolve(self, ref: str | int | None) -> Version:
        return self._open().resolve(_ref(ref))

    def _load(self, ref: str | int | None) -> _Loaded:
        version = self._resolve(ref)
        with self._lock:
            loaded = self._loaded.get(version.id)
            if loaded is not None:
                self._loaded.move_to_end(version.id)
                return loaded
        graph = self._open().checkout(version.id)
        with self._lock:
            loaded = self._loaded.setdefault(version.id, _Loaded(version, graph))
            self._loaded.move_to_end(version.id)
            while len(self._loaded) > self.cache:
                self._loaded.popitem(last=False)
        return loaded

    def _index(self, loaded: _Loaded, model_id: str) -> NodeIndex:
        with loaded.lock:
            if model_id not in loaded.indexes:
                loaded.indexes[model_id] = self._open().index(loaded.version.id, model_id, graph=loaded.graph)
            return loaded.indexes[model_id]

    def _parser(self, name: str):
        with self._lock:
            if name not in self._parsers:
                self._parsers[name] = get_parser(name)
            return self._parsers[name]

    @staticmethod
    def _where(version: Version) -> dict[str, Any]:
        return {"id": version.id, "scene": version.scene}

    # -- operations ----------------------------------------------------------------------------------
    def warm(self, ref: str | int | None = None) -> dict[str, Any]:
        """Check out `ref`, load its index and text encoder (one sentence encoded): the first query is
        then as fast as the others. Returns what was loaded."""
        loaded = self._load(ref)
        models = sorted(loaded.graph.embedding_dims)
        for model_id in models:
            self._index(loaded, model_id)
            resolve_text_encoder(model_id, dim=loaded.graph.embedding_dims[model_id]).encode(["a mug"])
        return {"version": self._where(loaded.version), "nodes": len(loaded.graph), "models": models}

    def scenes(self) -> list[dict[str, Any]]:
        """Each scene with its number of versions, its newest version and that version's size
        (`lego_graph.scenes.scene_summaries`)."""
        return scene_summaries(self._open())

    def versions(self, scene: str | None = None) -> list[dict[str, Any]]:
        """Every version (of `scene`), oldest first."""
        return [v.to_dict() for v in self._open().versions(scene)]

    def describe(self, ref: str | int | None = None) -> dict[str, Any]:
        """A version's metadata and its graph's statistics (nodes per level, edges, models)."""
        loaded = self._load(ref)
        return {**loaded.version.to_dict(), "graph": loaded.graph.stats()}

    def query(self, text: str, ref: str | int | None = None, *, flat: bool = False, parser: str = "rules",
              beam: int = QuerySettings.beam, levels: Sequence[int] | None = None, top: int | None = None,
              descend: int = QuerySettings.descend, ratio: float = QuerySettings.ratio, model: str | None = None,
              all_scenes: bool = False) -> dict[str, Any]:
        """Answer `text` on a version: what `lego_graph.query.query` returns (its ``to_json()``),
        with the version it ran on. `all_scenes`: on every scene's latest version instead (no `ref`),
        the scenes ranked by their best answer (`lego_graph.scenes.query_scenes`)."""
        options = dict(mode="flat" if flat else "auto", parser=None if flat else self._parser(parser), beam=beam,
                       descend=descend, levels=None if levels is None else list(levels), ratio=ratio, top=top)
        if all_scenes:
            if ref is not None and str(ref).strip():
                raise QueryError("all_scenes searches every scene's latest version: leave out ref")

            def load(version: Version, model_id: str):
                loaded = self._load(version.id)
                return loaded.graph, self._index(loaded, model_id)

            return query_scenes(self._open(), text, model_id=model, load=load, **options).to_json()
        loaded = self._load(ref)
        model_id = model or default_model(loaded.graph)
        index = self._index(loaded, model_id)
        result = query(loaded.graph, text, model_id=model_id, index=index, **options)
        return {"version": self._where(loaded.version), **result.to_json()}

    def node(self, node_id: int, ref: str | int | None = None) -> dict[str, Any]:
        """One node: its record in the export format, its adjacent nodes, ancestors and models."""
        loaded = self._load(ref)
        return {"version": self._where(loaded.version), "node": node_detail(loaded.graph, node_id, f"version {loaded.version.id}")}

    def neighbours(self, node_id: int, ref: str | int | None = None, kind: str | None = None) -> dict[str, Any]:
        """The nodes joined to `node_id` by an edge of `kind` (every kind when None)."""
        loaded = self._load(ref)
        graph = loaded.graph
        if kind is not None and kind not in EDGE_KINDS:
            raise QueryError(f"edge kind must be one of {', '.join(EDGE_KINDS)}, got {kind!r}")
        if node_id not in graph:
            raise NodeNotFound(f"version {loaded.version.id} has no node {node_id} ({len(graph)} nodes)")
        out = []
        for k in (kind,) if kind is not None else EDGE_KINDS:
            for nb in graph.neighbours(node_id, k):
                n = graph.node(nb)
                out.append({"node": nb, "kind": k, "level": n.level, "label": n.label})
        return {"version": self._where(loaded.version), "node": node_id, "neighbours": out}

    def subgraph(self, ref: str | int | None = None, *, around: int | None = None, hops: int = 1,
                 level: int | None = None, max_tokens: int | None = None) -> dict[str, Any]:
        """The compact summary (`lego_graph.summary`) of a version or of a node's neighbourhood."""
        loaded = self._load(ref)
        return summary(loaded.graph, scene=loaded.version.scene, version=loaded.version.id, max_tokens=max_tokens,
                       level=level, around=around, hops=hops)

    def render(self, ref: str | int | None = None, *, nodes: Sequence[int] | None = None,
               text: str | None = None, level: int | None = None) -> str:
        """An SVG plan view of a version (`render.plan_svg`) highlighting `nodes`, or the answer and
        path nodes of the query `text`."""
        loaded = self._load(ref)
        highlight = list(nodes or [])
        title = f"{loaded.version.scene}@{loaded.version.id}"
        if text is not None:
            answer = self.query(text, loaded.version.id)
            highlight += [s["node"] for hit in answer["results"][:1] for s in hit["path"]]
            title += f": {text}"
        return plan_svg(loaded.graph, highlight, level=level, title=title)
