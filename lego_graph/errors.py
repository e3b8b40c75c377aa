"""The one exception family of the scene-graph database and query engine.

Every failure a user can cause is a `LegoGraphError` subclass whose message says what was wrong,
where, and what to do. `lego-query` turns any `LegoGraphError` into ``Error: ...`` on stderr and
exit code 2. Add a subclass here (one per kind of failure) rather than raising the base class.
"""

from __future__ import annotations

__all__ = [
    "LegoGraphError",
    "GraphValidationError",
    "NodeNotFound",
    "StoreError",
    "DatabaseNotFound",
    "NotADatabase",
    "SchemaTooNew",
    "RefNotFound",
    "TagExists",
    "VersionInUse",
    "IndexError_",
    "FormatError",
    "EncoderUnavailable",
    "DimensionMismatch",
    "ParseError",
    "ModelError",
    "ParserUnavailable",
    "QueryError",
    "InvalidName",
    "echoed",
]

ECHO_LIMIT = 200  # characters of an input quoted back in a message


def echoed(value: str, limit: int = ECHO_LIMIT) -> str:
    """`value` quoted for a message, cut in the middle to about `limit` characters: a 100 kB query
    echoed in an error stays a short line."""
    text = repr(value)
    if len(text) <= limit:
        return text
    half = limit // 2
    return f"{text[:half]}...[{len(text) - 2 * half:,} characters cut]...{text[-half:]}"


class LegoGraphError(Exception):
    """Base of every user-facing lego_graph error."""


class GraphValidationError(LegoGraphError):
    """A scene graph violates an invariant (dangling edge, cycle, level order, embedding size)."""


class NodeNotFound(LegoGraphError, KeyError):
    """A node id is not in the graph."""

    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0]) if self.args else "node not found"


class StoreError(LegoGraphError):
    """The database file cannot be used as asked."""


class DatabaseNotFound(StoreError):
    """The database path does not exist (and creating it was not asked for)."""


class NotADatabase(StoreError):
    """The file exists but is not a lego_graph SQLite database."""


class SchemaTooNew(StoreError):
    """The database was written by a newer lego_graph than this one."""


class RefNotFound(LegoGraphError):
    """A version reference (id, tag, latest, scene@latest, scene@tag) matches nothing."""


class TagExists(LegoGraphError):
    """A tag with that name already exists for the scene."""


class VersionInUse(LegoGraphError):
    """A version cannot be deleted because another version names it as parent."""


class IndexError_(LegoGraphError):
    """A vector index cannot be built or searched as asked (named so it does not shadow IndexError)."""


class FormatError(LegoGraphError):
    """An imported file (JSON graph) is malformed or violates the format's schema."""


class EncoderUnavailable(LegoGraphError):
    """The text encoder a version was embedded with cannot be loaded here."""


class DimensionMismatch(LegoGraphError):
    """Vectors of one size were given where another size is required."""


class ParseError(LegoGraphError):
    """A query text cannot be parsed into a chain."""


class ModelError(EncoderUnavailable):
    """A model directory (ONNX text encoder) is missing files or has the wrong inputs/outputs."""


class ParserUnavailable(LegoGraphError):
    """A query parser name matches no built-in, registered or entry-point parser, or fails to load."""


class QueryError(LegoGraphError):
    """A query's arguments cannot be used with this graph (beam width, ratio, levels, model id)."""


class InvalidName(LegoGraphError):
    """A scene or tag name is not allowed (empty, with '@', all digits, or 'latest')."""
