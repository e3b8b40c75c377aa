"""Packaging: the package list matches the folders, the public API imports, every CLI command has help,
and lego_graph works without torch."""

from __future__ import annotations

import importlib
import subprocess
import sys
import tomllib

import click
import typer.main

from _support import REPO


def _declared_packages() -> set[str]:
    return set(tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])


def _packages_on_disk() -> set[str]:
    found = set()
    for top, name in (("lego", "lego"), ("lego_graph", "lego_graph"), ("cli", "lego_cli")):
        for init in (REPO / top).rglob("__init__.py"):
            rel = init.parent.relative_to(REPO / top)
            found.add(".".join([name, *rel.parts]))
    return found


def test_declared_packages_match_folders():
    assert _declared_packages() == _packages_on_disk()


def test_public_api_imports():
    for package in sorted(_declared_packages()):
        module = importlib.import_module(package)
        for name in getattr(module, "__all__", []):
            assert hasattr(module, name), f"{package}.__all__ names missing {name}"


def _commands(cmd: click.Command, path: str):
    yield path, cmd
    if isinstance(cmd, click.Group):
        for name, sub in cmd.commands.items():
            yield from _commands(sub, f"{path} {name}")


def test_every_cli_command_has_help():
    from lego_cli import lego, lego_query

    for app, name in ((lego.app, "lego"), (lego_query.app, "lego-query")):
        for path, cmd in _commands(typer.main.get_command(app), name):
            assert (cmd.help or "").strip(), f"`{path}` has no help text"


def test_lego_graph_and_lego_query_run_without_torch():
    code = (
        "import sys; sys.modules['torch'] = None\n"
        "import lego_graph, lego_cli.lego_query\n"
        "import pkgutil, importlib\n"
        "for m in pkgutil.walk_packages(lego_graph.__path__, 'lego_graph.'):\n"
        "    importlib.import_module(m.name)\n"
        "from typer.testing import CliRunner\n"
        "r = CliRunner().invoke(lego_cli.lego_query.app, ['--help'])\n"
        "assert r.exit_code == 0, r.output\n"
        "import lego_cli.lego\n"
        "r = CliRunner().invoke(lego_cli.lego.app, ['build', '.'])\n"
        "assert r.exit_code == 2 and \"needs the trainer's dependencies (torch\" in r.output, r.output\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
