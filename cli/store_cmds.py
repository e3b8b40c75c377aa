"""`lego-query` database commands: scenes, versions, show, diff, tag, export, import, delete, vacuum, repair.

They only parse options, call `lego_graph.store` / `lego_graph.export` and format, on stdout: rich
tables and one-line outcomes by default, JSON with ``--json`` (``versions`` also ``--jsonl`` and
``--csv``); warnings go to stderr. Every refusal (missing database, not a database,
newer schema, unknown ref or tag, duplicate tag, bad JSON file, wrong embedding size) is a
`LegoGraphError`, printed as ``Error: ...`` with exit code 2, and nothing is written: read commands
open the database without creating it, `export` writes its file only when complete, `import`
validates the whole file before it opens (or creates) the database and removes a database it
created when the commit fails. Reading commands (versions, show, diff, export) open the database
read-only and write nothing; `repair` checks the file and stores the indexes they rebuilt in memory.
"""

from __future__ import annotations

import sys
import warnings
from pathlib import Path
from typing import Annotated

import typer

from lego_cli._common import CsvOpt, JsonlOpt, JsonOpt, QuietOpt, out_console, print_json, print_rows

__all__ = ["register"]

DbArg = Annotated[Path, typer.Argument(help="The scene-graph database file.")]
RefArg = Annotated[str, typer.Argument(help="A version: an id, a tag, latest, scene@latest or scene@tag.")]
_SHOWN = 20  # list items shown in tables before "... and N more"


def _escape(text: object) -> str:
    from rich.markup import escape

    return escape(str(text))


def _table(title: str, columns: list[str], rows: list[list], right: tuple[str, ...] = ()) -> None:
    from rich.table import Table

    table = Table(title=_escape(title))
    for col in columns:
        table.add_column(col, justify="right" if col in right else "left")
    for row in rows:
        table.add_row(*(_escape("" if v is None else v) for v in row))
    out_console().print(table)


def _say(text: str) -> None:
    out_console().print(_escape(text))


def _ids(values, limit: int = _SHOWN) -> str:
    values = list(values)
    shown = ", ".join(str(v) for v in values[:limit])
    return shown + (f" ... and {len(values) - limit} more" if len(values) > limit else "") if values else "-"


def _version_rows(versions) -> list[list]:
    return [[v.id, v.scene, v.parent, v.created[:19].replace("T", " "), ", ".join(v.tags), v.stats.get("n_nodes"),
             ", ".join(f"{m} ({d})" for m, d in v.models.items()), v.message] for v in versions]


def _version_columns() -> list[str]:
    return ["id", "scene", "parent", "created (UTC)", "tags", "nodes", "models", "message"]


