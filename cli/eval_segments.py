"""`lego eval segments`: run the feature field and the HDBSCAN tree (Sec 3.2) on a synthetic scene and
score them per level (3D and rendered 2D mIoU, depth), optionally with the loss ablation (Table 5)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from lego_cli._common import JsonOpt, PaperOpt, QuietOpt, SetOpt, err_console, print_json

__all__ = ["register"]


def register(app: typer.Typer) -> None:
    @app.command("segments")
    def segments_cmd(
        scene_dir: Annotated[Path, typer.Argument(help="A scene directory written by `lego synth` (with gt.json).")],
        out: Annotated[Optional[Path], typer.Option(
            "--out", help="Run directory: per row its feature checkpoint, segment tree and per-level renders.")] = None,
        ablations: Annotated[bool, typer.Option(
            "--ablations", help="Also train without re-weighting, without L_pos, without L_3d/L_2d, with "
            "the stepwise inheritance, with Supp A.1's inheritance (every mask of the level), on SAM's masks "
            "as given (min_view_support=0) and with every view drawing from every level (level_sampling=all).")] = False,
        iterations: Annotated[Optional[int], typer.Option(
            "--iterations", help="Feature iterations per row (default 10000, features.iterations).")] = None,
        seed: Annotated[int, typer.Option("--seed", help="Seed of feature training and of the tree's samples.")] = 0,
        levels: Annotated[str, typer.Option(
            "--levels", help="Mask levels the features learn from: 'lego' (the level stage, Sec 3.1) or "
            "'truth' (each matched mask's ground-truth depth: the ceiling of the features and the tree "
            "with a perfect level stage).")] = "lego",
        paper: PaperOpt = False,
        set_: SetOpt = None,
        json_out: JsonOpt = False,
        quiet: QuietOpt = False,
    ) -> None:
        """Per-level 3D mIoU over every Gaussian (Hungarian matching), precision and recall at IoU >= 0.5,
        rendered 2D mIoU and tree depth of the segmentation of a synthetic scene; with --ablations the
        paper's Table 5 rows and the inheritance deviation's."""
        from dataclasses import replace

        from lego.config import resolve
        from lego.eval.segments import evaluate_segments

        def adjust(options):
            options = options.with_train_seed(seed)
            if iterations is None:
                return options
            return replace(options, features=replace(options.features, iterations=iterations))

        build = resolve(paper, set_, ("levels", "features", "tree"), adjust).build
        report = evaluate_segments(scene_dir, feature_config=build.features, tree_config=build.tree,
                                   ablations=ablations, run_dir=out, levels=levels, level_params=build.levels,
                                   quiet=quiet)
        report["settings"] = build.record()
        if json_out:
            print_json(report)
            return
        if quiet:
            return
        from rich.table import Table

        console = err_console()
        full = report["rows"]["full"]["metrics"]
        table = Table(title=f"segments of {scene_dir}: {report['n_gaussians']} Gaussians, {report['views']} views, "
                            f"{report['n_levels']} levels in use ({report['levels']})",
                      caption="3D mIoU, precision and recall (IoU >= 0.5) over every Gaussian; "
                              "clustered: the 3D mIoU over the clustered Gaussians only")
        for name in ("level", "3D mIoU", "prec.", "recall", "clustered", "2D mIoU", "GT nodes", "clusters"):
            table.add_column(name, justify="right", no_wrap=True)
        for s in full["levels"]:
            table.add_row(str(s["level"]), f"{s['miou3d']:.3f}", f"{s['precision']:.3f}", f"{s['recall']:.3f}",
                          f"{s['miou3d_clustered']:.3f}", f"{s['miou2d']:.3f}", str(s["gt_nodes"]), str(s["clusters"]))
        console.print(table)
        console.print(f"tree depth {full['tree_depth']} (ground truth {full['gt_depth']}), {full['n_nodes']} nodes, "
                      f"{full['clustered']:.1%} of the Gaussians clustered, "
                      f"{report['rows']['full']['coverage']['gaussians']:.1%} in a segment")
        rows = Table(title="ablation (mean over levels)")
        for name in ("row", "3D mIoU", "prec.", "clustered", "2D mIoU", "depth", "features s", "tree s"):
            rows.add_column(name, justify="right", no_wrap=True)
        for name, row in report["rows"].items():
            m = row["metrics"]
            rows.add_row(name, f"{m['mean_miou3d']:.3f}", f"{m['mean_precision']:.3f}",
                         f"{m['mean_miou3d_clustered']:.3f}", f"{m['mean_miou2d']:.3f}",
                         str(m["tree_depth"]), f"{row['seconds']['features']:.0f}", f"{row['seconds']['tree']:.1f}")
        console.print(rows)
        for name, row in report["rows"].items():
            if "renders" in row:
                console.print(f"{name}: renders {row['renders']}")
