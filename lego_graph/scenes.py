"""Many scenes in one database: their sizes, and one query answered across all of them.

`query_scenes` answers a query on the latest version of every scene (or of the scenes named) with
`lego_graph.query.query` and ranks the scenes by the score of their best answer. Flat scores are
cosines between the query's and the nodes' embeddings and chain scores sums of such cosines along
the same parsed chain, so with the same embedding model they compare across scenes. A scene whose
answer is a no-match (`QueryResult.no_match`: nothing in it matches the query better than the
canonical phrases, or no path follows the chain's relations) ranks after every scene with a match.
Scenes whose latest version holds no embeddings of the model are left out and named in `skipped`,
with why.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable

__all__ = ["SceneAnswer", "CrossSceneResult", "scene_summaries", "query_scenes"]


@dataclass(frozen=True)
class SceneAnswer:
    """One scene's answer: the query result on its latest version."""

    scene: str
    version: int
    result: Any  # lego_graph.query.QueryResult

    @property
    def matched(self) -> bool:
        return bool(self.result.results) and not self.result.no_match

    @property
    def score(self) -> float | None:
        return float(self.result.results[0].score) if self.result.results else None

    def to_json(self) -> dict[str, Any]:
        return {"scene": self.scene, "version": self.version, "matched": self.matched, **self.result.to_json()}


@dataclass(frozen=True)
class CrossSceneResult:
    """A query's answers across scenes: the scenes with a match first, best-scored answer first."""

    query: str
    model_id: str | None
    answers: tuple[SceneAnswer, ...]
    skipped: dict[str, str] = field(default_factory=dict)  # scene -> why it was not searched

    def to_json(self) -> dict[str, Any]:
        return {"query": self.query, "model": self.model_id, "answers": [a.to_json() for a in self.answers],
                "skipped": dict(self.skipped)}


def scene_summaries(st) -> list[dict[str, Any]]:
    """One row per scene of the store `st`, by name: its number of versions, its latest version and that
    version's size (nodes, nodes per level, hier and adj edges) and embedding models."""
    rows: dict[str, dict[str, Any]] = {}
    for v in st.versions():  # oldest first: the last one seen of a scene is its latest
        row = rows.setdefault(v.scene, {"scene": v.scene, "versions": 0})
        stats = dict(v.stats)
        row.update(versions=row["versions"] + 1, latest=v.id, created=v.created, nodes=stats.get("n_nodes"),
                   levels=stats.get("levels", {}), edges=stats.get("n_edges", {}), models=dict(v.models))
    return [rows[name] for name in sorted(rows)]


def _checkout(st) -> Callable:
    def load(version, model_id: str):
        graph = st.checkout(version.id)
        return graph, st.index(version.id, model_id, graph=graph)
    return load


def query_scenes(st, text: str, *, scenes: list[str] | None = None, model_id: str | None = None,
                 load: Callable | None = None, **options: Any) -> CrossSceneResult:
    """Answer `text` on the latest version of each scene of the store `st` (all, or `scenes`), best
    scene first (module docstring). `model_id`: the embedding model (default: the only one the
    versions hold; several need a choice). `load(version, model_id) -> (graph, index)` checks a
    version out (default: from `st`; the query service passes its cache). `options` go to
    `lego_graph.query.query` (mode, parser, beam, levels, ratio, top, descend, ...)."""
    from lego_graph.errors import QueryError, RefNotFound
    from lego_graph.query import query

    known = st.scenes()
    for name in scenes or ():
        if name not in known:
            raise RefNotFound(f"no scene {name!r} in {st.path}; scenes: {', '.join(known) or 'none'}")
    latest = [st.resolve(f"{name}@latest") for name in (scenes or known)]
    if not latest:
        raise RefNotFound(f"{st.path} has no scenes yet: nothing to search")
    if model_id is None:
        models = sorted({m for v in latest for m in v.models})
        if len(models) > 1:
            raise QueryError(f"the scenes hold embeddings of several models ({', '.join(models)}): say which")
        model_id = models[0] if models else None
    load = load or _checkout(st)
    answers, skipped = [], {}
    for version in latest:
        if model_id not in version.models:
            skipped[version.scene] = f"version {version.id} holds no {model_id or 'node'} embeddings"
            continue
        graph, index = load(version, model_id)
        answers.append(SceneAnswer(version.scene, version.id,
                                   query(graph, text, model_id=model_id, index=index, **options)))
    answers.sort(key=lambda a: (not a.matched, a.score is None, -(a.score or 0.0), a.scene))
    return CrossSceneResult(text, model_id, tuple(answers), skipped)
