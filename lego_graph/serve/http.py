"""The HTTP JSON API of `GraphService` (FastAPI), with the MCP streamable-HTTP endpoint at ``/mcp``.

Routes (all JSON but ``/render``, an SVG; the OpenAPI schema is at ``/openapi.json``, its page at
``/docs``):

    GET  /health                        {"status": "ok", "db": ...}
    GET  /scenes                        scenes with their version counts and latest version's size
    GET  /versions?scene=               versions, oldest first
    GET  /describe?ref=                 a version's metadata and graph statistics
    POST /query                         {"text": ..., options}: the query result; with
                                        "all_scenes": true, every scene's answer, best scene first
    GET  /nodes/{id}?ref=               one node
    GET  /nodes/{id}/neighbours?ref=&kind=
    GET  /subgraph?ref=&around=&hops=&level=&max_tokens=   the compact summary
    GET  /render?ref=&nodes=&text=&level=                   an SVG plan view
    POST /mcp                           MCP over streamable HTTP (the tools of `mcp_tools`)

Errors are one object, ``{"error": {"type": ..., "message": ...}}``: 404 for an unknown ref, node or
scene, 400 for any other `LegoGraphError`, 422 for input that fails the schema (with ``details``),
401 for a missing or wrong bearer token. With a `token`, every request (``/mcp`` too) needs
``Authorization: Bearer <token>``. Route functions are synchronous, so FastAPI runs them in its
thread pool and requests proceed concurrently; the service is thread-safe.
"""

from __future__ import annotations

import contextlib
import hmac
import json
from typing import Annotated, Any

from fastapi import FastAPI, Query, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response

from lego_graph import __version__
from lego_graph.errors import DatabaseNotFound, LegoGraphError, NodeNotFound, RefNotFound
from lego_graph.serve.params import Around, Hops, Kind, Level, MaxTokens, NodeId, QueryRequest, Ref
from lego_graph.serve.service import GraphService

__all__ = ["create_app", "error_body"]

_NOT_FOUND = (RefNotFound, NodeNotFound, DatabaseNotFound)


def error_body(kind: str, message: str, **extra: Any) -> dict[str, Any]:
    return {"error": {"type": kind, "message": message, **extra}}


class _BearerToken:
    """Pure ASGI middleware (it leaves streamed responses alone): HTTP requests need the token."""

    def __init__(self, app, token: str) -> None:
        self.app, self.expected = app, f"Bearer {token}".encode()

    async def __call__(self, scope, receive, send) -> None:
        if scope["type"] == "http":
            given = dict(scope.get("headers") or []).get(b"authorization", b"")
            if not hmac.compare_digest(given, self.expected):
                body = json.dumps(error_body("unauthorized", "this server needs the header "
                                             "'Authorization: Bearer <token>' with its token")).encode()
                await send({"type": "http.response.start", "status": 401,
                            "headers": [(b"content-type", b"application/json"), (b"www-authenticate", b"Bearer")]})
                await send({"type": "http.response.body", "body": body})
                return
        await self.app(scope, receive, send)


def create_app(service: GraphService, *, token: str | None = None, mcp_host: str = "127.0.0.1") -> FastAPI:
    """The FastAPI app over `service` (module docstring); `mcp_host`: the address the server binds,
    which the MCP endpoint accepts in the Host header."""
    from lego_graph.serve.mcp_tools import create_mcp

    mcp = create_mcp(service)
    mcp_app = mcp.streamable_http_app(stateless_http=True, json_response=True, host=mcp_host)

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI):
        async with mcp.session_manager.run():
            yield

    app = FastAPI(title="lego-query", version=__version__, lifespan=lifespan,
                  description="Query a LEGO scene-graph database: scenes, versions, queries, nodes, subgraphs.")

    @app.exception_handler(LegoGraphError)
    async def lego_error(request: Request, exc: LegoGraphError) -> JSONResponse:
        return JSONResponse(error_body(type(exc).__name__, str(exc)), status_code=404 if isinstance(exc, _NOT_FOUND) else 400)

    @app.exception_handler(RequestValidationError)
    async def bad_input(request: Request, exc: RequestValidationError) -> JSONResponse:
        details = [{"where": ".".join(str(p) for p in e.get("loc", ())), "message": e.get("msg", "")} for e in exc.errors()]
        message = "; ".join(f"{d['where']}: {d['message']}" for d in details) or "invalid request"
        return JSONResponse(error_body("invalid_request", message, details=details), status_code=422)

    @app.get("/health")
    def health() -> dict[str, Any]:
        return {"status": "ok", "db": str(service.db), "version": __version__}

    @app.get("/scenes")
    def scenes() -> list[dict[str, Any]]:
        """Each scene with its number of versions, its newest version id and that version's size."""
        return service.scenes()

    @app.get("/versions")
    def versions(scene: Annotated[str | None, Query(description="Only this scene's versions.")] = None) -> list[dict[str, Any]]:
        """Every version (of a scene), oldest first."""
        return service.versions(scene)

    @app.get("/describe")
    def describe(ref: Annotated[Ref, Query()] = None) -> dict[str, Any]:
        """A version's metadata and its graph's statistics."""
        return service.describe(ref)

    @app.post("/query")
    def query(request: QueryRequest) -> dict[str, Any]:
        """Answer a text query: a compound query runs Chain-of-Retrieval, a single phrase flat retrieval;
        with all_scenes, on every scene's latest version, the scene with the best answer first."""
        options = request.model_dump()
        return service.query(options.pop("text"), options.pop("ref"), **options)

    @app.get("/nodes/{node_id}")
    def node(node_id: NodeId, ref: Annotated[Ref, Query()] = None) -> dict[str, Any]:
        """One node: geometry, hierarchy, best views, adjacent nodes, ancestors."""
        return service.node(node_id, ref)

    @app.get("/nodes/{node_id}/neighbours")
    def neighbours(node_id: NodeId, ref: Annotated[Ref, Query()] = None,
                   kind: Annotated[Kind, Query()] = None) -> dict[str, Any]:
        """The nodes joined to a node by edges (of one kind)."""
        return service.neighbours(node_id, ref, kind)

    @app.get("/subgraph")
    def subgraph(ref: Annotated[Ref, Query()] = None, around: Annotated[Around, Query()] = None,
                 hops: Annotated[Hops, Query()] = 1, level: Annotated[Level, Query()] = None,
                 max_tokens: Annotated[MaxTokens, Query()] = None) -> dict[str, Any]:
        """The compact summary of a version or of a node's neighbourhood, cut to a token budget."""
        return service.subgraph(ref, around=around, hops=hops, level=level, max_tokens=max_tokens)

    @app.get("/render", response_class=Response, responses={200: {"content": {"image/svg+xml": {}}}})
    def render(ref: Annotated[Ref, Query()] = None,
               nodes: Annotated[list[int] | None, Query(description="Node ids to highlight.")] = None,
               text: Annotated[str | None, Query(max_length=2000, description="Highlight this query's answer.")] = None,
               level: Annotated[Level, Query(description="The context level drawn.")] = None) -> Response:
        """An SVG plan view of the version with nodes (or a query's answer path) highlighted."""
        return Response(service.render(ref, nodes=nodes, text=text, level=level), media_type="image/svg+xml")

    app.router.routes.extend(mcp_app.routes)
    if token:
        app.add_middleware(_BearerToken, token=token)
    return app
