"""The `openai` parser against a real HTTP server on 127.0.0.1 started here, answering valid,
schema-violating, slow, failing and flaky responses (no outside network)."""

from __future__ import annotations

import json
import threading
import time
import warnings
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lego_graph.errors import ParseError, ParserUnavailable
from lego_graph.parsers import Chain, get_parser
from lego_graph.parsers.openai_compat import LLMParserWarning, OpenAIParser, chain_from_reply, clear_cache
from lego_graph.parsers.rules import parse_rules

LLM_CHAIN = {"objects": ["kitchen counter", "rolling pin", "pitcher", "handle"], "relations": ["hier", "adj", "hier"]}
TEXT = "Find the handle of the pitcher beside the rolling pin"


def completion(content: str) -> bytes:
    return json.dumps({"id": "x", "object": "chat.completion",
                       "choices": [{"index": 0, "message": {"role": "assistant", "content": content}}]}).encode()


class Handler(BaseHTTPRequestHandler):
    """The route (first path segment) picks the behaviour; every request is recorded."""

    def log_message(self, *args):
        pass

    def do_POST(self):
        body = self.rfile.read(int(self.headers["Content-Length"]))
        route = self.path.strip("/").split("/")[0]
        server = self.server
        with server.lock:
            server.requests.append({"route": route, "path": self.path, "headers": dict(self.headers),
                                    "json": json.loads(body)})
            n = sum(r["route"] == route for r in server.requests)
        status, reply = 200, completion(json.dumps(LLM_CHAIN))
        if route == "violating":
            reply = completion(json.dumps({"objects": ["mug"], "relations": ["near"]}))
        elif route == "mismatch":
            reply = completion(json.dumps({"objects": ["a", "b"], "relations": []}))
        elif route == "prose":
            reply = completion("Sure! The chain is rolling pin -> pitcher -> handle.")
        elif route == "fenced":
            reply = completion("```json\n" + json.dumps(LLM_CHAIN) + "\n```")
        elif route == "nochoices":
            reply = b'{"error": "nothing"}'
        elif route == "slow":
            time.sleep(1.0)
        elif route == "error500":
            status, reply = 500, b'{"error": "overloaded"}'
        elif route == "unauthorised":
            status, reply = 401, b'{"error": "bad key"}'
        elif route == "flaky" and n == 1:
            status, reply = 503, b"try again"
        elif route == "echo":  # an error body that carries the credentials back
            status, reply = 401, json.dumps({"error": f"bad key {self.headers['Authorization']}"}).encode()
        elif route == "drip":  # a byte every 0.4 s of a long reply: each read is quick, the whole is not
            self.send_response(200)
            self.send_header("Content-Length", "10000")
            self.end_headers()
            try:
                for _ in range(100):
                    self.wfile.write(b" ")
                    self.wfile.flush()
                    time.sleep(0.4)
            except (BrokenPipeError, ConnectionResetError):
                pass
            return
        try:
            self.send_response(status)
            self.send_header("Content-Type", "application/json")
            self.send_header("Content-Length", str(len(reply)))
            self.end_headers()
            self.wfile.write(reply)
        except (BrokenPipeError, ConnectionResetError):  # the client gave up (the slow route)
            pass


@pytest.fixture(scope="module")
def server():
    srv = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
    srv.daemon_threads = True
    srv.block_on_close = False
    srv.lock = threading.Lock()
    srv.requests = []
    thread = threading.Thread(target=srv.serve_forever, daemon=True)
    thread.start()
    yield srv
    srv.shutdown()
    srv.server_close()


@pytest.fixture
def url(server):
    clear_cache()
    server.requests.clear()
    return lambda route: f"http://127.0.0.1:{server.server_address[1]}/{route}/v1"


def fast(base_url, **kw):
    return OpenAIParser(base_url, "test-model", "sk-test", **{"timeout": 0.3, "retries": 1, "backoff": 0.0, **kw})


def test_a_valid_reply_is_the_chain(server, url):
    chain = fast(url("valid")).parse(TEXT)
    assert chain == Chain.from_json(LLM_CHAIN) and chain != parse_rules(TEXT)
    (req,) = server.requests
    assert req["path"] == "/valid/v1/chat/completions"
    assert req["headers"]["Authorization"] == "Bearer sk-test"
    body = req["json"]
    assert body["model"] == "test-model" and body["temperature"] == 0
    assert body["response_format"] == {"type": "json_object"}
    assert [m["role"] for m in body["messages"]] == ["system", "user"] and body["messages"][1]["content"] == TEXT
    assert '"relations"' in body["messages"][0]["content"]


