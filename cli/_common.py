"""What both command-line tools share: the error edge, output helpers, shared options.

The CLIs only parse arguments, call the Python API and format results (the sqlite-utils model).
Every user-facing failure is a `LegoError` or `LegoGraphError` (or an `OSError` on a path);
`ErrorHandlingGroup` turns it into ``Error: ...`` on stderr and exit code 2, once, here, and every
warning into a ``Warning: ...`` line. Results go to stdout (tables, or ``--json`` / ``--jsonl`` /
``--csv`` where a command offers them), progress, warnings and diagnostics to stderr, so
``lego-query ... > file`` keeps the result and ``2>/dev/null`` hides only the chatter. `set_verbosity`
records the global ``--verbose`` / ``-q``. Import heavy modules (torch) inside command bodies so
``--help`` stays fast and ``lego-query`` never needs torch.
"""

from __future__ import annotations

import csv
import json
import os
import sqlite3
import sys
import warnings
from pathlib import Path
from typing import Annotated, Any, Callable, Optional

import typer
from typer.core import TyperGroup

from lego.errors import LegoError
from lego_graph.errors import LegoGraphError

__all__ = ["ErrorHandlingGroup", "new_app", "default_command", "fail", "one_line", "print_json", "print_rows",
           "check_png_path", "err_console", "out_console", "verbosity", "set_verbosity", "JsonOpt", "JsonlOpt", "CsvOpt",
           "QuietOpt", "PaperOpt", "SetOpt"]

JsonOpt = Annotated[bool, typer.Option("--json", help="Print machine-readable JSON on stdout.")]
JsonlOpt = Annotated[bool, typer.Option("--jsonl", help="Print one JSON object per line (per row) on stdout.")]
CsvOpt = Annotated[bool, typer.Option("--csv", help="Print CSV (a header, then one line per row) on stdout.")]
QuietOpt = Annotated[bool, typer.Option("--quiet", "-q", help="No progress output.")]
# The settings of the stages a command runs (lego.config): the paper's method, and any one field.
PaperOpt = Annotated[bool, typer.Option(
    "--paper", help="Run the paper's literal method: every deviation of docs/deviations.md set to the paper's value.")]
SetOpt = Annotated[Optional[list[str]], typer.Option(
    "--set", metavar="STAGE.FIELD=VALUE", help="Change one setting of a stage (repeatable, applied after --paper), "
    "e.g. --set levels.view_stacking=false; a wrong key lists the valid stages and fields.")]

_verbosity = 0  # -1 quiet, 0 normal, 1 verbose: set by the tool's global options


def verbosity() -> int:
    return _verbosity


def set_verbosity(level: int) -> None:
    """-1: no progress and no warnings; 0: progress and warnings; 1: also diagnostics (timings)."""
    global _verbosity
    _verbosity = level


def err_console():
    from rich.console import Console

    return Console(stderr=True, quiet=_verbosity < 0)


def out_console():
    """The console results are printed on (stdout)."""
    from rich.console import Console

    return Console()


_MAX_ERROR = 600  # characters of one error line; longer ones keep their head and tail (what to do)


def one_line(message: str) -> str:
    """`message` on one line, at most about `_MAX_ERROR` characters: an echoed input of any size (a 100 kB
    query, a whole JSON value) is cut in the middle, so the line still ends with what to do."""
    text = " ".join(str(message).split())
    if len(text) <= _MAX_ERROR:
        return text
    half = _MAX_ERROR // 2 - 20
    return f"{text[:half]} ...[{len(text) - 2 * half:,} characters cut]... {text[-half:]}"


def fail(message: str, code: int = 2, hint: str | None = None) -> None:
    """Print ``Error: message`` (one line) on stderr, then `hint` if given, and exit with `code`."""
    typer.echo(f"Error: {one_line(message)}", err=True)
    if hint:
        typer.echo(hint, err=True)
    raise typer.Exit(code)


# click's usage errors, from whichever click typer runs on (its own copy in recent versions)
_UsageError = next(c for c in typer.BadParameter.__mro__ if c.__name__ == "UsageError")
_NoArgsIsHelp = getattr(sys.modules[_UsageError.__module__], "NoArgsIsHelpError", ())


def _usage_error(exc) -> None:
    """A bad option or argument: the ``Error:`` line first (click prints its usage before it), then how
    to get help."""
    command = exc.ctx.command_path if exc.ctx is not None else None
    fail(exc.format_message(), exc.exit_code, f"Try '{command} --help' for help." if command else None)


