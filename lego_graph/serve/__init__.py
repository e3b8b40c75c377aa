"""`lego-query serve`: one long-lived process answering over HTTP JSON and MCP.

A query in a fresh `lego-query` process pays for opening the database, checking out the graph,
loading the index and the text encoder; in a running process it takes milliseconds. The server holds
all of that once:

- `service.GraphService`: the operations (scenes, versions, describe, query, node, neighbours,
  subgraph, render) over one database, with the checked-out graphs, indexes and text encoders
  cached; thread-safe, so requests run concurrently.
- `http.create_app`: the HTTP JSON API (FastAPI; OpenAPI schema at ``/openapi.json``) with the MCP
  streamable-HTTP endpoint mounted at ``/mcp``, and an optional bearer token.
- `mcp_tools.create_mcp`: the same operations as MCP tools (JSON-Schema inputs from their type
  hints) and the scene summary as a resource, for stdio or streamable HTTP.
- `render.plan_svg`: the picture the ``render`` operation returns.

Needs the ``serve`` extra (fastapi, uvicorn, mcp); never imports torch.
"""
