"""`lego-query serve DB --mcp stdio` spawned as a real process, driven by the `mcp` package's own
client session: tools with JSON-Schema inputs, tool errors, and the summary resource."""

from __future__ import annotations

import json
import os

import anyio
import pytest
from query_world import register_words, unregister_words
from serve_world import TEXT, kitchen_db, serve_command


@pytest.fixture(scope="module")
def db(tmp_path_factory):
    register_words()
    yield kitchen_db(tmp_path_factory.mktemp("mcp") / "kitchen.db")
    unregister_words()


def test_the_stdio_server_answers_through_the_mcp_client(db):
    from mcp import ClientSession, StdioServerParameters
    from mcp.client.stdio import stdio_client

    command, args = serve_command(db, "--mcp", "stdio")
    params = StdioServerParameters(command=command, args=args, env={**os.environ, "OMP_NUM_THREADS": "1"})

    async def main():
        async with stdio_client(params) as (read, write):
            async with ClientSession(read, write) as session:
                await session.initialize()
                tools = {t.name: t for t in (await session.list_tools()).tools}
                answer = await session.call_tool("query", {"text": TEXT})
                node = await session.call_tool("node", {"node_id": 11})
                bad = await session.call_tool("query", {"text": TEXT, "beam": 0})
                missing = await session.call_tool("node", {"node_id": 99})
                resources = [str(r.uri) for r in (await session.list_resources()).resources]
                summary = await session.read_resource("lego://summary")
                return tools, answer, node, bad, missing, resources, summary

    tools, answer, node, bad, missing, resources, summary = anyio.run(main)
    assert set(tools) == {"scenes", "versions", "describe", "query", "node", "neighbours", "subgraph", "render"}
    schema = tools["query"].input_schema
    assert schema["required"] == ["text"] and schema["properties"]["beam"]["minimum"] == 1
    assert not answer.is_error and json.loads(answer.content[0].text)["results"][0]["node"] == 11
    assert json.loads(node.content[0].text)["node"]["parent"] == 2
    assert bad.is_error and "beam" in bad.content[0].text
    assert missing.is_error and "version 1 has no node 99" in missing.content[0].text
    assert "lego://summary" in resources
    doc = json.loads(summary.contents[0].text)
    assert doc["format"] == "lego-graph-summary" and len(doc["nodes"]) == 8 and doc["labels"] == "given"
