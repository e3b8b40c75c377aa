"""`openai`: query parsing by an LLM behind any OpenAI-compatible chat-completions endpoint (Supp A.3).

The paper prompts "an LLM agent" to parse an instruction into ``O = (o_1..o_T)`` and
``R = (r_1..r_{T-1})``. This client POSTs ``{base_url}/chat/completions`` (OpenAI, vLLM, llama.cpp,
Ollama, LM Studio, ... all speak it) with a system prompt that states the task, the relation kinds
and the paper's three examples, and ``response_format = {"type": "json_object"}`` (the widest
supported JSON mode; the reply is validated here whether or not the server honours it).

The reply is untrusted input: its text is read with `json.loads` only (never evaluated), validated
against `CHAIN_SCHEMA` with jsonschema and then by `Chain` itself (relation count = objects - 1).

Configuration: keyword options, else the environment: ``LEGO_LLM_BASE_URL`` (default
``https://api.openai.com/v1``), ``LEGO_LLM_MODEL`` (default ``gpt-4o-mini``), ``LEGO_LLM_API_KEY``
(optional: local servers need none; sent as ``Authorization: Bearer``, never shown: every message
has the key and any ``user:password@`` of the URL replaced by ``***``, the server's error body
included), ``LEGO_LLM_TIMEOUT`` (seconds, default 15). A plain ``http://`` URL to a host other
than the loopback warns: the queries and the key would travel unencrypted.

Failure policy: one deadline (`timeout` seconds) covers the whole parse, every attempt, wait and
byte of the reply included (a server that drips its answer is cut off when it passes; the request
runs in a daemon thread that the caller stops waiting for); connection errors, timeouts, HTTP 429
and 5xx are retried up to `retries` times within it, with exponential backoff (``backoff * 2**k``
seconds); other HTTP errors and invalid replies are not retried (at temperature 0 a server answers
the same way again). On any failure the parser warns (`LLMParserWarning` through `warnings`, and a log
record on ``lego_graph.parsers.openai``) and returns the `rules` parse instead, which may itself
raise `ParseError`. Successful parses are cached in-process by (base URL, model, text); fallbacks are
not cached, so a server that comes back is used again.
"""

from __future__ import annotations

import http.client
import ipaddress
import json
import logging
import os
import re
import socket
import threading
import time
import urllib.error
import urllib.parse
import urllib.request
import warnings
from collections import OrderedDict
from typing import Any

import jsonschema

from lego_graph.errors import ParseError, ParserUnavailable
from lego_graph.parsers.base import MAX_OBJECT_CHARS, MAX_OBJECTS, RELATIONS, Chain
from lego_graph.parsers.rules import parse_rules

__all__ = ["CHAIN_SCHEMA", "SYSTEM_PROMPT", "LLMParserWarning", "OpenAIParser", "chain_from_reply", "clear_cache"]

log = logging.getLogger("lego_graph.parsers.openai")

DEFAULT_BASE_URL = "https://api.openai.com/v1"
DEFAULT_MODEL = "gpt-4o-mini"
DEFAULT_TIMEOUT = 15.0  # seconds for a whole parse (LEGO_LLM_TIMEOUT)
MAX_REPLY_BYTES = 1 << 20
CACHE_SIZE = 1024

CHAIN_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "type": "object",
    "required": ["objects", "relations"],
    "additionalProperties": False,
    "properties": {
        "objects": {
            "type": "array", "minItems": 1, "maxItems": MAX_OBJECTS,
            "items": {"type": "string", "minLength": 1, "maxLength": MAX_OBJECT_CHARS, "pattern": r"\S"},
        },
        "relations": {
            "type": "array", "maxItems": MAX_OBJECTS - 1, "items": {"enum": list(RELATIONS)},
        },
    },
}
_VALIDATOR = jsonschema.Draft202012Validator(CHAIN_SCHEMA)

SYSTEM_PROMPT = """You parse a request to find something in a 3D scene into a coarse-to-fine chain.
Answer with one JSON object and nothing else: {"objects": [...], "relations": [...]}.
"objects" lists the objects named in the request from the outermost anchor to the target, which is
last. Each object is a short noun phrase in the singular, without articles.
"relations" has one entry fewer than "objects"; entry t joins object t to object t+1 and is
"hier" when one is a part of, or is contained in, the other (part-whole), or
"adj" when they are separate objects next to, on, under, behind or near each other.
Examples:
"Find the handle of the pitcher beside the rolling pin" ->
{"objects": ["rolling pin", "pitcher", "handle"], "relations": ["adj", "hier"]}
"the mug on a cardboard box next to the bicycle" ->
{"objects": ["bicycle", "cardboard box", "mug"], "relations": ["adj", "adj"]}
"the dried flowers in the flowerpot" ->
{"objects": ["flowerpot", "dried flowers"], "relations": ["hier"]}
"pirate hat" -> {"objects": ["pirate hat"], "relations": []}"""


