"""`lego build`: run the whole pipeline on a scene directory and commit the graph to a database."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from lego_cli._common import JsonOpt, PaperOpt, QuietOpt, SetOpt, print_json


def build(
    scene_dir: Annotated[Optional[Path], typer.Argument(
        help="Scene directory (transforms.json / COLMAP / lego synth output); leave it out (or give a PLY) to "
             "build a bare Gaussian PLY from views rendered from it (--gaussians, --out-scene).")] = None,
    db: Annotated[Optional[Path], typer.Option("--db", help="Database to commit the graph to (created if absent).")] = None,
    scene: Annotated[Optional[str], typer.Option("--scene", help="Scene name in the database (default: folder name).")] = None,
    masks: Annotated[str, typer.Option("--masks", help="files | files:DIR | synthetic | sam-onnx:DIR | classical.")] = "files",
    encoder: Annotated[str, typer.Option("--encoder", help="clip-onnx:DIR | synthetic | none (structure only, no "
                                         "embeddings) | NAME[:ARG] (a plugin: entry-point group lego_graph.encoders).")
                       ] = "synthetic",
    run_dir: Annotated[Optional[Path], typer.Option("--run-dir", help="Stage outputs and manifests (default SCENE_DIR/lego-run).")] = None,
    gaussians: Annotated[Optional[Path], typer.Option("--gaussians", help="Gaussian PLY to use instead of the scene's own.")] = None,
    downscale: Annotated[int, typer.Option("--downscale", help="Integer image downscale factor.")] = 1,
    iterations: Annotated[Optional[int], typer.Option("--iterations", help="Feature-learning iterations (default 10000).")] = None,
    train_seed: Annotated[int, typer.Option("--train-seed", help="Seed of feature training and of the tree's samples.")] = 0,
    vocabulary: Annotated[Optional[Path], typer.Option("--vocabulary", help="Text file, one label per line: zero-shot node labels.")] = None,
    message: Annotated[str, typer.Option("--message", "-m", help="Version message.")] = "",
    out_scene: Annotated[Optional[Path], typer.Option(
        "--out-scene", help="Bare PLY: the scene folder its rendered views go to (default ./<PLY name>-scene).")] = None,
    cameras: Annotated[Optional[str], typer.Option(
        "--cameras", help="Bare PLY: auto (detect) | orbit | inside | a transforms.json.")] = None,
    views: Annotated[Optional[int], typer.Option("--views", help="Bare PLY: views of an orbit/inside rig (24).")] = None,
    size: Annotated[Optional[str], typer.Option("--size", help="Bare PLY: WIDTHxHEIGHT of the views (640x480).")] = None,
    paper: PaperOpt = False,
    set_: SetOpt = None,
    json_out: JsonOpt = False,
    quiet: QuietOpt = False,
) -> None:
    """Build the leveled, language-grounded scene graph of SCENE_DIR (Sec 3.1-3.3) and commit it."""
    from dataclasses import replace

    from lego.errors import ConfigError
    from lego.config import BUILD_STAGES, resolve
    from lego.pipeline import build_scene

    if scene_dir is None or (scene_dir.suffix.lower() == ".ply" and scene_dir.is_file()):
        scene_dir, gaussians = bare_field_scene(scene_dir, gaussians, out_scene, cameras, views, size, quiet)
    elif any(v is not None for v in (out_scene, cameras, views, size)):
        raise ConfigError("--out-scene, --cameras, --views and --size are for a bare PLY (no scene folder): "
                          f"{scene_dir} has its own cameras and images")
    words = None
    if vocabulary is not None:
        try:
            words = [w.strip() for w in vocabulary.read_text().splitlines() if w.strip()]
        except OSError as exc:
            raise ConfigError(f"cannot read vocabulary {vocabulary}: {exc.strerror}") from None

    def adjust(options):
        options = replace(options, masks=masks, encoder=encoder, downscale=downscale, vocabulary=words,
                          gaussians=str(gaussians) if gaussians else None).with_train_seed(train_seed)
        if iterations is None:
            return options
        return replace(options, features=replace(options.features, iterations=iterations))

    options = resolve(paper, set_, BUILD_STAGES, adjust).build
    result = build_scene(scene_dir, db=db, scene=scene, message=message, options=options, run_dir=run_dir,
                         quiet=quiet)
    if json_out:
        print_json(result.to_json())
        return
    stages = ", ".join(f"{r.stage} {'reused' if r.skipped else f'{r.seconds:.1f} s'}" for r in result.stages)
    typer.echo(f"stages: {stages}", err=True)
    stats = result.graph.stats()
    typer.echo(f"graph: {stats['n_nodes']} nodes at levels {stats['levels']}, edges {stats['n_edges']}", err=True)
    if "coverage" in stats:
        cov = stats["coverage"]
        typer.echo(f"coverage: {cov['gaussians']:.1%} of the Gaussians in a level-1 segment"
                   + (f" ({cov['opacity']:.1%} of the opacity)" if "opacity" in cov else ""), err=True)
    if result.version is not None:
        how = "unchanged, reusing" if result.reused_version else "committed"
        typer.echo(f"{how} version {result.version.id} of scene {result.version.scene!r} in {db}", err=True)
    typer.echo(f"run directory: {result.run_dir}", err=True)


def bare_field_scene(ply: Path | None, gaussians: Path | None, out_scene: Path | None, cameras: str | None,
                     views: int | None, size: str | None, quiet: bool) -> tuple[Path, Path]:
    """(scene folder, field) for a build of a bare PLY: its rig's views rendered into `out_scene`."""
    from lego.errors import ConfigError
    from lego.render.field_scene import write_field_scene
    from lego_cli.scene_cmds import parse_size

    if ply is not None and gaussians is not None:
        raise ConfigError(f"give the field once: {ply} as the argument or --gaussians {gaussians}")
    field = ply if ply is not None else gaussians
    if field is None:
        raise ConfigError("give a scene folder, or a bare Gaussian PLY with --gaussians FIELD.ply")
    if not field.is_file():
        raise ConfigError(f"--gaussians {field}: no such file")
    out = out_scene if out_scene is not None else Path(f"{field.stem}-scene")
    made = write_field_scene(field, out, cameras=cameras or "auto", n_views=24 if views is None else views,
                             size=parse_size(size or "640x480"), quiet=quiet)
    how = "reusing the views in" if made.reused else "rendered its views into"
    typer.echo(f"cameras: {made.cameras}; {how} {made.root}", err=True)
    return made.root, field


def register(app: typer.Typer) -> None:
    app.command("build")(build)
