"""`lego eval scene SCENE_DIR` (shorthand `lego eval SCENE_DIR`): score a whole build end to end."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from lego_cli._common import JsonOpt, default_command, print_json


def scene(
    scene_dir: Annotated[Path, typer.Argument(help="A synthetic scene directory that `lego build` has run on.")],
    db: Annotated[Optional[Path], typer.Option("--db", help="Database holding the built graph (default: the run's graph).")] = None,
    ref: Annotated[Optional[str], typer.Option("--ref", help="Version to score (default: the latest of the scene named like SCENE_DIR, or of the database's only scene); it must be a build of SCENE_DIR.")] = None,
    run_dir: Annotated[Optional[Path], typer.Option("--run-dir", help="The build's run directory (default SCENE_DIR/lego-run).")] = None,
    queries: Annotated[Optional[int], typer.Option("--queries", min=1, help="At most this many generated queries (default: all).")] = None,
    beam: Annotated[Optional[int], typer.Option("--beam", min=1, help="Beam width of Chain-of-Retrieval.")] = None,
    json_out: JsonOpt = False,
) -> None:
    """Level view consistency, per-level mIoU, and compound-query accuracy/mIoU with and without CoR."""
    from lego.eval.scene import evaluate_scene

    if db is not None and not db.exists():
        from lego_graph.errors import DatabaseNotFound

        raise DatabaseNotFound(f"database {db} does not exist")
    report = evaluate_scene(scene_dir, db=db, ref=ref, run_dir=run_dir, n_queries=queries, beam=beam)
    if json_out:
        print_json(report)
        return
    from rich.console import Console
    from rich.table import Table

    console = Console()
    g = report["graph"]
    console.print(f"graph: version {g['version']} of {g['scene']} in {g['db']}" if "db" in g else f"graph: {g['run_dir']}")
    lv = report["levels"]
    t = Table(title="Levels (Sec 3.1)")
    for col in ("method", "view consistency", "level agreement (AMI)", "masks"):
        t.add_column(col)
    for name, m in lv.items():
        t.add_row(name, f"{m['view_consistency']:.3f}", f"{m['level_agreement']:.3f}", str(m["n_masks"]))
    console.print(t)
    seg = report["segments"]
    cov = report["coverage"]
    t = Table(title=f"Segments (Sec 3.2): tree depth {seg['tree_depth']} / ground truth {seg['gt_depth']}, "
                    f"coverage {cov['gaussians']:.1%} of the Gaussians ({cov['opacity']:.1%} of the opacity)")
    for col in ("level", "3D mIoU", "2D mIoU", "clusters", "GT nodes"):
        t.add_column(col)
    for s in seg["levels"]:
        t.add_row(str(s["level"]), f"{s['miou3d']:.3f}", f"{s['miou2d']:.3f}", str(s["clusters"]), str(s["gt_nodes"]))
    console.print(t)
    qs = report["queries"]["summary"]
    t = Table(title=f"{qs['queries']} compound queries (Table 4 analogue)")
    for col in ("method", "mIoU", "accuracy"):
        t.add_column(col)
    t.add_row("LEGO w/o CoR (flat)", f"{qs['flat']['mIoU']:.3f}", f"{qs['flat']['accuracy']:.3f}")
    t.add_row("LEGO (CoR)", f"{qs['cor']['mIoU']:.3f}", f"{qs['cor']['accuracy']:.3f}")
    console.print(t)


def register(app: typer.Typer) -> None:
    app.command("scene")(scene)
    default_command(app, "scene", lambda arg: Path(arg).is_dir())
