"""`lego-query serve DB`: the long-lived query service (`lego_graph.serve`), over HTTP or MCP stdio.

HTTP (default): the JSON API and the MCP streamable-HTTP endpoint (``/mcp``) on uvicorn, bound to
127.0.0.1. Any other address needs a bearer token (``--token`` or ``$LEGO_SERVE_TOKEN``), refused
before anything starts. ``--mcp stdio``: the MCP server on stdin/stdout for a client that spawns it
(stdout then carries only the protocol; messages go to stderr). Either way the latest version, its
index and its text encoder load before the first request.
"""

from __future__ import annotations

import ipaddress
from pathlib import Path
from typing import Annotated

import typer

from lego_cli._common import QuietOpt, err_console

__all__ = ["register", "is_loopback"]

DEFAULT_PORT = 8765


def is_loopback(host: str) -> bool:
    """True for ``localhost`` and loopback addresses (127.0.0.0/8, ::1)."""
    if host.strip().lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def register(app: typer.Typer) -> None:
    @app.command("serve")
    def serve_cmd(
        db: Annotated[Path, typer.Argument(help="The scene-graph database file.")],
        host: Annotated[str, typer.Option("--host", help="Address to bind (a non-loopback one needs --token).")] = "127.0.0.1",
        port: Annotated[int, typer.Option("--port", min=1, max=65535, help="TCP port.")] = DEFAULT_PORT,
        token: Annotated[str | None, typer.Option(
            "--token", envvar="LEGO_SERVE_TOKEN", show_envvar=True,
            help="Require 'Authorization: Bearer TOKEN' on every request (prefer the environment variable).")] = None,
        mcp: Annotated[str | None, typer.Option(
            "--mcp", help="'stdio': serve MCP on stdin/stdout instead of HTTP.")] = None,
        cache: Annotated[int, typer.Option("--cache", min=1, help="Versions kept checked out in memory.")] = 4,
        quiet: QuietOpt = False,
    ) -> None:
        """Serve a database over HTTP JSON (OpenAPI at /docs, MCP at /mcp) or MCP stdio.

        One process holds the graphs, indexes and text encoder, so each query takes milliseconds.
        """
        from lego_graph.errors import RefNotFound
        from lego_graph.serve.service import GraphService

        if mcp not in (None, "stdio"):
            raise typer.BadParameter(f"the only MCP transport on its own is 'stdio' (streamable HTTP is at "
                                     f"/mcp of the HTTP server), got {mcp!r}", param_hint="--mcp")
        if mcp is None and not is_loopback(host) and not token:
            raise typer.BadParameter(f"{host} is not a loopback address: serving beyond this machine needs a "
                                     "token (set LEGO_SERVE_TOKEN or pass --token)", param_hint="--host")
        console = err_console()
        service = GraphService(db, cache=cache)
        try:
            loaded = service.warm()
        except RefNotFound:
            loaded = None
            console.print(f"Warning: {db} has no versions yet; queries wait for a commit", markup=False)
        if loaded and not quiet:
            v = loaded["version"]
            console.print(f"loaded {v['scene']}@{v['id']} ({loaded['nodes']} nodes, models "
                          f"{', '.join(loaded['models']) or 'none'})", markup=False, highlight=False)
        if mcp == "stdio":
            from lego_graph.serve.mcp_tools import create_mcp

            create_mcp(service).run("stdio")
            return
        import uvicorn

        from lego_graph.serve.http import create_app

        if not quiet:
            console.print(f"serving {db} on http://{host}:{port} (API docs /docs, MCP /mcp"
                          f"{', bearer token required' if token else ''}); Ctrl-C stops", markup=False, highlight=False)
        uvicorn.run(create_app(service, token=token, mcp_host=host), host=host, port=port,
                    log_level="warning" if quiet else "info", access_log=False)
