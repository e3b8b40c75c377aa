"""`lego fit`: train an RGB 3D Gaussian Splatting field from a scene's photos and write an INRIA PLY."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from lego_cli._common import JsonOpt, QuietOpt, err_console, print_json

__all__ = ["register"]

LONG_SIDE = 320  # px: the automatic --downscale brings every view's long side to at most this


def _check_out(out: Path, overwrite: bool) -> None:
    from lego.errors import ConfigError

    if out.suffix.lower() != ".ply":
        raise ConfigError(f"--out {out}: the output is an INRIA Gaussian PLY, give a path ending in .ply")
    if out.is_dir():
        raise ConfigError(f"--out {out} is a folder; give the path of the PLY to write")
    if out.exists() and not overwrite:
        raise ConfigError(f"--out {out} exists; pass --overwrite to replace it")


def fit(
    scene_dir: Annotated[Path, typer.Argument(help="Scene directory (transforms.json / COLMAP / lego synth output).")],
    out: Annotated[Path, typer.Option("--out", "-o", help="The Gaussian PLY to write (INRIA layout).")],
    iterations: Annotated[int, typer.Option("--iterations", help="Optimisation steps (paper: 30000).")] = 3000,
    downscale: Annotated[Optional[int], typer.Option(
        "--downscale", help=f"Integer image downscale factor (default: long side <= {LONG_SIDE} px).")] = None,
    sh_degree: Annotated[int, typer.Option("--sh-degree", help="Spherical-harmonic degree of the field, 0..3.")] = 3,
    max_gaussians: Annotated[int, typer.Option("--max-gaussians", help="Cap on the number of Gaussians.")] = 50_000,
    seed: Annotated[int, typer.Option("--seed", help="Random seed (initialisation, views, backgrounds).")] = 0,
    backend: Annotated[str, typer.Option("--backend", help="Rasterizer: auto | torch | gsplat (gsplat needs CUDA).")] = "auto",
    overwrite: Annotated[bool, typer.Option("--overwrite", help="Replace --out if it exists.")] = False,
    json_out: JsonOpt = False,
    quiet: QuietOpt = False,
) -> None:
    """Train an RGB 3DGS field on SCENE_DIR's photos (Kerbl et al. 2023) and write it as a PLY.

    The PLY feeds `lego build SCENE_DIR --gaussians FIELD.ply` and `lego render FIELD.ply`.
    """
    import torch

    from lego.errors import ConfigError
    from lego.config import FitConfig
    from lego.fit import auto_downscale, downscaled_record, fit_gaussians
    from lego.scene.loaders import load_scene
    from lego.scene.ply import write_ply

    _check_out(out, overwrite)
    if downscale is not None and downscale < 1:
        raise ConfigError(f"--downscale must be an integer >= 1, got {downscale}")
    device = "cuda" if backend != "torch" and torch.cuda.is_available() else "cpu"
    config = FitConfig(iterations=iterations, sh_degree=sh_degree, max_gaussians=max_gaussians, seed=seed,
                       backend=backend, device=device)
    record = load_scene(scene_dir)
    record = downscaled_record(record, auto_downscale(record.cameras, LONG_SIDE) if downscale is None else downscale)
    gaussians, report = fit_gaussians(record, config, quiet=quiet)
    write_ply(out, gaussians)
    info = {"out": str(out), "scene": str(scene_dir), "downscale": record.downscale, **report.to_json()}
    if json_out:
        print_json(info)
    elif not quiet:
        err_console().print(
            f"wrote {out}: {report.gaussians} Gaussians (from {report.initial_gaussians}, {report.init}) after "
            f"{report.iterations} iterations on {report.views} views at {report.image_size[0]}x{report.image_size[1]}; "
            f"training-view PSNR {report.psnr:.2f} dB, loss {report.loss:.4f}, {report.seconds:.0f} s"
        )


def register(app: typer.Typer) -> None:
    app.command("fit")(fit)
