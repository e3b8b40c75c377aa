"""The chain a query parses into, the `QueryParser` protocol, and the parser registry (Supp A.3).

A query such as "Find the handle of the pitcher beside the rolling pin" is parsed into a
coarse-to-fine `Chain`: objects ``O = (o_1, ..., o_T)`` and relations ``R = (r_1, ..., r_{T-1})`` with
``r_t`` in {hier, adj} joining ``o_t`` to ``o_{t+1}`` (here ``O = [rolling pin, pitcher, handle]``,
``R = [adj, hier]``). The last object ``o_T`` is the target: beam search returns the node matched to it.

Beyond the paper, each relation may carry a directed **type** (`RELATION_TYPES`): ``on``, ``above``,
``under``, ``beside`` (kind adj) or ``inside`` (kind hier); type t of relation r_t reads "o_{t+1} is
<type> o_t" ("the mug on the box": ``[box, mug]``, type ``on``). The beam search follows the graph's
``rel`` edges of that type when the graph has rel edges and the relations are asked for, and the
relation's paper kind otherwise; a chain's ``relations`` are always the paper's kinds.

Parsers are plugins. `get_parser(name)` looks ``name`` up in the runtime registrations
(`register_parser`), then the built-ins (``rules``, ``openai``), then the entry-point group
``lego_graph.parsers``, whose objects are factories (a class or a function) called with the
parser's keyword options and returning an object with ``parse(text) -> Chain``.
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from importlib import metadata
from typing import Any, Protocol, runtime_checkable

from lego_graph.errors import ParseError, ParserUnavailable

__all__ = [
    "RELATIONS",
    "RELATION_TYPES",
    "MAX_OBJECTS",
    "MAX_OBJECT_CHARS",
    "ENTRY_POINT_GROUP",
    "Chain",
    "QueryParser",
    "register_parser",
    "unregister_parser",
    "get_parser",
    "available_parsers",
]

RELATIONS: tuple[str, ...] = ("hier", "adj")
RELATION_TYPES: dict[str, str] = {"on": "adj", "above": "adj", "under": "adj", "beside": "adj", "inside": "hier"}
MAX_OBJECTS = 16  # a longer chain is not a query a person writes; refusing it bounds the search
MAX_OBJECT_CHARS = 200
ENTRY_POINT_GROUP = "lego_graph.parsers"
DEFAULT_PARSER = "rules"


@dataclass(frozen=True)
class Chain:
    """``objects [T]`` coarse to fine and ``relations [T - 1]``; ``relations[t]`` joins objects t, t+1;
    ``types [T - 1]`` (or empty: all None) the directed type of each relation, None = the kind only."""

    objects: tuple[str, ...]
    relations: tuple[str, ...] = ()
    types: tuple[str | None, ...] = ()

    def __post_init__(self) -> None:
        if isinstance(self.objects, str) or not isinstance(self.objects, Sequence):
            raise ParseError(f"a chain's objects must be a list of strings, got {self.objects!r}")
        if isinstance(self.relations, str) or not isinstance(self.relations, Sequence):
            raise ParseError(f"a chain's relations must be a list of strings, got {self.relations!r}")
        objects = tuple(self.objects)
        relations = tuple(self.relations)
        if not 1 <= len(objects) <= MAX_OBJECTS:
            raise ParseError(f"a chain needs 1 to {MAX_OBJECTS} objects, got {len(objects)}")
        cleaned = []
        for i, o in enumerate(objects):
            if not isinstance(o, str) or not o.strip():
                raise ParseError(f"chain object {i + 1} must be a non-empty string, got {o!r}")
            o = " ".join(o.split())
            if len(o) > MAX_OBJECT_CHARS:
                raise ParseError(f"chain object {i + 1} is {len(o)} characters long (at most {MAX_OBJECT_CHARS})")
            cleaned.append(o)
        if len(relations) != len(objects) - 1:
            raise ParseError(
                f"a chain of {len(objects)} objects needs {len(objects) - 1} relations, got {len(relations)}"
            )
        for i, r in enumerate(relations):
            if r not in RELATIONS:
                raise ParseError(f"chain relation {i + 1} must be one of {list(RELATIONS)}, got {r!r}")
        if isinstance(self.types, str) or not isinstance(self.types, Sequence):
            raise ParseError(f"a chain's types must be a list of strings or nulls, got {self.types!r}")
        types = tuple(self.types) or (None,) * len(relations)
        if len(types) != len(relations):
            raise ParseError(f"a chain of {len(relations)} relations needs {len(relations)} types (or none), got {len(types)}")
        for i, (r, ty) in enumerate(zip(relations, types)):
            if ty is not None and RELATION_TYPES.get(ty) != r:
                raise ParseError(f"chain relation {i + 1} ({r}) cannot have type {ty!r}: the types are "
                                 + ", ".join(f"{k} ({v})" for k, v in RELATION_TYPES.items()))
        object.__setattr__(self, "objects", tuple(cleaned))
        object.__setattr__(self, "relations", relations)
        object.__setattr__(self, "types", types)

    def __len__(self) -> int:
        return len(self.objects)

    @property
    def target(self) -> str:
        """The object whose node the query returns (the last one)."""
        return self.objects[-1]

    def to_json(self) -> dict[str, list]:
        return {"objects": list(self.objects), "relations": list(self.relations), "types": list(self.types)}

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> "Chain":
        if not isinstance(data, Mapping) or "objects" not in data:
            raise ParseError(f"a chain is an object with 'objects' and 'relations', got {data!r}")
        return cls(tuple(data["objects"]), tuple(data.get("relations", ())), tuple(data.get("types") or ()))

    def paper(self) -> "Chain":
        """The same chain without types (the paper's two relation kinds)."""
        return Chain(self.objects, self.relations)

    def __str__(self) -> str:
        out = self.objects[0]
        for r, ty, o in zip(self.relations, self.types, self.objects[1:]):
            out += f" -{ty or r}-> {o}"
        return out


@runtime_checkable
class QueryParser(Protocol):
    """Turns a query text into a `Chain`; raises `ParseError` (clear message) when it cannot."""

    def parse(self, text: str) -> Chain:
        ...


ParserFactory = Callable[..., QueryParser]
_registry: dict[str, ParserFactory] = {}
_lock = threading.RLock()


def _builtins() -> dict[str, ParserFactory]:
    from lego_graph.parsers.openai_compat import OpenAIParser
    from lego_graph.parsers.rules import RulesParser

    return {"rules": RulesParser, "openai": OpenAIParser}


def _entry_points() -> dict[str, metadata.EntryPoint]:
    return {ep.name: ep for ep in metadata.entry_points(group=ENTRY_POINT_GROUP)}


def register_parser(name: str, factory: ParserFactory) -> None:
    """Make `name` available to `get_parser` (takes precedence over built-ins and entry points)."""
    if not isinstance(name, str) or not name.strip():
        raise ParserUnavailable(f"a parser name must be a non-empty string, got {name!r}")
    if not callable(factory):
        raise ParserUnavailable(f"the factory registered for parser {name!r} is not callable: {factory!r}")
    with _lock:
        _registry[name] = factory


def unregister_parser(name: str) -> None:
    with _lock:
        _registry.pop(name, None)


def available_parsers() -> list[str]:
    """Names `get_parser` accepts now: registrations, built-ins and entry points, sorted."""
    with _lock:
        return sorted(set(_registry) | set(_builtins()) | set(_entry_points()))


def get_parser(name: str | None = None, **options: Any) -> QueryParser:
    """A parser by name (default ``rules``), made with `options` (e.g. ``base_url=`` for ``openai``)."""
    name = DEFAULT_PARSER if name is None else name
    with _lock:
        factory = _registry.get(name) or _builtins().get(name)
    if factory is None:
        ep = _entry_points().get(name)
        if ep is None:
            raise ParserUnavailable(
                f"unknown query parser {name!r}; available: {', '.join(available_parsers())}. Third-party "
                f"parsers register through the entry-point group {ENTRY_POINT_GROUP!r} or "
                f"lego_graph.parsers.register_parser"
            )
        try:
            factory = ep.load()
        except Exception as exc:
            raise ParserUnavailable(
                f"query parser {name!r} cannot be loaded: entry point {ep.value!r} failed with "
                f"{type(exc).__name__}: {exc}"
            ) from exc
    try:
        parser = factory(**options)
    except (ParserUnavailable, ParseError):
        raise
    except Exception as exc:
        raise ParserUnavailable(f"query parser {name!r} failed to start: {type(exc).__name__}: {exc}") from exc
    if not callable(getattr(parser, "parse", None)):
        raise ParserUnavailable(f"query parser {name!r} made {type(parser).__name__}, which has no parse(text)")
    return parser
