"""`lego synth`: write a synthetic scene directory (images, cameras, Gaussians, simulated SAM masks,
ground truth, contact sheet)."""

from __future__ import annotations

from dataclasses import asdict
from pathlib import Path
from typing import Annotated

import typer

from lego_cli._common import JsonOpt, QuietOpt, err_console, print_json

__all__ = ["register"]


def register(app: typer.Typer) -> None:
    @app.command("synth")
    def synth_cmd(
        out: Annotated[Path, typer.Option("--out", help="Scene directory to write (must be empty or absent).")],
        preset: Annotated[str, typer.Option("--preset", help="tabletop (default, CI-sized) | room | tiny.")] = "tabletop",
        seed: Annotated[int, typer.Option("--seed", help="Random seed: the scene is a pure function of it.")] = 0,
        resolution: Annotated[int | None, typer.Option(
            "--resolution", help="Image width = height in pixels (default: the preset's, 128 for tabletop).")] = None,
        sam_profile: Annotated[str, typer.Option(
            "--sam-profile", help="Simulated SAM: clean (ground-truth regions) | mild | realistic (default: every "
                                  "failure mode of SAM's automatic generator) | harsh.")] = "realistic",
        encoder_profile: Annotated[str, typer.Option(
            "--encoder-profile", help="Simulated image encoder, recorded for builds of the scene: clean | mild | "
                                      "realistic (default: synonyms, size/occlusion noise, bleed, modality gap) | harsh.")] = "realistic",
        overwrite: Annotated[bool, typer.Option("--overwrite", help="Replace a non-empty --out directory.")] = False,
        backend: Annotated[str, typer.Option("--backend", help="Rasterizer: auto | torch | gsplat.")] = "auto",
        contributions: Annotated[bool, typer.Option(
            "--contributions", help="Also save each view's top-K contributions in contributions/ (~2 MB a view).")] = False,
        json_out: JsonOpt = False,
        quiet: QuietOpt = False,
    ) -> None:
        """Generate a synthetic scene with a known part hierarchy and write it as a scene directory.

        The directory loads like a real capture (transforms.json, images/, gaussians.ply, masks/ from
        the simulated SAM) and adds ground truth: gt.json (nodes with labels and depths, relation
        triples), gt/ (per-Gaussian and per-pixel node ids at every depth) and contact_sheet.png.
        """
        from lego.synthetic.io import synthesize

        summary = synthesize(out, preset, seed, resolution=resolution, sam_profile=sam_profile,
                             encoder_profile=encoder_profile, overwrite=overwrite,
                             quiet=quiet, backend=backend, contributions=contributions)
        if json_out:
            print_json(asdict(summary))
        elif not quiet:
            from rich.table import Table

            s = summary
            st = s.mask_statistics
            table = Table("", "", title=f"lego synth {s.preset} (seed {s.seed})", show_header=False)
            for key, value in (
                ("scene directory", s.out),
                ("Gaussians", str(s.n_gaussians)),
                ("views", f"{s.n_views} at {s.resolution} px: " + ", ".join(f"{n} {k}" for k, n in s.view_kinds.items())),
                ("nodes", f"{s.n_nodes} (max depth {s.max_depth}), {s.n_objects} objects"),
                ("relations", ", ".join(f"{n} {k}" for k, n in s.n_relations.items())),
                ("SAM masks", f"{s.n_masks} ({s.sam_profile}): "
                              + ", ".join(f"{n} g{g}" for g, n in s.masks_by_granularity.items())),
                ("mask statistics", f"{st['masks_per_view']:.0f} a view, non-nested pairs {st['non_nested']:.2f}, "
                                    f"duplicates {st['duplicate_rate']:.2f}, cross-object {st['cross_object_rate']:.2f}, "
                                    f"tag agreement {st['tag_agreement']:.2f}, mean IoU {st['mean_iou']:.2f}"),
                ("encoder profile", s.encoder_profile),
                ("granularity shift", f"{s.granularity_shift['fraction']:.2f} of {s.granularity_shift['n_nodes']} nodes seen "
                                      f"in >= 2 views ({s.granularity_shift['fraction_deep']:.2f} in objects with >= 3 levels)"),
                ("wall time", f"{s.seconds['total']:.1f} s (render {s.seconds['render']:.1f} s)"),
            ):
                table.add_row(key, value)
            err_console().print(table)
