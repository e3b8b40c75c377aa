"""The MCP server of `GraphService` (the `mcp` package's `MCPServer`): tools and the summary resource.

Tools (inputs are JSON Schema generated from the typed parameters of `params`, so bad input is
refused before any work; results are the service's JSON): ``scenes``, ``versions``, ``describe``,
``query``, ``node``, ``neighbours``, ``subgraph``, ``render`` (SVG text). They run in worker
threads, so calls proceed concurrently. A `LegoGraphError` comes back as a tool error (resource
error) carrying its one-line message; arguments that fail the schema are refused the same way.

Resources: ``lego://summary`` (the compact summary of the latest version, cut to
`SUMMARY_TOKENS`) and ``lego://scenes/{scene}/summary`` (a scene's latest version).

Transports: ``run(transport="stdio")`` for a client that spawns ``lego-query serve DB --mcp stdio``;
streamable HTTP at ``/mcp`` of the HTTP server (`http.create_app`).
"""

import functools
import json
from typing import Annotated

from mcp.server.mcpserver import MCPServer
from mcp.server.mcpserver.exceptions import ResourceError, ToolError
from pydantic import Field

from lego_graph.errors import LegoGraphError

from lego_graph.serve.params import (AllScenes, Around, Beam, Descend, Flat, Hops, Kind, Level, Levels, MaxTokens,
                                     Model, NodeId, Ratio, Ref, Text, Top)
from lego_graph.serve.service import GraphService
from lego_graph.settings import QuerySettings

__all__ = ["create_mcp", "SUMMARY_TOKENS"]

SUMMARY_TOKENS = 8000


def _refusals(error: type[Exception]):
    """Turn a `LegoGraphError` of the wrapped function into `error` with its message (the `mcp`
    package hides the text of any other exception)."""
    def wrap(fn):
        @functools.wraps(fn)
        def call(*args, **kwargs):
            try:
                return fn(*args, **kwargs)
            except LegoGraphError as exc:
                raise error(str(exc)) from None
        return call
    return wrap


def create_mcp(service: GraphService) -> MCPServer:
    """An MCP server whose tools and resources call `service` (module docstring)."""
    mcp = MCPServer("lego-query", log_level="WARNING",
                    instructions="Query a LEGO hierarchical 3D scene graph: start with `describe` or the "
                                 "lego://summary resource, then `query` with text such as 'the handle of the "
                                 "mug on the box'; `node`, `neighbours` and `subgraph` walk the graph.")

    def tool(fn):
        return mcp.tool()(_refusals(ToolError)(fn))

    def resource(uri: str):
        return lambda fn: mcp.resource(uri, mime_type="application/json")(_refusals(ResourceError)(fn))

    @tool
    def scenes() -> list[dict]:
        """The scenes of the database, each with its number of versions, its newest version id and
        that version's size (nodes, nodes per level, edges, embedding models)."""
        return service.scenes()

    @tool
    def versions(scene: Annotated[str | None, Field(description="Only this scene's versions.")] = None) -> list[dict]:
        """Every version (of a scene), oldest first."""
        return service.versions(scene)

    @tool
    def describe(ref: Ref = None) -> dict:
        """A version's metadata and its graph's statistics (nodes per level, edges, embedding models)."""
        return service.describe(ref)

    @tool
    def query(text: Text, ref: Ref = None, flat: Flat = False, beam: Beam = QuerySettings.beam, levels: Levels = None,
              top: Top = None, descend: Descend = QuerySettings.descend, ratio: Ratio = QuerySettings.ratio,
              model: Model = None, all_scenes: AllScenes = False) -> dict:
        """Answer a text query on the scene graph. A compound query ('the handle of the mug on the box')
        runs Chain-of-Retrieval and returns paths; a single phrase runs flat retrieval. With all_scenes,
        every scene answers and the answers come best scene first, each naming its scene."""
        return service.query(text, ref, flat=flat, beam=beam, levels=levels, top=top, descend=descend,
                             ratio=ratio, model=model, all_scenes=all_scenes)

    @tool
    def node(node_id: NodeId, ref: Ref = None) -> dict:
        """One node: level, parent, children, centroid, bounding box, best views, adjacent nodes."""
        return service.node(node_id, ref)

    @tool
    def neighbours(node_id: NodeId, ref: Ref = None, kind: Kind = None) -> dict:
        """The nodes joined to a node by an edge (hier: parent and children; adj: spatial contact)."""
        return service.neighbours(node_id, ref, kind)

    @tool
    def subgraph(ref: Ref = None, around: Around = None, hops: Hops = 1, level: Level = None,
                 max_tokens: MaxTokens = None) -> dict:
        """The compact summary (labels, levels, parents, centroids, sizes, relations) of a version or
        of the neighbourhood of a node, cut to a token budget."""
        return service.subgraph(ref, around=around, hops=hops, level=level, max_tokens=max_tokens)

    @tool
    def render(ref: Ref = None, nodes: Annotated[list[int] | None, Field(description="Node ids to highlight.")] = None,
               text: Annotated[str | None, Field(description="Highlight this query's answer path.")] = None,
               level: Level = None) -> str:
        """An SVG plan view of the scene with nodes (or a query's answer path) highlighted."""
        return service.render(ref, nodes=nodes, text=text, level=level)

    @resource("lego://summary")
    def summary() -> str:
        """The compact summary of the latest version."""
        return json.dumps(service.subgraph(None, max_tokens=SUMMARY_TOKENS))

    @resource("lego://scenes/{scene}/summary")
    def scene_summary(scene: str) -> str:
        """The compact summary of a scene's latest version."""
        return json.dumps(service.subgraph(f"{scene}@latest", max_tokens=SUMMARY_TOKENS))

    return mcp
