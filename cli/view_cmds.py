"""`lego view`: the splats, the segments of each level, the cameras and query answers in a browser."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Annotated

import typer

from lego_cli._common import JsonOpt, QuietOpt, err_console, fail, print_json

__all__ = ["register"]


def register(app: typer.Typer) -> None:
    @app.command("view")
    def view_cmd(
        source: Annotated[Path, typer.Argument(help="A database (.db) or a scene folder (before a build).")],
        ref: Annotated[str | None, typer.Argument(
            help="Version of the database: an id, a tag, SCENE@latest (default: the latest of its only scene).")] = None,
        scene: Annotated[Path | None, typer.Option(
            "--scene", help="The scene folder the version was built from, where the database does not record it.")] = None,
        gaussians: Annotated[Path | None, typer.Option("--gaussians", help="The Gaussian field (PLY) to show.")] = None,
        host: Annotated[str, typer.Option("--host", help="Address to listen on (loopback by default).")] = "127.0.0.1",
        port: Annotated[int, typer.Option("--port", help="Port (0: a free one).")] = 8080,
        seconds: Annotated[float | None, typer.Option(
            "--seconds", help="Stop after this many seconds (default: run until Ctrl-C).")] = None,
        json_out: JsonOpt = False,
        quiet: QuietOpt = False,
    ) -> None:
        """Open the scene in a web viewer: colour by level, click a segment, ask a query, go to a photo.

        Prints the address to open; stop with Ctrl-C.
        """
        if not 0 <= port <= 65535:
            fail(f"--port must be in 0..65535, got {port}")
        if seconds is not None and seconds <= 0:
            fail(f"--seconds must be > 0, got {seconds}")
        if not source.exists():
            fail(f"{source} does not exist: give a database file (.db) or a scene folder")
        from lego.view.app import Viewer
        from lego.view.data import load_view_data

        t0 = time.perf_counter()
        data = load_view_data(source, ref, scene=scene, gaussians=gaussians)
        viewer = Viewer(data, host=host, port=port)
        info = {"url": viewer.url, "title": data.title, "gaussians": data.n, "points_mode": data.points_mode,
                "levels": data.levels, "cameras": len(data.cameras), "start_seconds": round(time.perf_counter() - t0, 2)}
        if json_out:
            print_json(info)
        else:
            typer.echo(info["url"])
        if not quiet:
            err_console().print(f"viewer for {data.title} at {viewer.url} ({data.n:,} Gaussians"
                                f"{', as points' if data.points_mode else ''}); Ctrl-C to stop")
        try:
            end = None if seconds is None else time.monotonic() + seconds
            while end is None or time.monotonic() < end:
                time.sleep(0.2)
        except KeyboardInterrupt:
            pass
        finally:
            viewer.stop()
