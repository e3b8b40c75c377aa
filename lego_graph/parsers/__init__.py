"""Query parsers: text -> `Chain` (Supp A.3). Built in: ``rules`` (offline, the default) and ``openai``
(any OpenAI-compatible chat-completions server, falling back to ``rules``); third parties register
through the entry-point group ``lego_graph.parsers`` or `register_parser`."""

from lego_graph.parsers.base import (
    RELATIONS,
    Chain,
    QueryParser,
    available_parsers,
    get_parser,
    register_parser,
    unregister_parser,
)

__all__ = ["RELATIONS", "Chain", "QueryParser", "available_parsers", "get_parser", "register_parser",
           "unregister_parser"]
