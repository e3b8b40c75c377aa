"""Benchmark of `lego.fit` (RGB 3DGS training, torch rasterizer) on the real scenes in ../shared/data
for a wall-clock budget: seconds per iteration and the held-out PSNR curve.

    python bench/bench_fit.py --minutes 5                  # lego, the CLI's default size (long side <= 320 px)
    python bench/bench_fit.py --minutes 15 --eval-every 50 --json
    python bench/bench_fit.py --minutes 2 --downscale 4 --scenes lego,fox

Every setting is `FitConfig`'s default, as `lego fit` runs it: the 3,000-iteration schedule (position
learning rate decaying over 3,000 iterations, densification from 500 to 1,500), every 8th view held
out, 4 of them (evenly spaced) rendered every ``--eval-every`` iterations; the run stops when the
optimisation has had ``--minutes`` (evaluations not counted) or the schedule ends. Per scene: the
curve (iteration, optimisation seconds so far, Gaussians, held-out PSNR over the scene's background)
and a summary row (views, image size, iterations run, seconds per iteration over the run and over
its last stretch, the last PSNR, the whole wall time). The load average is printed before and after:
on a shared machine the figures are only comparable between runs under the same load. Set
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


def bench_scene(data: Path, name: str, minutes: float, downscale: int | None, eval_every: int, eval_views: int,
                iterations: int, seed: int) -> dict:
    from lego.config import FitConfig
    from lego.fit import auto_downscale, downscaled_record, fit_gaussians
    from lego.scene.loaders import load_scene

    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # fox lists frames whose images are absent
        record = load_scene(data / name)
    record = downscaled_record(record, auto_downscale(record.cameras) if downscale is None else downscale)
    config = FitConfig(iterations=iterations, seed=seed, device="cpu", backend="torch", eval_every=eval_every,
                       eval_views=eval_views, max_seconds=60.0 * minutes)
    _, report = fit_gaussians(record, config, quiet=False)
    curve = report.curve
    tail = curve[-2:] if len(curve) >= 2 else []
    tail_rate = ((tail[1]["train_seconds"] - tail[0]["train_seconds"]) / (tail[1]["iteration"] - tail[0]["iteration"])
                 if tail and tail[1]["iteration"] > tail[0]["iteration"] else None)
    summary = {
        "scene": name, "views": report.views, "held_out": report.held_out, "eval_views": len(report.eval_views),
        "size": "x".join(map(str, report.image_size)), "downscale": record.downscale,
        "iterations": report.iterations, "stopped": report.stopped, "gaussians_start": report.initial_gaussians,
        "gaussians_end": report.gaussians, "s_per_it": round(report.to_json()["seconds_per_iteration"], 3),
        "s_per_it_last": None if tail_rate is None else round(tail_rate, 3),
        "psnr_end": None if report.eval_psnr is None else round(report.eval_psnr, 2),
        "train_s": round(report.train_seconds, 1), "eval_s": round(report.eval_seconds, 1),
        "wall_s": round(time.perf_counter() - t0, 1),
    }
    rows = [{"iteration": p["iteration"], "train_s": round(p["train_seconds"], 1), "gaussians": p["gaussians"],
             "psnr": round(p["eval_psnr"], 2)} for p in curve]
    return {"summary": summary, "curve": rows}


def table(rows: list[dict]) -> str:
    cols = list(rows[0])
    widths = {c: max(len(c), *(len(str(r[c])) for r in rows)) for c in cols}
    lines = ["  ".join(c.rjust(widths[c]) for c in cols)]
    lines += ["  ".join(str(r[c]).rjust(widths[c]) for c in cols) for r in rows]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", default="lego", help=f"comma-separated subset of {', '.join(SCENES)}")
    ap.add_argument("--minutes", type=float, default=5.0, help="optimisation budget per scene")
    ap.add_argument("--downscale", type=int, default=None, help="integer image downscale (default: long side <= 320 px)")
    ap.add_argument("--eval-every", type=int, default=100, help="iterations between held-out evaluations")
    ap.add_argument("--eval-views", type=int, default=4, help="held-out views per evaluation")
    ap.add_argument("--iterations", type=int, default=3000, help="the schedule's length (FitConfig.iterations)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--data", type=Path, default=DATA, help="the shared data folder (default: ../shared/data)")
    ap.add_argument("--json", action="store_true", help="print the results as JSON instead of tables")
    args = ap.parse_args(argv)
    names = [n for n in args.scenes.split(",") if n]
    unknown = sorted(set(names) - set(SCENES))
    if unknown:
        ap.error(f"unknown scenes {unknown}; known: {list(SCENES)}")
    if not args.minutes > 0 or args.eval_every < 1 or args.eval_views < 1 or (args.downscale or 1) < 1:
        ap.error("--minutes must be > 0, --eval-every, --eval-views and --downscale >= 1")
    missing = [n for n in names if not (args.data / n).is_dir()]
    if missing:
        print(f"bench_fit: no data for {missing} under {args.data}; skipped", file=sys.stderr)
    import torch

    load0 = os.getloadavg()
    results = []
    for name in (n for n in names if n not in missing):
        results.append(bench_scene(args.data, name, args.minutes, args.downscale, args.eval_every, args.eval_views,
                                   args.iterations, args.seed))
        print(f"# {name}: {json.dumps(results[-1]['summary'])}", file=sys.stderr, flush=True)
    load1 = os.getloadavg()
    header = {"torch": torch.__version__, "threads": torch.get_num_threads(), "cpus": os.cpu_count(),
              "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY", "unset"), "minutes": args.minutes,
              "load_before": [round(x, 2) for x in load0], "load_after": [round(x, 2) for x in load1]}
    if args.json:
        print(json.dumps({"machine": header, "scenes": results}, indent=1))
        return 0
    print(f"# {json.dumps(header)}")
    for r in results:
        print(f"\n# {r['summary']['scene']}: held-out PSNR curve")
        if r["curve"]:
            print(table(r["curve"]))
        print(table([r["summary"]]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
