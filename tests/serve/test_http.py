"""The HTTP API against a real uvicorn server on a free loopback port, through a real httpx client."""

from __future__ import annotations

import json
from concurrent.futures import ThreadPoolExecutor

import httpx
import pytest
from query_world import garage, kitchen, register_words, unregister_words
from serve_world import TEXT, kitchen_db, running

from lego_graph import store
from lego_graph.query import query
from lego_graph.scenes import query_scenes
from lego_graph.serve.http import create_app
from lego_graph.serve.service import GraphService


@pytest.fixture(scope="module")
def db(tmp_path_factory):
    register_words()
    yield kitchen_db(tmp_path_factory.mktemp("serve") / "kitchen.db")
    unregister_words()


@pytest.fixture(scope="module")
def url(db):
    with running(create_app(GraphService(db))) as base:
        yield base


@pytest.fixture
def client(url):
    with httpx.Client(base_url=url, timeout=20) as c:
        yield c


def test_the_schema_lists_every_operation(client):
    paths = client.get("/openapi.json").json()["paths"]
    for route in ("/scenes", "/versions", "/describe", "/query", "/nodes/{node_id}", "/nodes/{node_id}/neighbours",
                  "/subgraph", "/render"):
        assert route in paths, route
    assert "beam" in json.dumps(client.get("/openapi.json").json()["components"]["schemas"]["QueryRequest"])


def test_scenes_versions_and_describe(client):
    (row,) = client.get("/scenes").json()
    assert {k: row[k] for k in ("scene", "versions", "latest", "nodes", "levels")} == {
        "scene": "kitchen", "versions": 1, "latest": 1, "nodes": 8, "levels": {"1": 4, "2": 4}}
    assert row["edges"] == {"hier": 4, "adj": 3, "rel": 0} and row["models"] == {"words": 32}
    versions = client.get("/versions").json()
    assert [v["id"] for v in versions] == [1] and versions[0]["scene"] == "kitchen"
    described = client.get("/describe", params={"ref": "kitchen@latest"}).json()
    assert described["id"] == 1 and described["graph"]["n_nodes"] == 8


def test_a_query_answers_as_the_library_does(client, db):
    got = client.post("/query", json={"text": TEXT}).json()
    with store.open(db) as database:
        expected = query(database.checkout(1), TEXT).to_json()
    assert got["version"] == {"id": 1, "scene": "kitchen"}
    assert {k: v for k, v in got.items() if k != "version"} == json.loads(json.dumps(expected))
    assert got["results"][0]["node"] == 11
    flat = client.post("/query", json={"text": "handle", "top": 3, "ref": "1"}).json()
    assert [r["node"] for r in flat["results"]] == [13, 14, 11]


def test_nodes_neighbours_subgraph_and_render(client):
    node = client.get("/nodes/11").json()["node"]
    assert node["parent"] == 2 and node["adj"] == [12] and node["ancestors"] == [2]
    nbs = client.get("/nodes/11/neighbours").json()["neighbours"]
    assert {(n["node"], n["kind"]) for n in nbs} == {(2, "hier"), (12, "adj")}
    assert [n["node"] for n in client.get("/nodes/11/neighbours", params={"kind": "adj"}).json()["neighbours"]] == [12]
    sub = client.get("/subgraph", params={"around": 1, "hops": 1}).json()
    assert sub["format"] == "lego-graph-summary" and sorted(r[0] for r in sub["nodes"]) == [1, 2]
    svg = client.get("/render", params={"nodes": [11, 2]})
    assert svg.headers["content-type"].startswith("image/svg+xml") and svg.text.startswith("<svg")
    assert "#11 level 2 handle" in svg.text
    answered = client.get("/render", params={"text": TEXT}).text
    assert "#1 level 1 rolling pin" in answered and "#11 level 2 handle" in answered


