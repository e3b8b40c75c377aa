"""`lego fit`: train an RGB 3D Gaussian Splatting field from a scene's photos and write an INRIA PLY."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from lego_cli._common import JsonOpt, QuietOpt, out_console, print_json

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
    holdout: Annotated[int, typer.Option(
        "--holdout", help="Hold every Nth view (0, N, 2N, ...) out of training for evaluation; 0 = train on all.")] = 8,
    eval_views: Annotated[int, typer.Option(
        "--eval-views", help="Held-out views rendered per evaluation (evenly spaced); 0 = no evaluation.")] = 4,
    eval_every: Annotated[int, typer.Option(
        "--eval-every", help="Also evaluate every N iterations during training (a PSNR curve); 0 = at the end only.")] = 0,
    eval_train: Annotated[bool, typer.Option(
        "--eval-train", help="Also render every training view at the end (training loss and PSNR).")] = False,
    max_minutes: Annotated[Optional[float], typer.Option(
        "--max-minutes", help="Stop the optimisation after this many minutes of it (the schedule stays that of --iterations).")] = None,
    seed: Annotated[int, typer.Option("--seed", help="Random seed (initialisation, views, backgrounds).")] = 0,
    backend: Annotated[str, typer.Option("--backend", help="Rasterizer: auto | torch | gsplat (gsplat needs CUDA).")] = "auto",
    overwrite: Annotated[bool, typer.Option("--overwrite", help="Replace --out if it exists.")] = False,
    json_out: JsonOpt = False,
    quiet: QuietOpt = False,
) -> None:
    """Train an RGB 3DGS field on SCENE_DIR's photos (Kerbl et al. 2023) and write it as a PLY.

    The results (held-out PSNR, Gaussians, times) go to stdout, progress to stderr. The PLY feeds
    `lego build SCENE_DIR --gaussians FIELD.ply` and `lego render FIELD.ply`.
    """
    import torch

    from lego.errors import ConfigError
    from lego.config import FitConfig
    from lego.fit import auto_downscale, downscaled_record, fit_gaussians, split_views
    from lego.scene.loaders import load_scene
    from lego.scene.ply import write_ply

    _check_out(out, overwrite)
    if downscale is not None and downscale < 1:
        raise ConfigError(f"--downscale must be an integer >= 1, got {downscale}")
    if max_minutes is not None and not max_minutes > 0:
        raise ConfigError(f"--max-minutes must be > 0, got {max_minutes}")
    device = "cuda" if backend != "torch" and torch.cuda.is_available() else "cpu"
    config = FitConfig(iterations=iterations, sh_degree=sh_degree, max_gaussians=max_gaussians, seed=seed,
                       backend=backend, device=device, holdout=holdout, eval_views=eval_views, eval_every=eval_every,
                       eval_train=eval_train, max_seconds=None if max_minutes is None else 60.0 * max_minutes)
    record = load_scene(scene_dir)
    split_views(len(record), holdout)  # a holdout that leaves no training view fails before any work
    record = downscaled_record(record, auto_downscale(record.cameras, LONG_SIDE) if downscale is None else downscale)
    gaussians, report = fit_gaussians(record, config, quiet=quiet)
    write_ply(out, gaussians)
    info = {"out": str(out), "scene": str(scene_dir), "downscale": record.downscale, **report.to_json()}
    if json_out:
        print_json(info)
        return
    size = f"{report.image_size[0]}x{report.image_size[1]}"
    lines = [f"wrote {out}: {report.gaussians} Gaussians (from {report.initial_gaussians}, {report.init})",
             f"{report.iterations} iterations on {report.views} training views at {size} (downscale "
             f"{record.downscale}), {info['seconds_per_iteration']:.2f} s/iteration, {report.seconds:.0f} s in all"
             + (" (stopped by --max-minutes)" if report.stopped == "max_seconds" else "")]
    if report.eval_psnr is not None:
        lines.append(f"held-out PSNR {report.eval_psnr:.2f} dB, loss {report.eval_loss:.4f} over views "
                     f"{', '.join(map(str, report.eval_views))} ({report.held_out} held out)")
    for point in report.curve[:-1]:
        lines.append(f"  iteration {point['iteration']}: held-out PSNR {point['eval_psnr']:.2f} dB")
    if report.train_psnr is not None:
        lines.append(f"training-view PSNR {report.train_psnr:.2f} dB, loss {report.train_loss:.4f}")
    out_console().print("\n".join(lines), highlight=False, markup=False)


def register(app: typer.Typer) -> None:
    app.command("fit")(fit)
