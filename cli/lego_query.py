"""`lego-query`: the scene-graph database and query engine's command line.

Never imports torch: it runs on an install without the trainer's dependencies. Each command group
lives in its own module with a ``register(app)`` function; this file only joins them and holds the
global options (``--verbose``, ``-q``; shell completion through ``--install-completion``).
"""

from __future__ import annotations

from typing import Annotated

import typer

from lego_cli._common import new_app, set_verbosity

app = new_app("Query and manage LEGO scene-graph databases.\n\nExit status: 0 done; 1 a query was answered but nothing in the scene matches it (no-match); 2 bad input (nothing done).")


@app.callback()
def global_options(
    verbose: Annotated[bool, typer.Option("--verbose", "-v", help="Also print diagnostics (timings) on stderr.")] = False,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="No progress and no warnings on stderr.")] = False,
) -> None:
    """Query and manage LEGO scene-graph databases: results on stdout, progress and warnings on stderr."""
    if verbose and quiet:
        raise typer.BadParameter("--verbose and --quiet exclude each other")
    set_verbosity(1 if verbose else -1 if quiet else 0)

# One line per command module: `from lego_cli import <module>; <module>.register(app)`.
from lego_cli import query_cmds; query_cmds.register(app)  # noqa: E402, E702
from lego_cli import store_cmds; store_cmds.register(app)  # noqa: E402, E702
from lego_cli import serve_cmds; serve_cmds.register(app)  # noqa: E402, E702


def main() -> None:
    app()


if __name__ == "__main__":
    main()