@pytest.mark.parametrize("method, path, body, status, kind, words", [
    ("post", "/query", {"text": TEXT, "beam": 0}, 422, "invalid_request", "beam"),
    ("post", "/query", {"text": ""}, 422, "invalid_request", "text"),
    ("post", "/query", {"text": TEXT, "colour": "red"}, 422, "invalid_request", "colour"),
    ("post", "/query", {"text": TEXT, "ref": "nope@latest"}, 404, "RefNotFound", "no scene 'nope'"),
    ("post", "/query", {"text": TEXT, "model": "other"}, 400, "IndexError_", "other"),
    ("get", "/nodes/99", None, 404, "NodeNotFound", "no node 99"),
    ("get", "/nodes/11/neighbours?kind=under", None, 400, "QueryError", "edge kind"),
    ("get", "/subgraph?max_tokens=0", None, 422, "invalid_request", "max_tokens"),
    ("get", "/render?nodes=5", None, 404, "NodeNotFound", "no node 5"),
])
def test_bad_input_gets_one_clear_error_object(client, method, path, body, status, kind, words):
    response = client.post(path, json=body) if method == "post" else client.get(path)
    assert response.status_code == status
    error = response.json()["error"]
    assert error["type"] == kind and words in error["message"]


def test_concurrent_clients_get_the_same_answers(client):
    def ask(i: int) -> int:
        return client.post("/query", json={"text": TEXT if i % 2 else "the mug"}).json()["results"][0]["node"]

    with ThreadPoolExecutor(8) as pool:
        answers = list(pool.map(ask, range(64)))
    assert answers == [11 if i % 2 else 4 for i in range(64)]


def test_a_token_guards_every_route(db):
    with running(create_app(GraphService(db), token="s3cret")) as base:
        with httpx.Client(base_url=base, timeout=20) as c:
            refused = c.get("/scenes")
            assert refused.status_code == 401 and refused.json()["error"]["type"] == "unauthorized"
            assert "s3cret" not in refused.text
            assert c.get("/scenes", headers={"Authorization": "Bearer wrong"}).status_code == 401
            assert c.post("/mcp", json={}).status_code == 401
            assert c.get("/scenes", headers={"Authorization": "Bearer s3cret"}).status_code == 200


def test_mcp_over_streamable_http(url):
    import anyio
    from mcp import ClientSession
    from mcp.client.streamable_http import streamable_http_client

    async def main():
        async with streamable_http_client(f"{url}/mcp") as (read, write):
            async with ClientSession(read, write) as session:
                await session.initialize()
                names = {t.name for t in (await session.list_tools()).tools}
                result = await session.call_tool("query", {"text": TEXT})
                return names, json.loads(result.content[0].text)

    names, answer = anyio.run(main)
    assert {"query", "node", "neighbours", "subgraph", "render"} <= names
    assert answer["results"][0]["node"] == 11


def test_all_scenes_ranks_every_scene_over_http_and_mcp(db, tmp_path):
    import anyio
    from mcp import ClientSession
    from mcp.client.streamable_http import streamable_http_client

    two = tmp_path / "two.db"
    with store.open(two, create=True) as database:
        database.commit("kitchen", kitchen(), "kitchen", {})
        database.commit("garage", garage(), "garage", {})
    with running(create_app(GraphService(two))) as base:
        with httpx.Client(base_url=base, timeout=20) as c:
            assert [r["scene"] for r in c.get("/scenes").json()] == ["garage", "kitchen"]
            got = c.post("/query", json={"text": "the saddle of the bicycle", "all_scenes": True}).json()
            refused = c.post("/query", json={"text": "bicycle", "all_scenes": True, "ref": "1"})

        async def main():
            async with streamable_http_client(f"{base}/mcp") as (read, write):
                async with ClientSession(read, write) as session:
                    await session.initialize()
                    result = await session.call_tool("query", {"text": TEXT, "all_scenes": True})
                    return json.loads(result.content[0].text)

        over_mcp = anyio.run(main)
    assert [a["scene"] for a in got["answers"]] == ["garage", "kitchen"] and got["answers"][0]["results"][0]["node"] == 4
    with store.open(two, readonly=True) as database:
        expected = query_scenes(database, "the saddle of the bicycle").to_json()
    assert got == json.loads(json.dumps(expected))
    assert refused.status_code == 400 and "leave out ref" in refused.json()["error"]["message"]
    assert over_mcp["answers"][0]["scene"] == "kitchen" and over_mcp["answers"][0]["results"][0]["node"] == 11
