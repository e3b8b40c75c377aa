"""`lego eval scene SCENE_DIR` (shorthand `lego eval SCENE_DIR`): score a whole build end to end."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from lego_cli._common import JsonOpt, PaperOpt, SetOpt, default_command, print_json


def scene(
    scene_dir: Annotated[Path, typer.Argument(help="A synthetic scene directory that `lego build` has run on.")],
    db: Annotated[Optional[Path], typer.Option("--db", help="Database holding the built graph (default: the run's graph).")] = None,
    ref: Annotated[Optional[str], typer.Option("--ref", help="Version to score (default: the latest of the scene named like SCENE_DIR, or of the database's only scene); it must be a build of SCENE_DIR.")] = None,
    run_dir: Annotated[Optional[Path], typer.Option("--run-dir", help="The build's run directory (default SCENE_DIR/lego-run).")] = None,
    queries: Annotated[Optional[int], typer.Option("--queries", min=1, help="At most this many generated queries (default: all).")] = None,
    query_seed: Annotated[int, typer.Option("--query-seed", help="Seed of the generated queries' phrasings and words.")] = 0,
    paper: PaperOpt = False,
    set_: SetOpt = None,
    json_out: JsonOpt = False,
) -> None:
    """Level view consistency against two baselines, per-level 3D mIoU over every Gaussian with precision
    and recall, and query mIoU/accuracy with and without CoR with the no-match precision and recall.
    The build's stages ran with its own settings (`lego build --paper/--set`, recorded in the report);
    --paper and --set here reach the query stage, e.g. --set query.beam=16."""
    from lego.config import resolve
    from lego.eval.scene import evaluate_scene

    if db is not None and not db.exists():
        from lego_graph.errors import DatabaseNotFound

        raise DatabaseNotFound(f"database {db} does not exist")
    settings = resolve(paper, set_, ("query",))
    report = evaluate_scene(scene_dir, db=db, ref=ref, run_dir=run_dir, n_queries=queries, query=settings.query,
                            query_seed=query_seed)
    report["settings"] = {**report["settings"], **settings.record()}
    if json_out:
        print_json(report)
        return
    from rich.console import Console
    from rich.table import Table

    console = Console()
    g = report["graph"]
    console.print(f"graph: version {g['version']} of {g['scene']} in {g['db']}" if "db" in g else f"graph: {g['run_dir']}")
    lv = report["levels"]
    margin = lv["lego"]["view_consistency"] - max(lv["granularity"]["view_consistency"], lv["scale"]["view_consistency"])
    t = Table(title="Levels (Sec 3.1) against the granularity and scale baselines",
              caption=f"view consistency of the level stage over the better baseline: {margin:+.3f}")
    for col in ("method", "view consistency", "level agreement (AMI)", "masks"):
        t.add_column(col)
    for name, m in lv.items():
        t.add_row(name, f"{m['view_consistency']:.3f}", f"{m['level_agreement']:.3f}", str(m["n_masks"]))
    console.print(t)
    seg = report["segments"]
    cov = report["coverage"]
    t = Table(title=f"Segments (Sec 3.2): tree depth {seg['tree_depth']} / ground truth {seg['gt_depth']}, "
                    f"coverage {cov['gaussians']:.1%} of the Gaussians ({cov['opacity']:.1%} of the opacity), "
                    f"{seg['clustered']:.1%} clustered",
              caption="3D mIoU, precision and recall (IoU >= 0.5) over every Gaussian; clustered: the 3D mIoU "
                      "over the clustered Gaussians only")
    for col in ("level", "3D mIoU", "precision", "recall", "clustered", "2D mIoU", "clusters", "GT nodes"):
        t.add_column(col)
    for s in seg["levels"]:
        t.add_row(str(s["level"]), f"{s['miou3d']:.3f}", f"{s['precision']:.3f}", f"{s['recall']:.3f}",
                  f"{s['miou3d_clustered']:.3f}", f"{s['miou2d']:.3f}", str(s["clusters"]), str(s["gt_nodes"]))
    t.add_row("mean", f"{seg['mean_miou3d']:.3f}", f"{seg['mean_precision']:.3f}", f"{seg['mean_recall']:.3f}",
              f"{seg['mean_miou3d_clustered']:.3f}", f"{seg['mean_miou2d']:.3f}", "", "")
    console.print(t)
    qs = report["queries"]["summary"]
    t = Table(title=f"{qs['queries']} queries ({qs['negatives']} with no right answer; Table 4 analogue), "
                    f"{qs['parsed_as_generated']:.1%} parsed as meant",
              caption="mIoU and accuracy over every Gaussian on the positives; FP: negatives answered; "
                      "clustered: the mIoU over the clustered Gaussians only")
    for col in ("method", "mIoU", "accuracy", "FP", "no-match precision", "no-match recall", "clustered"):
        t.add_column(col)
    for name, key in (("LEGO w/o CoR (flat)", "flat"), ("LEGO (CoR)", "cor")):
        m = qs[key]
        t.add_row(name, f"{m['mIoU']:.3f}", f"{m['accuracy']:.3f}", str(m["false_positives"]),
                  f"{m['no_match_precision']:.3f}", f"{m['no_match_recall']:.3f}", f"{m['mIoU_clustered']:.3f}")
    console.print(t)

def register(app: typer.Typer) -> None:
    app.command("scene")(scene)
    default_command(app, "scene", lambda arg: Path(arg).is_dir())
