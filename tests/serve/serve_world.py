"""A real database holding the kitchen graph, and a real uvicorn server over it on a free loopback port."""

from __future__ import annotations

import contextlib
import sys
import threading
import time
from pathlib import Path

from query_world import kitchen

TESTS = Path(__file__).resolve().parents[1]
TEXT = "the handle of the pitcher beside the rolling pin"


def kitchen_db(path: Path) -> Path:
    from lego_graph import store

    with store.open(path, create=True) as database:
        database.commit("kitchen", kitchen(), "hand-built kitchen", {})
    return path


@contextlib.contextmanager
def running(app):
    """Run `app` on uvicorn in a thread on 127.0.0.1 and a free port; yields the base URL."""
    import uvicorn

    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=0, log_level="warning", access_log=False))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + 20
    while not server.started:
        if not thread.is_alive() or time.monotonic() > deadline:
            raise RuntimeError("uvicorn did not start")
        time.sleep(0.02)
    port = server.servers[0].sockets[0].getsockname()[1]
    try:
        yield f"http://127.0.0.1:{port}"
    finally:
        server.should_exit = True
        thread.join(10)


def serve_command(db: Path, *extra: str) -> tuple[str, list[str]]:
    """``lego-query serve DB ...`` in a fresh Python process that first registers the test's word
    encoder through the plugin API (the kitchen graph's model), as a plugin package would."""
    code = ("import sys; sys.path.insert(0, sys.argv.pop(1)); from query_world import register_words; "
            "register_words(); from lego_cli.lego_query import main; sys.argv[0] = 'lego-query'; main()")
    return sys.executable, ["-c", code, str(TESTS), "serve", str(db), *extra]
