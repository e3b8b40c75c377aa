"""`lego masks` (compute and save a scene's per-view masks) and `lego export-sam` (SAM -> ONNX directory)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from lego_cli._common import JsonOpt, QuietOpt, err_console, print_json

__all__ = ["register"]


def register(app: typer.Typer) -> None:
    @app.command("masks")
    def masks_cmd(
        scene: Annotated[Path, typer.Argument(help="Scene directory (transforms.json / COLMAP / lego synth).")],
        out: Annotated[Path, typer.Option("--out", help="Folder for <stem>.npz per view and an overlay PNG.")],
        source: Annotated[str, typer.Option(
            "--source", help="files | files:DIR | synthetic | sam-onnx:DIR | classical.")] = "files",
        downscale: Annotated[int, typer.Option("--downscale", help="Integer image downscale factor.")] = 1,
        view: Annotated[str | None, typer.Option(
            "--view", help="View (camera name or image stem) drawn in the overlay; default the first.")] = None,
        points_per_side: Annotated[int | None, typer.Option(
            "--points-per-side", help="sam-onnx only: prompt grid side (SAM's default 32).")] = None,
        device: Annotated[str, typer.Option("--device", help="sam-onnx only: cpu or cuda.")] = "cpu",
        force: Annotated[bool, typer.Option("--force", help="Write into an --out folder that already has files.")] = False,
        json_out: JsonOpt = False,
        quiet: QuietOpt = False,
    ) -> None:
        """Compute a scene's per-view masks and save them as MaskSet files plus a PNG overlay of one view.

        The overlay shows the view and its masks by granularity (whole red, part green, subpart blue,
        untagged yellow) so a person can check them. The saved folder reads back with
        `--masks files:DIR`.
        """
        from lego.errors import ConfigError
        from lego.masks import SamAmgSettings, masks_for_scene, parse_mask_source
        from lego.masks.sources import masks_folder, save_scene_masks
        from lego.scene.loaders import load_scene

        src = parse_mask_source(source)
        if device not in ("cpu", "cuda"):
            raise ConfigError(f"--device must be cpu or cuda, got {device!r}")
        if points_per_side is not None and src.kind != "sam-onnx":
            raise ConfigError("--points-per-side applies to --source sam-onnx:DIR only")
        settings = SamAmgSettings(points_per_side=points_per_side) if points_per_side is not None else None
        record = load_scene(scene, downscale=downscale)
        if src.kind in ("files", "synthetic") and out.resolve() == masks_folder(record, src).resolve():
            raise ConfigError(f"--out {out} is the folder the masks are read from; choose another folder")
        if out.exists() and not out.is_dir():
            raise ConfigError(f"--out {out} is a file; masks are written into a folder")
        if out.is_dir() and any(out.iterdir()) and not force:
            raise ConfigError(f"--out {out} already has files; choose an empty folder, or pass --force to write "
                              "into it (files of the same names are replaced)")
        names = list(record.cameras.names)
        stems = [Path(p).stem for p in record.image_paths]
        if view is not None and view not in names and view not in stems:
            raise ConfigError(f"no view {view!r} in {scene}; views are named like {names[0]!r} or {stems[0]!r}")
        index = 0 if view is None else (names.index(view) if view in names else stems.index(view))
        masksets = masks_for_scene(record, src, quiet=quiet, settings=settings, device=device)
        summary = save_scene_masks(record, masksets, out, overlay_view=index)
        summary["source"] = str(src)
        if json_out:
            print_json(summary)
        elif not quiet:
            from rich.table import Table

            table = Table("view", "masks", "whole", "part", "subpart", "unknown", title=f"masks ({src})")
            for row in summary["views"]:
                g = row["by_granularity"]
                table.add_row(row["view"], str(row["masks"]), *(str(g[k]) for k in ("whole", "part", "subpart", "unknown")))
            console = err_console()
            console.print(table)
            console.print(f"wrote {len(summary['views'])} mask files to {out}; overlay: {summary['overlay']}")

    @app.command("export-sam")
    def export_sam_cmd(
        checkpoint: Annotated[Path, typer.Option("--checkpoint", help="SAM checkpoint, e.g. sam_vit_h_4b8939.pth.")],
        out: Annotated[Path, typer.Option("--out", help="Model directory to write.")],
        model_type: Annotated[str, typer.Option("--model-type", help="vit_h | vit_l | vit_b.")] = "vit_h",
        opset: Annotated[int, typer.Option("--opset", help="ONNX opset version.")] = 17,
        force: Annotated[bool, typer.Option("--force", help="Replace model files already in --out.")] = False,
        json_out: JsonOpt = False,
        quiet: QuietOpt = False,
    ) -> None:
        """Export SAM to ONNX: encoder.onnx, decoder.onnx, config.json (for `--masks sam-onnx:DIR`).

        Needs segment_anything, torchvision and the weights (pip install 'lego-toolkit[export]').
        """
        from lego.masks.export import export_sam_onnx

        if not quiet and not json_out:
            err_console().print(f"exporting SAM {model_type} from {checkpoint} (the ViT-H encoder takes minutes)...")
        summary = export_sam_onnx(checkpoint, model_type, out, opset=opset, force=force)
        if json_out:
            print_json(summary)
        elif not quiet:
            err_console().print(f"wrote {', '.join(summary['files'])} to {summary['out']}; use --masks sam-onnx:{out}")
