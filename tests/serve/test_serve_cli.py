"""`lego-query serve` refuses unsafe or bad settings before anything starts (exit 2, one line)."""

from __future__ import annotations

import pytest
from typer.testing import CliRunner

from lego_cli.lego_query import app
from lego_cli.serve_cmds import is_loopback


@pytest.mark.parametrize("args, words", [
    (["--host", "0.0.0.0"], "needs a token"),
    (["--host", "192.168.1.4"], "needs a token"),
    (["--mcp", "sse"], "only MCP transport"),
    (["--port", "0"], "--port"),
])
def test_refusals(tmp_path, args, words):
    result = CliRunner().invoke(app, ["serve", str(tmp_path / "none.db"), *args], env={"LEGO_SERVE_TOKEN": ""})
    assert result.exit_code == 2 and words in result.stderr and "Traceback" not in result.stderr


def test_a_missing_database_is_refused(tmp_path):
    result = CliRunner().invoke(app, ["serve", str(tmp_path / "none.db")])
    assert result.exit_code == 2 and "no database at" in result.stderr


def test_loopback_addresses():
    assert all(map(is_loopback, ["127.0.0.1", "localhost", "::1", "[::1]", "127.1.2.3"]))
    assert not any(map(is_loopback, ["0.0.0.0", "192.168.1.4", "example.org", "::"]))