def test_parses_are_cached_by_model_and_text(server, url):
    p = fast(url("valid"))
    assert p.parse(TEXT) == p.parse(TEXT) and len(server.requests) == 1
    fast(url("valid")).parse(TEXT)  # another instance, same server and model: cached
    assert len(server.requests) == 1
    OpenAIParser(url("valid"), "other-model", timeout=0.3).parse(TEXT)
    p.parse("the mug on the box")
    assert len(server.requests) == 3
    assert "Authorization" not in server.requests[1]["headers"]  # no key, no header


def test_a_fenced_reply_is_accepted(url):
    assert fast(url("fenced")).parse(TEXT) == Chain.from_json(LLM_CHAIN)


@pytest.mark.parametrize(("route", "match"), [
    ("violating", "violates the chain schema at relations/0"),
    ("mismatch", "needs 1 relations"),
    ("prose", "did not answer with JSON"),
    ("nochoices", "no choices"),
])
def test_invalid_replies_warn_and_fall_back_to_rules_without_retrying(server, url, route, match):
    with pytest.warns(LLMParserWarning, match=match):
        chain = fast(url(route)).parse(TEXT)
    assert chain == parse_rules(TEXT)
    assert len(server.requests) == 1


def test_a_slow_server_meets_the_one_deadline_then_falls_back(server, url):
    t0 = time.perf_counter()
    with pytest.warns(LLMParserWarning, match=r"no complete answer within 0.3 s \(after 1 attempt\)"):
        chain = fast(url("slow")).parse(TEXT)
    assert chain == parse_rules(TEXT)
    assert len(server.requests) == 1 and time.perf_counter() - t0 < 0.6  # one 0.3 s deadline, not the server's 1 s


def test_a_500_is_retried_then_falls_back(server, url):
    with pytest.warns(LLMParserWarning, match=r"HTTP 500.*overloaded.*after 3 attempts"):
        chain = fast(url("error500"), retries=2).parse(TEXT)
    assert chain == parse_rules(TEXT) and len(server.requests) == 3


def test_a_transient_error_is_retried_and_the_answer_used(server, url):
    assert fast(url("flaky")).parse(TEXT) == Chain.from_json(LLM_CHAIN)
    assert len(server.requests) == 2


def test_a_client_error_is_not_retried(server, url):
    with pytest.warns(LLMParserWarning, match="HTTP 401"):
        fast(url("unauthorised"), retries=3).parse(TEXT)
    assert len(server.requests) == 1


def test_fallbacks_are_not_cached(server, url):
    p = fast(url("error500"), retries=0)
    for _ in range(2):
        with pytest.warns(LLMParserWarning):
            p.parse(TEXT)
    assert len(server.requests) == 2


def test_no_server_falls_back_and_the_rules_may_still_refuse():
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]  # closed again: nothing listens there
    p = fast(f"http://127.0.0.1:{port}/v1", retries=0)
    with pytest.warns(LLMParserWarning, match="cannot connect"):
        assert p.parse("the mug on the box") == Chain(("box", "mug"), ("adj",), ("on",))
    with pytest.warns(LLMParserWarning), pytest.raises(ParseError, match="nothing follows 'on'"):
        p.parse("the mug on")


def test_configuration_from_the_environment(server, url, monkeypatch):
    monkeypatch.setenv("LEGO_LLM_BASE_URL", url("valid"))
    monkeypatch.setenv("LEGO_LLM_MODEL", "env-model")
    monkeypatch.setenv("LEGO_LLM_API_KEY", "sk-env")
    p = get_parser("openai", timeout=0.5)
    assert isinstance(p, OpenAIParser) and "sk-env" not in repr(p)
    assert p.parse(TEXT) == Chain.from_json(LLM_CHAIN)
    assert server.requests[0]["json"]["model"] == "env-model"
    assert server.requests[0]["headers"]["Authorization"] == "Bearer sk-env"


