"""The CLIs' error edge: a bad option or argument prints its ``Error:`` line first (no ``Usage:``
before it), every error is one line, and an echoed input of any size is cut."""

from __future__ import annotations

import pytest
from typer.testing import CliRunner

from lego_cli.lego import app as lego_app
from lego_cli.lego_query import app as query_app


def run(app, *args):
    result = CliRunner().invoke(app, [str(a) for a in args])
    return result.exit_code, result.stdout, result.stderr


def assert_one_error_line_first(code: int, out: str, err: str, needle: str) -> None:
    assert code == 2 and out == "", err
    first = err.splitlines()[0]
    assert first.startswith("Error: ") and needle in first, err
    assert err.count("Error:") == 1 and "Usage:" not in err and "Traceback" not in err, err


@pytest.mark.parametrize("app, args, needle", [
    (query_app, ["export", "{tmp}/g.db", "1", "--out", "{tmp}/e.json", "--format", "bogus"], "choose one of json"),
    (query_app, ["show"], "Missing argument"),
    (query_app, ["--bogus"], "No such option: --bogus"),
    (query_app, ["nosuchcommand"], "No such command"),
    (query_app, ["query", "{tmp}/g.db", "x", "--beam", "0"], "--beam"),
    (lego_app, ["build", "{tmp}", "--nope"], "No such option: --nope"),
    (lego_app, ["build", "{tmp}", "--downscale", "many"], "--downscale"),
    (lego_app, ["masks"], "Missing argument"),
    (lego_app, ["eval", "scene"], "Missing argument"),
], ids=lambda v: v if isinstance(v, str) else None)
def test_usage_errors_print_the_error_line_first(tmp_path, app, args, needle):
    code, out, err = run(app, *(a.format(tmp=tmp_path) for a in args))
    assert_one_error_line_first(code, out, err, needle)
    assert "--help' for help." in err
    assert list(tmp_path.iterdir()) == []


def test_an_echoed_input_is_cut(tmp_path):
    text = "the " * 25_000  # a 100 kB query that names no object
    code, out, err = run(query_app, "parse", text)
    assert_one_error_line_first(code, out, err, "names no object")
    assert len(err) < 320 and "characters cut" in err and err.rstrip().endswith("(only request words and articles)")
