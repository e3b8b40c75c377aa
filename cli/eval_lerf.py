"""`lego eval lerf SCENE --labels DIR --db DB`: the LERF-OVS protocol on a committed graph."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from lego_cli._common import JsonOpt, print_json


def lerf(
    scene_dir: Annotated[Path, typer.Argument(help="The scene the graph was built from (cameras and field).")],
    labels: Annotated[Path, typer.Option("--labels", help="Folder of LERF-OVS label JSON files, one per frame.")],
    db: Annotated[Path, typer.Option("--db", help="Database holding the built graph.")],
    ref: Annotated[Optional[str], typer.Option("--ref", help="Version to score (default: the latest of the scene "
                                                            "named like SCENE_DIR, or of the database's only scene).")] = None,
    gaussians: Annotated[Optional[Path], typer.Option("--gaussians", help="The field the graph was built from, when "
                                                                         "the scene does not hold it.")] = None,
    json_out: JsonOpt = False,
) -> None:
    """Text-queried segmentation mIoU and localisation accuracy at the labelled frames (LERF-OVS, Supp B)."""
    from lego.eval.lerf import evaluate_lerf
    from lego.eval.scene import checkout_build

    graph, source = checkout_build(db, ref, scene_dir)
    report = {"graph": source, **evaluate_lerf(graph, scene_dir, labels, gaussians=gaussians)}
    if json_out:
        print_json(report)
        return
    from rich.console import Console
    from rich.table import Table

    t = Table(title=f"LERF-OVS: {report['queries']} queries on {report['frames']} frames, version "
                    f"{source['version']} of {source['scene']}")
    for col in ("frame", "category", "IoU", "located", "level"):
        t.add_column(col)
    for r in report["results"]:
        t.add_row(r["frame"], r["category"], f"{r['iou']:.3f}", "yes" if r["hit"] else "no", str(r["level"]))
    console = Console()
    console.print(t)
    console.print(f"mIoU {report['mIoU']:.4f}, localisation accuracy {report['localization_accuracy']:.4f}")


def register(app: typer.Typer) -> None:
    app.command("lerf")(lerf)
