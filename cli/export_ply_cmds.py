"""`lego export-ply`: a version's Gaussian field with its segments as vertex properties (`lego.labelled_ply`)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from lego_cli._common import JsonOpt, QuietOpt, err_console, print_json

__all__ = ["register"]


def register(app: typer.Typer) -> None:
    @app.command("export-ply")
    def export_ply_cmd(
        db: Annotated[Path, typer.Argument(help="The scene-graph database.")],
        ref: Annotated[str, typer.Argument(help="The version: an id, a tag, latest, scene@latest or scene@tag.")],
        out: Annotated[Path, typer.Option("--out", help="The PLY to write (its folder must exist).")],
        node: Annotated[Optional[int], typer.Option(
            "--node", help="Write only this node's Gaussians, every member (hidden ones inside included).")] = None,
        colour_by_level: Annotated[Optional[int], typer.Option(
            "--colour-by-level", help="Colour the splats by their node at this level (f_dc set to the node "
            "colour, f_rest zeroed); default: keep the field's colours.")] = None,
        gaussians: Annotated[Optional[Path], typer.Option(
            "--gaussians", help="The field PLY the graph was built from (default: the one the version's "
            "build parameters name).")] = None,
        json_out: JsonOpt = False,
        quiet: QuietOpt = False,
    ) -> None:
        """Write the Gaussian field of version REF with per-level segment ids, confidences and node colours
        as extra vertex properties (lego_segment_K, lego_confidence_K, lego_red_K/green_K/blue_K), which
        SuperSplat and other splat viewers keep; with --node, only that segment's splats."""
        from lego.errors import ConfigError
        from lego.labelled_ply import check_field, check_options, field_path, label_field, segment_field
        from lego.scene.ply import read_ply, write_ply
        from lego_graph import store

        if out.suffix.lower() != ".ply":
            raise ConfigError(f"--out {out}: the output is a PLY, give a path ending in .ply")
        if out.is_dir() or not out.parent.is_dir():
            raise ConfigError(f"--out {out}: give a file path in an existing folder")
        with store.open(db) as st:
            version = st.resolve(ref)
            graph = st.checkout(version.id)
        what = f"version {version.id} of scene {version.scene!r}"
        path = field_path(version.params, gaussians, what)
        if path.resolve() == out.resolve():
            raise ConfigError(f"--out {out} is the field itself; write the labelled copy elsewhere")
        check_options(graph, node, colour_by_level)
        field = read_ply(path)
        check_field(graph, len(field), path)
        labelled = label_field(field, graph, colour_by_level)
        if node is not None:
            labelled = segment_field(labelled, graph, node)
        write_ply(out, labelled)
        summary = {"out": str(out), "field": str(path), "version": version.id, "scene": version.scene,
                   "node": node, "n_gaussians": len(labelled), "levels": graph.levels,
                   "colour_by_level": colour_by_level, "coverage": graph.stats().get("coverage")}
        if json_out:
            print_json(summary)
        elif not quiet:
            err_console().print(f"wrote {len(labelled)} Gaussians of {what} to {out}"
                                + (f" (node {node})" if node is not None else "")
                                + f", segments of levels {graph.levels}")
