"""`lego demo`: synthesise the default scene, build and commit its graph, answer example queries."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from lego_cli._common import JsonOpt, PaperOpt, QuietOpt, SetOpt, print_json


def demo(
    out: Annotated[Path, typer.Option("--out", help="Folder for the scene, run, database and pictures.")] = Path("demo-out"),
    preset: Annotated[str, typer.Option("--preset", help="Synthetic preset: tabletop | room | tiny.")] = "tabletop",
    seed: Annotated[int, typer.Option("--seed", help="Scene seed.")] = 0,
    train_seed: Annotated[int, typer.Option("--train-seed", help="Seed of feature training and of the tree's samples.")] = 0,
    resolution: Annotated[Optional[int], typer.Option("--resolution", help="Image size (default: the preset's).")] = None,
    iterations: Annotated[Optional[int], typer.Option("--iterations", help="Feature-learning iterations (default "
                                                            "5000, half of a full build's: lego.demo.DEMO_ITERATIONS).")] = None,
    sam_profile: Annotated[str, typer.Option("--sam-profile", help="Simulated SAM: clean | mild | realistic | harsh "
                                                                 "(as lego synth).")] = "realistic",
    encoder_profile: Annotated[str, typer.Option("--encoder-profile", help="Simulated encoder: clean | mild | "
                                                                         "realistic | harsh (as lego synth).")] = "realistic",
    overwrite: Annotated[bool, typer.Option("--overwrite", help="Replace an existing --out folder's scene.")] = False,
    paper: PaperOpt = False,
    set_: SetOpt = None,
    json_out: JsonOpt = False,
    quiet: QuietOpt = False,
) -> None:
    """Run the whole system on the embedded synthetic default and show what it answers."""
    from lego.config import BUILD_STAGES, resolve
    from lego.demo import demo_options, run_demo

    settings = resolve(paper, set_, (*BUILD_STAGES, "query"), lambda o: demo_options(o, iterations, train_seed))
    result = run_demo(out, preset=preset, seed=seed, resolution=resolution, settings=settings,
                      sam_profile=sam_profile, encoder_profile=encoder_profile, overwrite=overwrite, quiet=quiet)
    if json_out:
        print_json(result.to_json())
        return
    from rich.console import Console
    from rich.table import Table

    table = Table(title="Queries on the demo scene", show_lines=False)
    for col in ("query", "mode", "answer: node (level)", "score", "ground truth (IoU)", "ok"):
        table.add_column(col)
    for a in result.answers:
        if a["nodes"] is None:
            table.add_row(a["query"], a["mode"], "-", "-", "-", "no")
            continue
        gt = ", ".join(f"{g['label']} ({g['iou']:.2f})" for g in a["ground_truth"])
        nodes = ", ".join(str(n) for n in a["nodes"])
        table.add_row(a["query"], a["mode"], f"{nodes} ({a['level']})", f"{a['score']:.3f}", gt,
                      "yes" if a["ok"] else "no")
    console = Console()
    console.print(table)
    console.print(f"pictures: {', '.join(result.pictures)}")
    console.print(f"wall time: {result.seconds['total']:.0f} s ({', '.join(f'{k} {v:.0f} s' for k, v in result.seconds.items() if k != 'total')})")
    console.print(f'next: lego-query {result.db} "the handle of the mug"')
    console.print(f"score it: lego eval scene {result.out / 'scene'} --db {result.db} --run-dir {result.out / 'run'}")


def register(app: typer.Typer) -> None:
    app.command("demo")(demo)