# Imported by trainer commands and absent from a query-only install (`pip install lego-toolkit`).
_TRAINER_MODULES = {"torch", "scipy", "hdbscan", "PIL", "matplotlib", "sentence_transformers", "skimage", "ray"}


def _warning_line(message, category, filename, lineno, file=None, line=None) -> None:
    """Show a warning as ``Warning: ...`` on stderr, as it comes (no source line: it is for users);
    nothing with the global ``-q``."""
    if _verbosity >= 0:
        typer.echo(f"Warning: {message}", err=True)


class ErrorHandlingGroup(TyperGroup):
    """A Typer group that reports the project's exceptions as ``Error: ...`` with exit code 2."""

    def make_context(self, info_name, args, parent=None, **extra):
        try:
            return super().make_context(info_name, args, parent=parent, **extra)
        except _NoArgsIsHelp:
            raise
        except _UsageError as exc:
            _usage_error(exc)

    def invoke(self, ctx):
        try:
            with warnings.catch_warnings():
                warnings.showwarning = _warning_line
                return super().invoke(ctx)
        except _NoArgsIsHelp:
            raise
        except _UsageError as exc:
            _usage_error(exc)
        except (LegoError, LegoGraphError) as exc:
            fail(str(exc))
        except OSError as exc:  # a missing, unreadable or unwritable path (permissions, a folder, a full disk)
            fail(f"{exc.strerror or exc}: {exc.filename}" if exc.filename else f"{exc.strerror or exc}")
        except sqlite3.Error as exc:  # a database failing in a way the store did not foresee
            fail(f"the database cannot be used ({exc}): run `lego-query repair DB`, or restore it from a backup")
        except ModuleNotFoundError as exc:
            if (exc.name or "").split(".")[0] not in _TRAINER_MODULES:
                raise
            fail(f"this command needs the trainer's dependencies ({exc.name} is not installed): "
                 "pip install torch==2.13.0 && pip install 'lego-toolkit[train]'")


def new_app(help: str) -> typer.Typer:
    return typer.Typer(
        cls=ErrorHandlingGroup, help=help, no_args_is_help=True, add_completion=True,
        pretty_exceptions_enable=False, rich_markup_mode=None,
    )


def default_command(app: typer.Typer, command: str, accepts: Callable[[str], bool]) -> None:
    """Let ``APP ARG ...`` mean ``APP COMMAND ARG ...`` when ARG is no command name and `accepts` it
    (e.g. an existing file) or reads as a path (a folder in it or a suffix: COMMAND then says what is
    wrong with it); anything else, such as a mistyped command, still gets click's "No such command"."""
    base = app.info.cls or ErrorHandlingGroup

    def path_like(arg: str) -> bool:
        return "/" in arg or os.sep in arg or bool(Path(arg).suffix)

    class DefaultCommandGroup(base):
        def resolve_command(self, ctx, args):
            if (args and args[0] not in self.commands and command in self.commands
                    and (accepts(args[0]) or path_like(args[0]))):
                return command, self.commands[command], list(args)
            return super().resolve_command(ctx, args)

    app.info.cls = DefaultCommandGroup


def check_png_path(path: Path, option: str) -> None:
    """`ConfigError` unless `path` can be the PNG an option names: it ends in .png and is no folder."""
    from lego.errors import ConfigError

    if path.suffix.lower() != ".png":
        raise ConfigError(f"{option} {path}: the output is a PNG, give a path ending in .png")
    if path.is_dir():
        raise ConfigError(f"{option} {path} is a folder; give the path of the PNG to write")


def _jsonable(o):
    if hasattr(o, "tolist"):
        return o.tolist()
    if hasattr(o, "__fspath__"):
        return str(o)
    raise TypeError(f"cannot serialise {type(o).__name__}")


def print_json(obj: Any) -> None:
    """Write `obj` as JSON on stdout (numpy scalars and arrays converted)."""
    sys.stdout.write(json.dumps(obj, default=_jsonable, indent=2) + "\n")


def print_rows(rows: list[dict[str, Any]], *, jsonl: bool) -> None:
    """Rows (dicts with the same keys) on stdout as JSON lines, or as CSV with a header; list and
    dict values become JSON text in a CSV cell."""
    if jsonl:
        for row in rows:
            sys.stdout.write(json.dumps(row, default=_jsonable) + "\n")
        return
    if not rows:
        return
    writer = csv.writer(sys.stdout, lineterminator="\n")
    writer.writerow(list(rows[0]))
    for row in rows:
        writer.writerow(["" if v is None else json.dumps(v, default=_jsonable) if isinstance(v, (list, dict)) else v
                         for v in row.values()])