class LLMParserWarning(UserWarning):
    """The LLM parser failed (network, server, invalid reply) and the rules parser was used instead."""


def _loopback(host: str) -> bool:
    """`host` is this machine (localhost, 127.0.0.0/8, ::1)."""
    if host.lower() in ("localhost", "localhost.localdomain") or host.lower().endswith(".localhost"):
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


class _Failure(Exception):
    def __init__(self, message: str, retry: bool) -> None:
        super().__init__(message)
        self.retry = retry


_cache: OrderedDict[tuple[str, str, str], Chain] = OrderedDict()
_cache_lock = threading.Lock()


def clear_cache() -> None:
    """Forget every cached LLM parse."""
    with _cache_lock:
        _cache.clear()


def _fenced_json(content: str) -> str:
    """The JSON text of a reply, without a Markdown code fence around it if there is one."""
    m = re.fullmatch(r"\s*```(?:json)?\s*(.*?)\s*```\s*", content, flags=re.S | re.I)
    return m.group(1) if m else content


def chain_from_reply(body: bytes) -> Chain:
    """Validate a chat-completions response body and return its chain (raises `ParseError`)."""
    try:
        response = json.loads(body)
    except (ValueError, UnicodeDecodeError) as exc:
        raise ParseError(f"the server's response is not JSON ({exc})") from None
    try:
        content = response["choices"][0]["message"]["content"]
    except (KeyError, IndexError, TypeError):
        raise ParseError("the server's response has no choices[0].message.content") from None
    if not isinstance(content, str):
        raise ParseError(f"the model's message content is {type(content).__name__}, not text")
    try:
        data = json.loads(_fenced_json(content))
    except ValueError as exc:
        raise ParseError(f"the model did not answer with JSON ({exc}): {content[:200]!r}") from None
    error = jsonschema.exceptions.best_match(_VALIDATOR.iter_errors(data))
    if error is not None:
        where = "/".join(str(p) for p in error.absolute_path) or "the top level"
        raise ParseError(f"the model's JSON violates the chain schema at {where}: {error.message[:300]}")
    return Chain(tuple(data["objects"]), tuple(data["relations"]))


