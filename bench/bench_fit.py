"""Benchmark of `lego.fit` (RGB 3DGS training, torch rasterizer): seconds per iteration and the
training-view PSNR after N iterations on the real scenes in ../shared/data (lego: Blender renders,
RGBA over white; fox: instant-ngp photos, distorted, no point cloud, so both start from random points).

    python bench/bench_fit.py                      # lego and fox, 300 iterations at downscale 8
    python bench/bench_fit.py --iterations 1000 --downscale 4 --json
    python bench/bench_fit.py --quick              # 50 iterations at downscale 16

Every other setting is `FitConfig`'s default (densification from iteration 500, so runs shorter
than that measure optimisation without density control). Per scene: views, image size, Gaussians at
the start and the end, seconds per iteration of the optimisation loop (image reads of each view's
first use included), PSNR and Eq. 7 loss of the initial and the fitted field averaged over every
training view (over the scene's background), and the whole run's wall time. Set
``OMP_WAIT_POLICY=PASSIVE`` on a shared machine (see bench_render.py).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
import warnings
from pathlib import Path

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
SCENES = ("lego", "fox")


def bench_scene(name: str, iterations: int, downscale: int, seed: int) -> dict:
    import torch

    from lego.config import FitConfig
    from lego.fit import downscaled_record, evaluate_views, fit_gaussians, initial_gaussians
    from lego.scene.loaders import load_scene

    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # fox lists frames whose images are absent
        record = downscaled_record(load_scene(DATA / name), downscale)
    config = FitConfig(iterations=iterations, seed=seed, device="cpu", backend="torch")
    start, _ = initial_gaussians(record, config, torch.Generator().manual_seed(seed))
    loss0, psnr0 = evaluate_views(start, record, backend="torch")
    _, report = fit_gaussians(record, config, quiet=True)
    return {
        "scene": name, "views": report.views, "size": "x".join(map(str, report.image_size)),
        "iterations": iterations, "init": report.init, "gaussians_start": report.initial_gaussians,
        "gaussians_end": report.gaussians, "s_per_it": round(report.to_json()["seconds_per_iteration"], 3),
        "psnr_start": round(psnr0, 2), "psnr_end": round(report.psnr, 2),
        "loss_start": round(loss0, 4), "loss_end": round(report.loss, 4),
        "wall_s": round(time.perf_counter() - t0, 1),
    }


def table(rows: list[dict]) -> str:
    cols = list(rows[0])
    widths = {c: max(len(c), *(len(str(r[c])) for r in rows)) for c in cols}
    lines = ["  ".join(c.rjust(widths[c]) for c in cols)]
    lines += ["  ".join(str(r[c]).rjust(widths[c]) for c in cols) for r in rows]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", default=",".join(SCENES), help=f"comma-separated subset of {', '.join(SCENES)}")
    ap.add_argument("--iterations", type=int, default=300)
    ap.add_argument("--downscale", type=int, default=8, help="integer image downscale (lego 800 px, fox 1080x1920)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--quick", action="store_true", help="50 iterations at downscale 16")
    ap.add_argument("--json", action="store_true", help="print the rows as JSON instead of a table")
    args = ap.parse_args(argv)
    if args.quick:
        args.iterations, args.downscale = 50, 16
    names = [n for n in args.scenes.split(",") if n]
    unknown = sorted(set(names) - set(SCENES))
    if unknown:
        ap.error(f"unknown scenes {unknown}; known: {list(SCENES)}")
    missing = [n for n in names if not (DATA / n).is_dir()]
    if missing:
        print(f"bench_fit: no data for {missing} under {DATA}; skipped", file=sys.stderr)
    import torch

    print(f"# torch {torch.__version__}, {torch.get_num_threads()} threads, "
          f"OMP_WAIT_POLICY={os.environ.get('OMP_WAIT_POLICY', 'unset')}; {args.iterations} iterations, "
          f"downscale {args.downscale}", flush=True)
    rows = []
    for name in (n for n in names if n not in missing):
        rows.append(bench_scene(name, args.iterations, args.downscale, args.seed))
        print(f"# {name}: {json.dumps(rows[-1])}", file=sys.stderr, flush=True)
    if rows:
        print(json.dumps(rows, indent=1) if args.json else table(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
