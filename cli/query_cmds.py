"""`lego-query query DB TEXT [--all-scenes]` (and the shorthand `lego-query DB TEXT`) and `lego-query parse TEXT`.

The commands only parse options, call `lego_graph.query` / `lego_graph.parsers` and format, on
stdout: a table, or ``--json`` (the whole result), ``--jsonl`` (one answer a line) or ``--csv`` (one
answer a row, the path as ``object #node > ...``). With the global ``--verbose``, where the time went
(open, checkout, index, query) goes to stderr. Every refusal (unknown parser, missing database,
unknown version, encoder unavailable, dimension mismatch, empty query) is a `LegoGraphError`, which
the app prints as ``Error: ...`` with exit code 2. A query answered with a calibrated no-match
(`lego_graph.query`: nothing in the scene matches) prints its reason and exits with code 1, so a
script can tell "nothing matches" (1) from an answer (0) and from bad input (2).

The shorthand: when the first argument of `lego-query` is not a command name but an existing file,
it is read as ``query FILE ...`` (`lego_cli._common.default_command`). A name that is neither a
command nor a file still gets click's "No such command".
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from lego_cli._common import (CsvOpt, JsonlOpt, JsonOpt, check_png_path, default_command, err_console, fail,
                              out_console, print_json, print_rows, verbosity)

__all__ = ["register", "parse_levels"]


def parse_levels(value: str | None) -> list[int] | None:
    """``"1,2,3"`` -> ``[1, 2, 3]``; None stays None (the mode's default)."""
    if value is None:
        return None
    try:
        levels = [int(x) for x in value.replace(" ", "").split(",") if x]
    except ValueError:
        raise typer.BadParameter(f"expected comma-separated level numbers such as 1,2,3, got {value!r}") from None
    if not levels or min(levels) < 1:
        raise typer.BadParameter(f"levels are 1-based (1 = coarsest), got {value!r}")
    return levels


def _format_path(hit) -> str:
    from rich.markup import escape

    return escape("  ".join(f"{s.object or '?'} -> #{s.node_id} ({s.score:.3f})" for s in hit.path))


def _print_table(result, ref: str) -> None:
    from rich.markup import escape
    from rich.table import Table

    console = out_console()
    if result.did_you_mean:  # a hint, beside the result: stderr
        err_console().print("did you mean " + ", ".join(f"{escape(repr(v))} for {escape(repr(k))}"
                                                        for k, v in result.did_you_mean.items()) + "?")
    what = f"chain {escape(str(result.chain))}" if result.mode == "chain" else f"{result.mode} retrieval"
    title = f"{what} on {ref} ({result.model_id})"
    if not result.results:
        console.print(f"{title}: no node matches" + (" (no path follows the chain's relations)"
                                                      if result.mode == "chain" else ""))
        return
    if result.no_match:
        console.print(f"no match: {escape(result.no_match_reason or '')}; the closest nodes follow")
    table = Table(title=title)
    for col in ("rank", "node", "level", "label", "score") + (("path",) if result.mode == "chain" else ()):
        table.add_column(col, justify="right" if col in ("rank", "node", "level", "score") else "left")
    for rank, hit in enumerate(result.results, 1):
        row = [str(rank), str(hit.node_id), str(hit.level), escape(hit.label or ""), f"{hit.score:.3f}"]
        table.add_row(*row, *((_format_path(hit),) if result.mode == "chain" else ()))
    console.print(table)


def _render_sources(version) -> tuple[str, str]:
    """``(scene_dir, run_dir)`` of a version for `lego.viz.render_answer`; exit code 2 (before any
    work) when the version names none that is reachable here."""
    run_dir, scene_dir = version.params.get("run_dir"), version.params.get("scene_dir")
    missing = [f"{what} {p!r}" for what, p in (("run directory", run_dir), ("scene", scene_dir))
               if not p or not Path(p).is_dir()]
    if missing:
        fail(f"--render needs the build's files, and version {version.id} names no reachable "
             f"{' or '.join(missing)}: render on the machine that built it (or rebuild with lego build)")
    return scene_dir, run_dir


def _answer_rows(doc: dict, scene: str, version: int, flat_path: bool) -> list[dict]:
    """One row per answer of a query result's JSON: its rank, the scene and version, then the answer's
    own fields (the path as ``object #node > ...`` text when `flat_path`)."""
    rows = []
    for rank, hit in enumerate(doc["results"], 1):
        row = {"rank": rank, "scene": scene, "version": version, **hit}
        if flat_path:
            row["path"] = " > ".join(f"{s.get('object') or '?'} #{s['node']}" for s in hit.get("path", []))
        rows.append(row)
    return rows


def _print_scenes_table(ranked) -> None:
    from rich.markup import escape
    from rich.table import Table

    table = Table(title=escape(f"{ranked.query!r} across {len(ranked.answers)} scenes ({ranked.model_id})"))
    for col in ("rank", "scene", "version", "node", "level", "label", "score"):
        table.add_column(col, justify="left" if col in ("scene", "label") else "right")
    for rank, answer in enumerate(ranked.answers, 1):
        best, r = answer.result.best, answer.result
        if best is None or r.no_match:
            cells = ["-", "-", escape(f"no match: {r.no_match_reason or 'no path follows the chain'}"), "-"]
        else:
            cells = [str(best.node_id), str(best.level), escape(best.label or ""), f"{best.score:.3f}"]
        table.add_row(str(rank), escape(answer.scene), str(answer.version), *cells)
    out_console().print(table)
    for scene, why in ranked.skipped.items():
        err_console().print(f"not searched: {escape(scene)} ({escape(why)})")


def _all_scenes(db: Path, text: str, model: str | None, options: dict, json_out: bool, jsonl_out: bool,
                csv_out: bool) -> None:
    """``query --all-scenes``: every scene's latest version answers, the scenes best answer first."""
    from lego_graph import store
    from lego_graph.scenes import query_scenes

    with store.open(db, readonly=True) as database:
        ranked = query_scenes(database, text, model_id=model, **options)
    if json_out:
        print_json(ranked.to_json())
    elif jsonl_out or csv_out:
        print_rows([{"scene_rank": k, **row} for k, a in enumerate(ranked.answers, 1)
                    for row in _answer_rows(a.result.to_json(), a.scene, a.version, flat_path=csv_out)],
                   jsonl=jsonl_out)
    else:
        _print_scenes_table(ranked)
    if not any(a.matched for a in ranked.answers):
        raise typer.Exit(1)


def register(app: typer.Typer) -> None:
    from lego_graph.settings import QuerySettings

    defaults = QuerySettings()

    @app.command("query")
    def query_cmd(
        db: Annotated[Path, typer.Argument(help="The scene-graph database file.")],
        text: Annotated[str, typer.Argument(help="The query, e.g. 'the handle of the pitcher beside the rolling pin'.")],
        flat: Annotated[bool, typer.Option(
            "--flat", help="Flat retrieval of the whole text (Supp B), even when it names several objects.")] = False,
        parser: Annotated[str, typer.Option(
            "--parser", help="Query parser: rules (offline), openai (LEGO_LLM_* settings) or a plugin.")] = "rules",
        beam: Annotated[int, typer.Option("--beam", min=1, help="Beam width K of the chain search.")] = defaults.beam,
        levels: Annotated[str | None, typer.Option(
            "--levels", help="Levels to search, e.g. 1,2,3 (flat: default the top three; chain: the entry "
                             "nodes, default all).")] = None,
        version: Annotated[str, typer.Option(
            "--version", help="Version to query: an id, a tag, latest, scene@latest or scene@tag.")] = "latest",
        top: Annotated[int | None, typer.Option(
            "--top", min=1, help="Flat: plain top-N instead of the 0.9 * S_max rule; chain: at most N paths.")] = None,
        descend: Annotated[int, typer.Option(
            "--descend", min=1, help="Hier steps reach D levels down or up (1 = parent/child, the paper).")] = defaults.descend,
        ratio: Annotated[float, typer.Option(
            "--ratio", min=0.0, max=1.0, help="Flat: keep nodes with S >= ratio * S_max.")] = defaults.ratio,
        model: Annotated[str | None, typer.Option(
            "--model", help="Embedding model id, when the version has several.")] = None,
        relations: Annotated[bool, typer.Option(
            "--relations/--paper-relations",
            help="--relations: typed relations (on, under, beside, inside) follow only the graph's rel edges of "
                 "their type; --paper-relations (the default): the paper's CoR, hier and adj.")] = defaults.rel,
        render: Annotated[Path | None, typer.Option(
            "--render", help="Save a PNG of the answer nodes (red) and the query's context nodes (blue) in the view "
                             "that shows them together, with a legend (needs the [train] extra and the build's run "
                             "directory and scene).")] = None,
        all_scenes: Annotated[bool, typer.Option(
            "--all-scenes", help="Search the latest version of every scene; rank the scenes by their best answer.")] = False,
        json_out: JsonOpt = False,
        jsonl_out: JsonlOpt = False,
        csv_out: CsvOpt = False,
    ) -> None:
        """Answer a query on a database version.

        A compound query ("the mug on the box next to the bicycle") is parsed into a chain and answered
        by relation-constrained beam search (Chain-of-Retrieval, Supp A.3); a single phrase ("pirate
        hat") by flat retrieval (Supp B). With --all-scenes, every scene's latest version answers, each
        answer names its scene, and the scenes come best answer first. Shorthand: `lego-query DB "text"`.

        Exit status: 0 answered; 1 answered, but nothing in the scene (in any scene) matches (no node is closer to the
        query than to the generic phrases "object", "things", "stuff", "texture"; the reason is
        printed, and is `no_match_reason` in --json); 2 bad input.
        """
        import time

        from lego_graph import store
        from lego_graph.errors import ParseError, QueryError
        from lego_graph.parsers import get_parser
        from lego_graph.query import default_model, query

        if json_out + jsonl_out + csv_out > 1:
            raise typer.BadParameter("choose one of --json, --jsonl and --csv")
        machine = json_out or jsonl_out or csv_out
        clock = [("start", time.perf_counter())]
        if not text.strip():
            raise ParseError("the query is empty: name an object, e.g. 'the handle of the pitcher'")
        if render is not None:
            check_png_path(render, "--render")
        chosen_levels = parse_levels(levels)
        the_parser = None if flat else get_parser(parser)
        if all_scenes:
            if version != "latest" or render is not None:
                raise QueryError("--all-scenes searches every scene's latest version: leave out --version and --render")
            options = dict(mode="flat" if flat else "auto", parser=the_parser, beam=beam, descend=descend,
                           levels=chosen_levels, ratio=ratio, top=top, rel=relations)
            return _all_scenes(db, text, model, options, json_out, jsonl_out, csv_out)
        with store.open(db, readonly=True) as database:
            found = database.resolve(version)
            sources = _render_sources(found) if render is not None else None
            graph = database.checkout(found.id)
            clock.append(("open and checkout", time.perf_counter()))
            model_id = model or default_model(graph)
            index = database.index(found.id, model_id, graph=graph, quiet=machine or verbosity() < 0)
            clock.append(("index", time.perf_counter()))
        result = query(graph, text, mode="flat" if flat else "auto", model_id=model_id, index=index,
                       parser=the_parser, beam=beam, descend=descend, levels=chosen_levels, ratio=ratio, top=top,
                       rel=relations)
        clock.append(("text encoder and query", time.perf_counter()))
        if verbosity() > 0:
            err_console().print("; ".join(f"{what} {1000 * (t - clock[k][1]):.0f} ms" for k, (what, t) in
                                          enumerate(clock[1:])), markup=False, highlight=False)
        if sources is not None:
            from lego.viz import render_answer  # the trainer's packages (the app reports them missing, exit 2)

            err_console().print(f"wrote {render_answer(render, graph, result, *sources)}", markup=False, highlight=False)
        where = f"{found.scene}@{found.id}"
        if json_out:
            print_json({"version": {"ref": version, "id": found.id, "scene": found.scene}, **result.to_json()})
        elif jsonl_out or csv_out:
            print_rows(_answer_rows(result.to_json(), found.scene, found.id, flat_path=csv_out), jsonl=jsonl_out)
        else:
            _print_table(result, where)
        if result.no_match:
            raise typer.Exit(1)

    @app.command("parse")
    def parse_cmd(
        text: Annotated[str, typer.Argument(help="The query to parse.")],
        parser: Annotated[str, typer.Option(
            "--parser", help="Query parser: rules (offline), openai (LEGO_LLM_* settings) or a plugin.")] = "rules",
        json_out: JsonOpt = False,
    ) -> None:
        """Print the chain a query parses into: objects coarse to fine and the relations between them."""
        from lego_graph.query import parse

        chain = parse(text, parser)
        if json_out:
            print_json(chain.to_json())
        else:
            out_console().print(str(chain), markup=False, highlight=False)

    default_command(app, "query", lambda arg: Path(arg).is_file())