class OpenAIParser:
    """A `QueryParser` asking an OpenAI-compatible chat-completions server; falls back to `rules`."""

    name = "openai"

    def __init__(
        self,
        base_url: str | None = None,
        model: str | None = None,
        api_key: str | None = None,
        *,
        timeout: float | None = None,  # seconds for the whole parse (default LEGO_LLM_TIMEOUT, else 15)
        retries: int = 2,  # extra attempts after the first, for transient failures
        backoff: float = 0.5,  # seconds before the first retry, doubled each time
        temperature: float = 0.0,
    ) -> None:
        self.base_url = (base_url or os.environ.get("LEGO_LLM_BASE_URL") or DEFAULT_BASE_URL).rstrip("/")
        self.model = model or os.environ.get("LEGO_LLM_MODEL") or DEFAULT_MODEL
        self._api_key = api_key if api_key is not None else os.environ.get("LEGO_LLM_API_KEY")
        if not re.match(r"^https?://", self.base_url):
            raise ParserUnavailable(f"the LLM base URL must start with http:// or https://, got "
                                    f"{self._redact(self.base_url)[:200]!r}")
        if timeout is None:
            text = os.environ.get("LEGO_LLM_TIMEOUT", "").strip()
            try:
                timeout = float(text) if text else DEFAULT_TIMEOUT
            except ValueError:
                raise ParserUnavailable(f"LEGO_LLM_TIMEOUT must be a number of seconds > 0, got {text[:50]!r}") from None
        if isinstance(timeout, bool) or not isinstance(timeout, (int, float)) or not 0 < timeout < float("inf"):
            raise ParserUnavailable(f"timeout must be a number of seconds > 0, got {timeout!r}")
        if isinstance(backoff, bool) or not isinstance(backoff, (int, float)) or not backoff >= 0:
            raise ParserUnavailable(f"backoff must be a number of seconds >= 0, got {backoff!r}")
        if isinstance(retries, bool) or not isinstance(retries, int) or retries < 0:
            raise ParserUnavailable(f"retries must be an int >= 0, got {retries!r}")
        self.timeout, self.retries, self.backoff, self.temperature = float(timeout), retries, float(backoff), temperature
        host = urllib.parse.urlsplit(self.base_url).hostname or ""
        if self.base_url.startswith("http://") and not _loopback(host):
            warnings.warn(f"the LLM base URL {self._redact(self.base_url)} is plain http to {host}: queries"
                          + (" and the API key" if self._api_key else "") + " travel unencrypted; use https://",
                          LLMParserWarning, stacklevel=2)

    def __repr__(self) -> str:
        return f"OpenAIParser(base_url={self._redact(self.base_url)!r}, model={self.model!r})"

    def _redact(self, text: str) -> str:
        """`text` without the API key or a ``user:password@`` of a URL (for every message shown)."""
        text = re.sub(r"(?<=://)[^/@\s]*@", "***@", str(text))
        if self._api_key and len(self._api_key) >= 4:
            text = text.replace(self._api_key, "***")
        return text

    def parse(self, text: str) -> Chain:
        if not isinstance(text, str):
            raise ParseError(f"a query must be a string, got {type(text).__name__}")
        if not text.strip():
            raise ParseError("the query is empty: name an object, e.g. 'the handle of the pitcher'")
        key = (self.base_url, self.model, text)
        with _cache_lock:
            if key in _cache:
                _cache.move_to_end(key)
                return _cache[key]
        try:
            chain = self._ask(text)
        except _Failure as exc:
            message = (f"LLM query parser {self.model!r} at {self.base_url} failed ({exc}); "
                       f"using the rules parser for {text[:80]!r}")
            warnings.warn(self._redact(message), LLMParserWarning, stacklevel=2)
            return parse_rules(text)
        with _cache_lock:
            _cache[key] = chain
            while len(_cache) > CACHE_SIZE:
                _cache.popitem(last=False)
        return chain

    def _request(self, text: str) -> urllib.request.Request:
        payload = {
            "model": self.model,
            "temperature": self.temperature,
            "response_format": {"type": "json_object"},
            "messages": [{"role": "system", "content": SYSTEM_PROMPT}, {"role": "user", "content": text}],
        }
        headers = {"Content-Type": "application/json", "Accept": "application/json"}
        if self._api_key:
            headers["Authorization"] = f"Bearer {self._api_key}"
        return urllib.request.Request(
            f"{self.base_url}/chat/completions", data=json.dumps(payload).encode(), headers=headers, method="POST"
        )

    def _ask(self, text: str) -> Chain:
        deadline = time.monotonic() + self.timeout
        attempt = 0
        while True:
            try:
                return self._attempt_until(text, deadline)
            except _Failure as exc:
                wait = self.backoff * 2**attempt
                if not exc.retry or attempt >= self.retries or time.monotonic() + wait >= deadline:
                    raise _Failure(f"{exc} (after {attempt + 1} attempt{'s' * (attempt > 0)})", False) from None
                log.info("LLM parser attempt %d failed (%s); retrying", attempt + 1, self._redact(str(exc)))
                time.sleep(wait)
                attempt += 1

    def _attempt_until(self, text: str, deadline: float) -> Chain:
        """One attempt, given up when `deadline` (``time.monotonic()``) passes, whatever the server does."""
        outcome: dict[str, Any] = {}

        def work() -> None:
            try:
                outcome["chain"] = self._attempt(text, deadline)
            except _Failure as exc:
                outcome["failure"] = exc
            except Exception as exc:  # anything else from the network stack is a failed attempt too
                outcome["failure"] = _Failure(f"{type(exc).__name__}: {exc}", True)

        worker = threading.Thread(target=work, name="lego-llm-request", daemon=True)
        worker.start()
        worker.join(max(0.0, deadline - time.monotonic()))
        if worker.is_alive() or not outcome:
            raise _Failure(f"no complete answer within {self.timeout:g} s", False)
        if "failure" in outcome:
            raise outcome["failure"]
        return outcome["chain"]

    def _attempt(self, text: str, deadline: float) -> Chain:
        def left() -> float:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise _Failure(f"no complete answer within {self.timeout:g} s", False)
            return remaining

        try:
            with urllib.request.urlopen(self._request(text), timeout=left()) as resp:
                chunks, size = [], 0
                while size <= MAX_REPLY_BYTES:  # chunk by chunk, so a dripping server meets the deadline
                    left()
                    chunk = resp.read1(65536)
                    if not chunk:
                        break
                    chunks.append(chunk)
                    size += len(chunk)
                body = b"".join(chunks)
        except urllib.error.HTTPError as exc:
            detail = exc.read(300).decode("utf-8", "replace").strip()
            retry = exc.code == 429 or exc.code >= 500
            raise _Failure(f"HTTP {exc.code} {exc.reason}: {self._redact(detail)[:200]!r}", retry) from None
        except (socket.timeout, TimeoutError):
            raise _Failure(f"no complete answer within {self.timeout:g} s", True) from None
        except urllib.error.URLError as exc:
            reason = exc.reason
            timed_out = isinstance(reason, (socket.timeout, TimeoutError))
            raise _Failure(f"no complete answer within {self.timeout:g} s" if timed_out else f"cannot connect: {reason}",
                           True) from None
        except (OSError, ValueError, http.client.HTTPException) as exc:  # reset, bad URL, bad status line
            raise _Failure(f"{type(exc).__name__}: {exc}", True) from None
        if len(body) > MAX_REPLY_BYTES:
            raise _Failure(f"the reply is larger than {MAX_REPLY_BYTES} bytes", False)
        try:
            return chain_from_reply(body)
        except ParseError as exc:
            raise _Failure(f"invalid reply: {exc}", False) from None
