"""`lego batch MANIFEST --db DB`: build many scenes in parallel on Ray and commit them to one database."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from lego_cli._common import JsonOpt, PaperOpt, QuietOpt, SetOpt, print_json

__all__ = ["register"]


def batch(
    manifest: Annotated[Path, typer.Argument(
        help="Text file: one scene folder (or glob) a line, then KEY=VALUE options.")],
    db: Annotated[Path, typer.Option("--db", help="Database every scene is committed to (created if absent).")],
    address: Annotated[Optional[str], typer.Option(
        "--address", help="Ray cluster to run on (e.g. ray://head:10001 or auto); default a local cluster.")] = None,
    workers: Annotated[Optional[int], typer.Option(
        "--workers", help="Scenes built at once on the local cluster (default: one per CPU).")] = None,
    cpus_per_scene: Annotated[float, typer.Option(
        "--cpus-per-scene", help="CPUs each scene's task asks Ray for (its torch threads); default 1.")] = 1.0,
    gpus_per_scene: Annotated[float, typer.Option(
        "--gpus-per-scene", help="GPUs each scene's task asks Ray for (0.5 shares a GPU between two).")] = 0.0,
    paper: PaperOpt = False,
    set_: SetOpt = None,
    json_out: JsonOpt = False,
    quiet: QuietOpt = False,
) -> None:
    """Build every scene of MANIFEST, each one a Ray task, and commit each graph to DB from here.

    MANIFEST: one scene folder (or glob) a line, then KEY=VALUE options: scene, run-dir, masks, encoder,
    gaussians, downscale, iterations, train-seed, or a setting STAGE.FIELD=VALUE; --paper and --set apply
    to every line, a line's own options win.

    A rerun skips each scene's finished stages and reuses its version when nothing changed; a scene
    whose photos or masks changed reruns the stages that read them and commits a new version, reported
    with its diff against the previous one. A scene that fails is reported and stops no other: the
    exit code is then 1 (bad input, checked before any work, is exit code 2).
    """
    from lego.batch import read_manifest, run_batch

    jobs = read_manifest(manifest, paper=paper, settings=set_ or [])
    outcomes = run_batch(jobs, db, address=address, workers=workers, cpus_per_scene=cpus_per_scene,
                         gpus_per_scene=gpus_per_scene,
                         progress=None if quiet else (lambda text: typer.echo(text, err=True)))
    counts = {s: sum(o.status == s for o in outcomes) for s in ("committed", "unchanged", "failed")}
    if json_out:
        print_json({"db": str(db), **counts, "scenes": [o.to_json() for o in outcomes]})
    else:
        for o in outcomes:
            typer.echo(o.line())
        typer.echo(f"{len(outcomes)} scenes: {counts['committed']} committed, {counts['unchanged']} unchanged, "
                   f"{counts['failed']} failed ({db})")
    if counts["failed"]:
        raise typer.Exit(1)


def register(app: typer.Typer) -> None:
    app.command("batch")(batch)