def test_bad_configuration_is_refused():
    with pytest.raises(ParserUnavailable, match="http"):
        OpenAIParser("ftp://example.org", "m")
    with pytest.raises(ParserUnavailable, match="timeout"):
        OpenAIParser("http://127.0.0.1:1/v1", "m", timeout=0)
    with pytest.raises(ParserUnavailable, match="retries"):
        OpenAIParser("http://127.0.0.1:1/v1", "m", retries=-1)
    with pytest.raises(ParseError, match="empty"):
        OpenAIParser("http://127.0.0.1:1/v1", "m").parse("  ")


JSON = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats(allow_nan=False) | st.text(max_size=20),
    lambda inner: st.lists(inner, max_size=5) | st.dictionaries(st.text(max_size=10), inner, max_size=5),
    max_leaves=20,
)
CHAINISH = st.fixed_dictionaries(
    {"objects": st.lists(st.text(max_size=30), max_size=4),
     "relations": st.lists(st.sampled_from(["hier", "adj", "near", ""]), max_size=4)},
    optional={"extra": JSON},
)


def check_reply(body: bytes):
    try:
        chain = chain_from_reply(body)
    except ParseError as exc:
        assert str(exc)
        return
    assert isinstance(chain, Chain) and len(chain.relations) == len(chain) - 1


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=300))
def test_fuzz_raw_bytes_give_a_chain_or_a_parse_error(body):
    check_reply(body)


@settings(max_examples=150, deadline=None)
@given(st.one_of(JSON, CHAINISH))
def test_fuzz_model_content_gives_a_chain_or_a_parse_error(content):
    check_reply(completion(json.dumps(content)))
    check_reply(json.dumps({"choices": [{"message": {"content": content}}]}).encode())


def test_one_deadline_covers_a_server_that_drips_its_reply(server, url, monkeypatch):
    monkeypatch.setenv("LEGO_LLM_TIMEOUT", "1.5")
    p = OpenAIParser(url("drip"), "test-model", backoff=0.0)
    assert p.timeout == 1.5
    t0 = time.perf_counter()
    with pytest.warns(LLMParserWarning, match=r"no complete answer within 1.5 s \(after 1 attempt\)"):
        assert p.parse(TEXT) == parse_rules(TEXT)
    assert time.perf_counter() - t0 < 2.5 and len(server.requests) == 1  # not 100 x 0.4 s per attempt
    monkeypatch.setenv("LEGO_LLM_TIMEOUT", "soon")
    with pytest.raises(ParserUnavailable, match="LEGO_LLM_TIMEOUT must be a number"):
        OpenAIParser(url("valid"), "m")
    monkeypatch.delenv("LEGO_LLM_TIMEOUT")
    assert OpenAIParser(url("valid"), "m").timeout == 15.0


def test_the_key_and_url_credentials_are_never_shown(server, url):
    with pytest.warns(LLMParserWarning) as caught:
        OpenAIParser(url("echo"), "test-model", "sk-secret-123", timeout=1.0, retries=0).parse(TEXT)
    (message,) = [str(w.message) for w in caught]
    assert "HTTP 401" in message and "bad key Bearer ***" in message and "sk-secret-123" not in message
    port = server.server_address[1]
    p = fast(f"http://alice:hunter2@127.0.0.1:{port}/echo/v1", retries=0)
    assert "hunter2" not in repr(p)
    with pytest.warns(LLMParserWarning) as caught:
        p.parse("the mug on the box")
    assert caught and all("hunter2" not in str(w.message) and "***@127.0.0.1" in str(w.message) for w in caught)
    with pytest.raises(ParserUnavailable) as refused:
        OpenAIParser("ftp://bob:swordfish@example.org/v1", "m")
    assert "swordfish" not in str(refused.value)


@pytest.mark.parametrize("base_url, warns", [
    ("http://llm.example.org/v1", True), ("http://10.1.2.3:8000/v1", True), ("https://llm.example.org/v1", False),
    ("http://127.0.0.1:8000/v1", False), ("http://localhost:11434/v1", False), ("http://[::1]:8000/v1", False),
])
def test_plain_http_to_another_host_warns(base_url, warns):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        OpenAIParser(base_url, "m", "sk-x")
    shown = [str(w.message) for w in caught if issubclass(w.category, LLMParserWarning)]
    assert bool(shown) == warns
    if warns:
        assert "travel unencrypted" in shown[0] and "the API key" in shown[0] and "sk-x" not in shown[0]