def register(app: typer.Typer) -> None:
    @app.command("scenes")
    def scenes_cmd(db: DbArg, json_out: JsonOpt = False) -> None:
        """List the scenes in a database with their versions and the size of their latest version."""
        from lego_graph import store
        from lego_graph.scenes import scene_summaries

        with store.open(db, readonly=True) as database:
            rows = scene_summaries(database)
        if json_out:
            print_json(rows)
        elif not rows:
            _say(f"{db} has no scenes yet")
        else:
            _table(f"scenes in {db}", ["scene", "versions", "latest", "nodes", "per level", "edges", "models"],
                   [[r["scene"], r["versions"], r["latest"], r["nodes"],
                     ", ".join(f"{lv}: {n}" for lv, n in r["levels"].items()),
                     ", ".join(f"{kind} {n}" for kind, n in r["edges"].items()), ", ".join(r["models"])] for r in rows],
                   right=("versions", "latest", "nodes"))

    @app.command("versions")
    def versions_cmd(db: DbArg, scene: Annotated[str | None, typer.Option(
            "--scene", help="Only this scene's versions.")] = None, json_out: JsonOpt = False,
            jsonl_out: JsonlOpt = False, csv_out: CsvOpt = False) -> None:
        """List the versions in a database (of one scene), oldest first."""
        from lego_graph import store

        if json_out + jsonl_out + csv_out > 1:
            raise typer.BadParameter("choose one of --json, --jsonl and --csv")
        with store.open(db, readonly=True) as database:
            found = database.versions(scene)
        if json_out:
            print_json([v.to_dict() for v in found])
        elif jsonl_out or csv_out:
            print_rows([v.to_dict() for v in found], jsonl=jsonl_out)
        elif not found:
            _say(f"{db} has no versions yet")
        else:
            _table(f"versions in {db}", _version_columns(), _version_rows(found), right=("id", "parent", "nodes"))

    @app.command("show")
    def show_cmd(db: DbArg, ref: RefArg, node: Annotated[int | None, typer.Argument(
            help="A node id: show this node instead of the version.")] = None, json_out: JsonOpt = False) -> None:
        """Show a version (metadata, node counts per level) or one of its nodes."""
        from lego_graph import store

        with store.open(db, readonly=True) as database:
            version = database.resolve(ref)
            graph = database.checkout(version.id) if node is not None else None
        if node is None:
            if json_out:
                print_json(version.to_dict())
                return
            _table(f"version {version.id} of {version.scene}", _version_columns(), _version_rows([version]),
                   right=("id", "parent", "nodes"))
            levels = version.stats.get("levels", {})
            _table("nodes per level (1 = coarsest)", ["level", "nodes"], [[lv, n] for lv, n in levels.items()],
                   right=("level", "nodes"))
            if version.params:
                _table("build parameters", ["name", "value"], [[k, v] for k, v in version.params.items()])
            return
        from lego_graph.export import node_detail

        record = node_detail(graph, node, f"version {version.id}")
        if json_out:
            print_json({"version": version.id, "scene": version.scene, "node": record})
            return
        rows = [[k, v] for k, v in record.items() if k not in ("best_views",)]
        rows.append(["best_views", "; ".join(f"view {v['view']} ({v['name']}) S={v['score']:.3g}"
                                             for v in record["best_views"]) or "-"])
        _table(f"node {node} of {version.scene}@{version.id}", ["field", "value"], rows)

    @app.command("diff")
    def diff_cmd(db: DbArg, a: Annotated[str, typer.Argument(help="The older version (ref).")],
                 b: Annotated[str, typer.Argument(help="The newer version (ref).")],
                 threshold: Annotated[float, typer.Option(
                     "--threshold", help="Membership IoU in (0, 1] needed to match a node of A with one of B.")] = 0.5,
                 json_out: JsonOpt = False) -> None:
        """Nodes and edges added, removed and changed from A to B (nodes matched by Gaussian-membership IoU)."""
        from lego_graph import store

        with store.open(db, readonly=True) as database:
            d = database.diff(a, b, threshold)
        if json_out:
            print_json(d.to_dict())
            return
        s = d.summary()
        _table(f"diff {d.a} -> {d.b} (IoU >= {d.threshold:g})", ["what", "added", "removed", "changed", "unchanged"],
               [["nodes", s["nodes"]["added"], s["nodes"]["removed"], s["nodes"]["changed"], s["nodes"]["unchanged"]],
                *[[f"{k} edges", v["added"], v["removed"], "", ""] for k, v in s["edges"].items()]],
               right=("added", "removed", "changed", "unchanged"))
        _say(f"added (ids in {d.b}): {_ids(d.added.tolist())}")
        _say(f"removed (ids in {d.a}): {_ids(d.removed.tolist())}")
        changed = [f"{x}->{y} ({', '.join(f)})" for (x, y), f in sorted(d.changed.items())]
        _say(f"changed: {_ids(changed, 10)}")

    @app.command("tag")
    def tag_cmd(db: DbArg, ref: RefArg, name: Annotated[str, typer.Argument(help="The tag name (unique in the scene).")],
                json_out: JsonOpt = False) -> None:
        """Name a version with a tag (refused if the scene already has that tag)."""
        from lego_graph import store

        with store.open(db) as database:
            version = database.tag(ref, name)
        if json_out:
            print_json(version.to_dict())
        else:
            _say(f"tagged version {version.id} of {version.scene} as {name} ({version.scene}@{name})")

    @app.command("export")
    def export_cmd(db: DbArg, ref: RefArg = "latest",
                   out: Annotated[Path | None, typer.Option(
                       "--out", "-o", help="The file to write (default: stdout).")] = None,
                   fmt: Annotated[str, typer.Option(
                       "--format", "-f", help="json (the lossless lego-graph format), node-link (networkx JSON), "
                                              "graphml, or summary (compact, for agents).")] = "json",
                   with_embeddings: Annotated[bool, typer.Option(
                       "--with-embeddings", help="Include the node embeddings (base64 float32).")] = False,
                   with_members: Annotated[bool, typer.Option(
                       "--with-members", help="Include each node's Gaussian ids (base64 uint32).")] = False,
                   max_tokens: Annotated[int | None, typer.Option(
                       "--max-tokens", min=1, help="summary: cut to N tokens (characters / 4), by level then size.")] = None,
                   level: Annotated[int | None, typer.Option(
                       "--level", min=1, help="summary: keep levels 1..K.")] = None,
                   around: Annotated[int | None, typer.Option(
                       "--around", min=0, help="summary: keep the neighbourhood of this node.")] = None,
                   hops: Annotated[int, typer.Option(
                       "--hops", min=0, help="summary: with --around, how many edges away.")] = 1,
                   json_out: JsonOpt = False) -> None:
        """Write a version to a file or stdout (json, node-link, graphml or summary); a file appears
        only when complete."""
        from lego_graph import export, store
        from lego_graph.summary import dumps, summary

        formats = (*export.EXPORT_FORMATS, "summary")
        if fmt not in formats:
            raise typer.BadParameter(f"choose one of {', '.join(formats)}", param_hint="--format")
        if fmt != "summary":
            given = [o for o, v in (("--max-tokens", max_tokens), ("--level", level), ("--around", around)) if v is not None]
            if given:
                raise typer.BadParameter(f"{', '.join(given)} apply only to --format summary", param_hint="--format")
        elif with_embeddings or with_members:
            raise typer.BadParameter("a summary holds no embeddings or members: use --format json", param_hint="--format")
        if out is not None and out.resolve() in {Path(f"{db.resolve()}{suffix}") for suffix in ("", "-wal", "-shm")}:
            raise typer.BadParameter(f"{out} is the database being exported (or its journal): choose another file",
                                     param_hint="--out")
        if json_out and out is None:
            raise typer.BadParameter("--json reports on a written file: give --out", param_hint="--json")
        with store.open(db, readonly=True) as database:
            version = database.resolve(ref)
            graph = database.checkout(version.id)
        if fmt == "summary":
            text = dumps(summary(graph, scene=version.scene, version=version.id, max_tokens=max_tokens, level=level,
                                 around=around, hops=hops)) + "\n"
        else:
            text = export.render(graph, fmt, scene=version.scene, message=version.message, params=dict(version.params),
                                 with_embeddings=with_embeddings, with_members=with_members)
        if out is None:
            sys.stdout.write(text)
            return
        export.write_atomic(out, text)
        info = {"version": version.id, "scene": version.scene, "format": fmt, "out": str(out),
                "bytes": len(text.encode("utf-8")), "nodes": len(graph)}
        if json_out:
            print_json(info)
        else:
            _say(f"wrote {version.scene}@{version.id} ({len(graph)} nodes) to {out} as {fmt}")

    @app.command("import")
    def import_cmd(file: Annotated[Path, typer.Argument(help="A lego-graph JSON file (see `export`).")],
                   db: Annotated[Path, typer.Option("--db", help="The database (created if it does not exist).")],
                   scene: Annotated[str | None, typer.Option(
                       "--scene", help="Scene name (default: the file's).")] = None,
                   message: Annotated[str | None, typer.Option(
                       "--message", "-m", help="Version message (default: the file's).")] = None,
                   json_out: JsonOpt = False, quiet: QuietOpt = False) -> None:
        """Validate a lego-graph JSON file and commit it as a new version (nothing is written if it is bad)."""
        from lego_graph import export, store
        from lego_graph.errors import FormatError

        doc = export.read_json(file)
        name = scene if scene is not None else doc.scene
        if name is None:
            raise FormatError(f"{file} names no scene: pass --scene NAME")
        store.check_name(name, "scene name")
        created = not db.exists()
        database = store.open(db, create=True)
        try:
            version = database.commit(name, doc.graph, doc.message if message is None else message, doc.params,
                                      quiet=quiet)
        except BaseException:
            database.close()
            if created:
                for suffix in ("", "-wal", "-shm"):
                    Path(f"{db}{suffix}").unlink(missing_ok=True)
            raise
        database.close()
        if json_out:
            print_json(version.to_dict())
        else:
            _say(f"imported {file} as version {version.id} of {version.scene} ({len(doc.graph)} nodes) into {db}")
            if not any(len(doc.graph.embedding_matrix(m)[0]) for m in doc.graph.embedding_dims):
                warnings.warn("it holds no node embeddings, so text queries need a file exported with --with-embeddings")

    @app.command("delete")
    def delete_cmd(db: DbArg, ref: RefArg, reparent: Annotated[bool, typer.Option(
            "--reparent", help="Re-parent the versions whose parent it is onto its own parent.")] = False,
            json_out: JsonOpt = False) -> None:
        """Delete a version (refused while another version names it as parent, unless --reparent)."""
        from lego_graph import store

        with store.open(db) as database:
            done = database.delete(ref, reparent=reparent)
        if json_out:
            print_json({"deleted": done.version.to_dict(), "reparented": list(done.reparented), "tags": list(done.tags)})
            return
        _say(f"deleted version {done.version.id} of {done.version.scene}"
             + (f" and its tags {', '.join(done.tags)}" if done.tags else "")
             + (f"; re-parented {_ids(done.reparented)} onto {done.version.parent}" if done.reparented else "")
             + " (run `vacuum` to reclaim the space)")

    @app.command("vacuum")
    def vacuum_cmd(db: DbArg, json_out: JsonOpt = False) -> None:
        """Reclaim the space of deleted versions (rewrites the file)."""
        from lego_graph import store

        with store.open(db) as database:
            sizes = database.vacuum()
        if json_out:
            print_json(sizes)
        else:
            _say(f"{db}: {sizes['before']:,} -> {sizes['after']:,} bytes")

    @app.command("repair")
    def repair_cmd(db: DbArg, json_out: JsonOpt = False, quiet: QuietOpt = False) -> None:
        """Check the file and store every index that is missing, corrupt or not built yet (writes it)."""
        from lego_graph import store

        with store.open(db) as database:
            report = database.repair(quiet=quiet)
        if json_out:
            print_json(report)
        elif not report["rebuilt"]:
            _say(f"{db}: integrity ok, every index sound")
        else:
            _say(f"{db}: integrity ok; stored {len(report['rebuilt'])} rebuilt index(es): "
                 + "; ".join(f"version {r['version']} {r['model']} ({r['problem']})" for r in report["rebuilt"]))
