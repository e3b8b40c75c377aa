"""`lego eval levels`: score the level assignment (Sec 3.1) on a synthetic scene, against the
granularity-based and scale-based baselines on the same masks (`lego.eval.levels`)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from lego_cli._common import JsonOpt, PaperOpt, QuietOpt, SetOpt, check_png_path, err_console, print_json

__all__ = ["register"]


def register(app: typer.Typer) -> None:
    @app.command("levels")
    def levels_cmd(
        scene_dir: Annotated[Path, typer.Argument(help="A scene directory written by `lego synth` (with gt.json).")],
        contributions: Annotated[Optional[Path], typer.Option(
            "--contributions", help="Folder of <stem>.npz top-K contributions (default: SCENE_DIR/contributions "
                                    "if present, else they are rendered).")] = None,
        min_iou: Annotated[float, typer.Option(
            "--min-iou", help="A mask belongs to its best ground-truth node only at this IoU or more.")] = 0.5,
        paper: PaperOpt = False,
        set_: SetOpt = None,
        histogram: Annotated[Optional[Path], typer.Option(
            "--histogram", help="Save the region histogram of one mask (the one with the most peaks) as this PNG "
                                "(a path ending in .png; missing folders are created).")] = None,
        json_out: JsonOpt = False,
        quiet: QuietOpt = False,
    ) -> None:
        """Level view consistency and level agreement (AMI with ground-truth depth) of LEGO's local-peak
        levels versus SAM granularity tags and global scale thresholds, plus the assignment time."""
        from lego.config import resolve
        from lego.errors import ConfigError
        from lego.eval.levels import evaluate_levels, load_level_inputs

        if not 0.0 < min_iou <= 1.0:
            raise ConfigError(f"--min-iou must be in (0, 1], got {min_iou}")
        if histogram is not None:
            check_png_path(histogram, "--histogram")
        settings = resolve(paper, set_, ("levels",))
        params = settings.build.levels
        masks, contribs, cameras, means, truth = load_level_inputs(scene_dir, contributions, quiet=quiet)
        report = evaluate_levels(masks, contribs, cameras, means, truth, params, min_iou, quiet=quiet)
        picture = None
        if histogram is not None:
            import numpy as np

            from lego.levels import assign_levels, save_histogram_png

            out = assign_levels(masks, contribs, cameras, means, params, quiet=True)
            d = out.diagnostics
            t = int(np.argmax([len(p) * 1_000_000 + n for p, n in zip(d.peaks, d.n_neighbours)]))
            histogram.parent.mkdir(parents=True, exist_ok=True)
            picture = str(save_histogram_png(out, int(d.view[t]), int(d.index[t]), histogram))
        if json_out:
            print_json({**report.to_json(), "settings": settings.record(), "histogram": picture})
            return
        if quiet:
            return
        from rich.table import Table

        table = Table(title=f"levels on {scene_dir}: {report.n_views} views, {report.n_masks} masks, "
                            f"{report.n_matched} matched", caption="consistency: macro mean over nodes seen in >= 2 "
                            "views; AMI and acc.: against ground-truth depth (--json has more)")
        table.add_column("method", no_wrap=True)
        for name in ("consistency", "AMI", "acc.", "nodes", "masks", "drop", "levels"):
            table.add_column(name, justify="right", no_wrap=True)
        for m in report.metrics.values():
            table.add_row(m.method, f"{m.view_consistency:.3f}", f"{m.level_agreement:.3f}", f"{m.depth_accuracy:.3f}",
                          str(m.n_nodes), str(m.n_masks), str(m.n_dropped), str(m.n_levels))
        console = err_console()
        console.print(table)
        console.print(f"assignment: {report.seconds:.2f} s, {report.masks_per_second:.0f} masks/s, L = {report.n_levels}; "
                      f"scale thresholds {', '.join(f'{t:.3g}' for t in report.thresholds)}")
        if picture:
            console.print(f"histogram: {picture}")
