"""`lego render` and `lego inspect`: look at a scene before running anything on it."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from lego_cli._common import JsonOpt, QuietOpt, check_png_path, err_console, print_json

__all__ = ["register", "parse_color", "parse_size", "parse_point"]

_NAMED = {"black": (0.0, 0.0, 0.0), "white": (1.0, 1.0, 1.0), "grey": (0.5, 0.5, 0.5), "gray": (0.5, 0.5, 0.5)}


def parse_color(text: str | None) -> tuple[float, float, float] | None:
    """``black|white|grey`` or ``R,G,B`` in 0..1 -> a colour tuple (None stays None)."""
    from lego.errors import ConfigError

    if text is None:
        return None
    if text.lower() in _NAMED:
        return _NAMED[text.lower()]
    try:
        rgb = tuple(float(v) for v in text.split(","))
    except ValueError:
        rgb = ()
    if len(rgb) != 3 or not all(0.0 <= c <= 1.0 for c in rgb):
        raise ConfigError(f"--background {text!r}: give black, white, grey or R,G,B with each in 0..1")
    return rgb


_MAX_SIZE = 8192  # px a side of a bare PLY's render (a CPU render of 8192^2 takes minutes)


def parse_size(text: str) -> tuple[int, int]:
    from lego.errors import ConfigError

    w, sep, h = text.lower().partition("x")
    if not sep or not (w.isascii() and w.isdigit() and h.isascii() and h.isdigit()) or int(w) < 1 or int(h) < 1:
        raise ConfigError(f"--size {text!r}: expected WIDTHxHEIGHT, e.g. 640x480")
    if max(int(w), int(h)) > _MAX_SIZE:
        raise ConfigError(f"--size {text!r}: at most {_MAX_SIZE} pixels a side")
    return int(w), int(h)


def parse_point(text: str | None, option: str) -> tuple[float, float, float] | None:
    """``X,Y,Z`` -> a point (None stays None)."""
    import math

    from lego.errors import ConfigError

    if text is None:
        return None
    try:
        xyz = tuple(float(v) for v in text.split(","))
    except ValueError:
        xyz = ()
    if len(xyz) != 3 or not all(math.isfinite(c) for c in xyz):
        raise ConfigError(f"{option} {text!r}: expected X,Y,Z (three numbers in the field's units)")
    return xyz


def _print_summary(s: dict) -> None:
    from rich.table import Table

    t = Table(title=f"{s['root']}  ({s['format']})", show_header=False)
    t.add_row("cameras", f"{s['cameras']} (downscale {s['downscale']})")
    t.add_row("image sizes", ", ".join(f"{k}: {v}" for k, v in s["image_sizes"].items()))
    t.add_row("intrinsics", "  ".join(f"{k} {v[0]}..{v[1]}" for k, v in s["intrinsics"].items()))
    d = s["distortion"]
    t.add_row("distortion", "none" if d is None else
              f"{d['views']} views, k1 {d['k1']} k2 {d['k2']} p1 {d['p1']} p2 {d['p2']} ({d['handling']})")
    missing = s["missing_images"]
    t.add_row("missing images", "none" if not missing else f"{len(missing)}: " + ", ".join(missing[:8])
              + (" ..." if len(missing) > 8 else ""))
    g = s["gaussians"]
    t.add_row("gaussians", "none" if g is None else
              f"{g['count']} (SH degree {g['sh_degree']}) from {g['path']}; bbox {g.get('bbox_min')} .. {g.get('bbox_max')}")
    m = s["masks"]
    t.add_row("masks", "none" if m is None else
              f"{m['files']} files in {m['dir']}; views without masks: {len(m['views_without_masks'])}")
    t.add_row("depth maps", "yes" if s["depth_maps"] else "no")
    t.add_row("points", "none" if s["points"] is None else str(s["points"]))
    err_console().print(t)


def register(app: typer.Typer) -> None:
    @app.command("render")
    def render_cmd(
        scene: Annotated[Path, typer.Argument(help="A scene directory / transforms.json / COLMAP model, or a bare "
                                                   "Gaussian PLY (seen from a camera rig made from the field).")],
        out: Annotated[Path, typer.Option("--out", "-o", help="The PNG to write.")],
        view: Annotated[int, typer.Option("--view", "-v", help="Index of the view to render (of the rig for a PLY).")] = 0,
        depth: Annotated[bool, typer.Option("--depth", help="Write expected depth as a colour map instead of RGB.")] = False,
        gaussians: Annotated[Optional[Path], typer.Option(
            "--gaussians", help="Render this Gaussian PLY instead of the scene's own.")] = None,
        downscale: Annotated[int, typer.Option("--downscale", help="Divide the image size by this integer.")] = 1,
        compare: Annotated[bool, typer.Option("--compare", help="Put the view's photo left of the render.")] = False,
        size: Annotated[str, typer.Option("--size", help="WIDTHxHEIGHT for a bare PLY.")] = "640x480",
        cameras: Annotated[str, typer.Option(
            "--cameras", help="Bare PLY: auto (detect) | orbit | inside | a transforms.json.")] = "auto",
        views: Annotated[int, typer.Option("--views", help="Bare PLY: views of an orbit/inside rig.")] = 24,
        look_at: Annotated[Optional[str], typer.Option("--look-at", help="Bare PLY: X,Y,Z the camera looks at.")] = None,
        eye: Annotated[Optional[str], typer.Option("--from", help="Bare PLY: X,Y,Z the camera stands at.")] = None,
        background: Annotated[Optional[str], typer.Option(
            "--background", help="black, white, grey or R,G,B in 0..1 (default: the scene's; black for a PLY).")] = None,
        json_out: JsonOpt = False,
        quiet: QuietOpt = False,
    ) -> None:
        """Render one view of a scene's Gaussians (or a bare PLY) to a PNG, as RGB or coloured depth."""
        from PIL import Image

        from lego.errors import ConfigError
        from lego.render.preview import render_preview

        check_png_path(out, "--out")
        if downscale < 1:
            raise ConfigError(f"--downscale must be an integer >= 1, got {downscale}")
        preview = render_preview(scene, view=view, gaussians=gaussians, downscale=downscale, depth=depth,
                                 size=parse_size(size), background=parse_color(background), compare=compare,
                                 cameras=cameras, n_views=views, eye=parse_point(eye, "--from"),
                                 target=parse_point(look_at, "--look-at"))
        out.parent.mkdir(parents=True, exist_ok=True)
        Image.fromarray(preview.image).save(out)
        info = {"out": str(out), **preview.info}
        if json_out:
            print_json(info)
        elif not quiet:
            if "cameras" in info:
                err_console().print(f"cameras: {info['cameras']}", highlight=False)
            err_console().print(f"wrote {out} ({info['width']}x{info['height']}, {info['gaussians']} Gaussians, "
                                f"{info['mode']}, {100 * info['coverage']:.1f}% of pixels covered)")

    @app.command("inspect")
    def inspect_cmd(
        scene: Annotated[Path, typer.Argument(help="A scene directory / transforms.json / COLMAP model, or a PLY.")],
        json_out: JsonOpt = False,
    ) -> None:
        """Describe a scene: format, cameras, image sizes, intrinsics, missing images, Gaussians, masks."""
        import warnings

        from lego.scene.loaders import load_scene
        from lego.scene.ply import read_ply
        from lego.scene.summary import summarize_gaussians, summarize_scene

        if scene.suffix == ".ply" and scene.is_file():
            summary = {"root": str(scene), "format": "ply", "gaussians": {"path": str(scene),
                                                                         **summarize_gaussians(read_ply(scene))}}
            if json_out:
                print_json(summary)
            else:
                g = summary["gaussians"]
                err_console().print(f"{scene}: {g['count']} Gaussians, SH degree {g['sh_degree']}, "
                                    f"bbox {g.get('bbox_min')} .. {g.get('bbox_max')}, extras {g['extras']}")
            return
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # missing images are part of the summary
            record = load_scene(scene)
        summary = summarize_scene(record)
        if json_out:
            print_json(summary)
        else:
            _print_summary(summary)
