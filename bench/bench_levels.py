"""Benchmark of the level stage (Sec 3.1) on the synthetic world: LEGO vs the two baselines.

    python bench/bench_levels.py                       # tabletop seeds 0-2, room seeds 0-1
    python bench/bench_levels.py --quick               # tabletop seed 0 only
    python bench/bench_levels.py --presets room --seeds 3 4 --sweep   # + the parameter sweep
    python bench/bench_levels.py --quick --mask-counts 0 1000 3000    # + time and memory vs mask count

For each (preset, seed) a scene directory is prepared once in the cache (``--cache``, default
``$TMPDIR/lego-bench-levels``): exactly what ``lego synth --preset P --seed S`` writes, plus the
rasterizer's top-K contributions of every view in ``contributions/<stem>.npz`` (rendered once, with
the same render that made the images, so nothing is rasterised twice). Then the level assignment
runs on the noisy simulated SAM masks and `lego.eval.levels` scores LEGO, the granularity baseline
and the global-scale baseline on the same masks: view consistency (macro over ground-truth nodes seen
in >= 2 views), level agreement (AMI with the ground-truth depth), and the time of the assignment
(masks per second). ``--sweep`` adds one row per alternative of the choices the paper leaves open
(lifting, boundary handling, overlap threshold and framing, consensus rounds, histogram bins and
prominence, log/linear assignment), each changed alone from the defaults.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path


def prepare_scene(preset: str, seed: int, cache: Path, quiet: bool = True) -> Path:
    """The cached scene directory of (preset, seed), with ``contributions/`` (made on first use)."""
    from lego.synthetic.render import render_world
    from lego.synthetic.sensors import SamModel, SamNoise, simulate_sam
    from lego.synthetic.world import generate
    from lego.synthetic.io import write_scene

    out = cache / f"{preset}-{seed}"
    done = out / "contributions" / "DONE"
    if done.exists():
        return out
    t0 = time.perf_counter()
    world = generate(preset, seed)
    renders = render_world(world, quiet=quiet)
    for v, r in enumerate(renders):
        world.truth.maps[v] = r.maps
    model = SamModel(noise=SamNoise())
    masksets = simulate_sam(world.truth, seed, model)  # the mild profile
    write_scene(out, world, renders, masksets, overwrite=True, sam_settings=model.to_json())
    (out / "contributions").mkdir(exist_ok=True)
    for name, r in zip(world.cameras.names, renders):
        r.contributions.save(out / "contributions" / f"{name}.npz")
    done.write_text(f"{len(renders)} views, top-{renders[0].contributions.top_k}\n")
    print(f"[bench] prepared {out} in {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    return out


SWEEP = [  # each changed alone from the defaults (the choices the paper leaves open)
    {"lift": "gaussian"}, {"boundary": "erode"}, {"erosion_radius": 0}, {"erosion_radius": 1},
    {"depth_margin": 0.1}, {"support_min_weight": 0.05}, {"support_min_weight": 0.0},
    {"support_share": 0.25}, {"support_share": 0.5},
    {"overlap_threshold": 0.3}, {"overlap_threshold": 0.7}, {"mutual_threshold": 0.3}, {"mutual_threshold": 0.7},
    {"cut_masks_vote": True}, {"framed_overlap": "none"}, {"framed_overlap": "all"},
    {"consensus_scale": False}, {"consensus_level": False}, {"consensus_rounds": 1},
    {"bin_width": 0.05}, {"bin_width": 0.2}, {"smoothing": 0.5}, {"smoothing": 1.5}, {"smoothing": 2.0},
    {"rel_prominence": 0.1}, {"rel_prominence": 0.3}, {"min_prominence": 2.0}, {"log_assignment": False},
]


def _row(name: str, m) -> str:
    return (f"| {name:<34} | {m.view_consistency:.3f} | {m.view_consistency_pooled:.3f} | {m.level_agreement:.3f} "
            f"| {m.depth_accuracy:.3f} | {m.n_levels} | {m.n_nodes} | {m.n_masks} |")


HEADER = ("| method | view consistency | pooled | level AMI | depth acc. | levels | nodes | masks |\n"
          "|---|---|---|---|---|---|---|---|")


def bench_scene(scene: Path, sweep: bool) -> dict:
    """Score the defaults, the paper-literal parameters and the baselines on one cached scene."""
    from lego.eval.levels import evaluate_levels, load_level_inputs, match_masks
    from lego.config import LevelParams, paper as paper_preset

    masks, contribs, cameras, means, truth = load_level_inputs(scene)
    matches = match_masks(masks, truth)
    report = evaluate_levels(masks, contribs, cameras, means, truth, LevelParams(), matches=matches)
    paper = evaluate_levels(masks, contribs, cameras, means, truth, paper_preset().build.levels, matches=matches)
    print(f"\n### {scene.name}: {report.n_views} views, {report.n_masks} masks ({report.n_matched} matched), "
          f"{len(means)} Gaussians\n\n{HEADER}")
    print(_row("LEGO (defaults)", report.metrics["lego"]))
    print(_row("LEGO (paper-literal)", paper.metrics["lego"]))
    print(_row("granularity (SAM tag + 1)", report.metrics["granularity"]))
    print(_row(f"global scale ({len(report.thresholds) + 1} levels)", report.metrics["scale"]))
    print(f"\nlevel assignment (defaults): {report.seconds:.2f} s for {report.n_masks} masks = "
          f"{report.masks_per_second:.0f} masks/s; paper-literal {paper.seconds:.2f} s")
    out = {"scene": scene.name, "defaults": report.to_json(), "paper": paper.to_json(), "sweep": [],
           "indicator": [bench_indicator(masks, contribs, cameras, means, threads=t) for t in (1, 2)]}
    if sweep:
        print(f"\nsweep (LEGO only, one change from the defaults):\n\n{HEADER}")
        for change in SWEEP:
            r = evaluate_levels(masks, contribs, cameras, means, truth, replace(LevelParams(), **change),
                                matches=matches)
            print(_row(", ".join(f"{k}={v}" for k, v in change.items()), r.metrics["lego"]), flush=True)
            out["sweep"].append({"change": change, "lego": r.to_json()["metrics"]["lego"]})
    return out


def bench_indicator(masks, contribs, cameras, means, pixels: int = 1500, levels: int = 4, repeats: int = 3,
                    threads: int = 2) -> dict:
    """Time `ViewSupervision.build` per view and `sample_pixels` + `batch` (Supp A.2: 1,500 pixels,
    4 sampled levels) on every view of the scene, with LEGO's levels, on `threads` torch threads.

    On a shared, oversubscribed machine every torch op with 2 intra-op threads pays the pool's
    wake-up latency (measured ~8 ms even for a 114-element gather), so the 1-thread figure is the
    one that reflects the work; both are printed.
    """
    import numpy as np
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(threads)

    from lego.indicator import ViewSupervision
    from lego.levels import assign_levels

    out = assign_levels(masks, contribs, cameras, means, quiet=True)
    L = max(out.n_levels, 1)
    g = torch.Generator().manual_seed(0)
    build, sample, batch, sizes, n_in = [], [], [], [], []
    for v, ms in enumerate(masks):
        t0 = time.perf_counter()
        vs = ViewSupervision.build(ms, out.levels[v], L)
        build.append(time.perf_counter() - t0)
        for _ in range(repeats):
            lv = torch.sort(torch.randperm(L, generator=g)[: min(levels, L)] + 1).values
            t0 = time.perf_counter()
            px = vs.sample_pixels(pixels, g)
            t1 = time.perf_counter()
            b = vs.batch(px, lv, g)
            t2 = time.perf_counter()
            sample.append(t1 - t0)
            batch.append(t2 - t1)
            sizes.append(b.i.numel())
            n_in.append(b.n_in)
    torch.set_num_threads(before)
    res = {"views": len(masks), "threads": threads, "build_ms": 1e3 * float(np.mean(build)),
           "sample_ms": 1e3 * float(np.mean(sample)), "batch_ms": 1e3 * float(np.mean(batch)),
           "batch_ms_p90": 1e3 * float(np.percentile(batch, 90)), "pairs_mean": float(np.mean(sizes)),
           "q_in_mean": float(np.mean(n_in))}
    print(f"\nindicator ({res['threads']} torch threads, {pixels} pixels, {min(levels, L)} levels, {len(batch)} batches): "
          f"build {res['build_ms']:.1f} ms/view, sample {res['sample_ms']:.1f} ms, batch {res['batch_ms']:.1f} ms "
          f"(p90 {res['batch_ms_p90']:.1f}), |B| {res['pairs_mean']:.0f} pairs (|Q_in| {res['q_in_mean']:.0f})")
    return res


def mask_count_row(scene: Path, per_view: float) -> dict:
    """The level stage on the scene's masks plus `per_view` simulated spurious masks per view: its
    seconds and its peak RSS over the RSS before it (Linux: the peak is reset through
    ``/proc/self/clear_refs``; run in a fresh process by `bench_mask_count`)."""
    import numpy as np

    from lego.eval.levels import load_level_inputs
    from lego.levels import assign_levels
    from lego.masks.maskset import MaskSet
    from lego.synthetic.sensors import SamModel, SamNoise, simulate_sam

    masks, contribs, cameras, means, truth = load_level_inputs(scene)
    if per_view:  # drop_rate 1: the simulated SAM emits only the spurious ellipses
        extra = simulate_sam(truth, 7, SamModel(noise=SamNoise(spurious_per_view=per_view, drop_rate=1.0)))
        masks = [MaskSet(np.concatenate([a.masks, b.masks]), np.concatenate([a.granularity, b.granularity]),
                         np.concatenate([a.scores, b.scores])) for a, b in zip(masks, extra)]
    Path("/proc/self/clear_refs").write_text("5")  # peak RSS (VmHWM) := current RSS
    before = _status_kb("VmRSS")
    t0 = time.perf_counter()
    assign_levels(masks, contribs, cameras, means, quiet=True)
    seconds = time.perf_counter() - t0
    return {"spurious_per_view": per_view, "masks": sum(len(m) for m in masks), "seconds": round(seconds, 2),
            "peak_over_inputs_gb": round((_status_kb("VmHWM") - before) / 1e6, 2)}


def _status_kb(field: str) -> int:
    """A ``kB`` field of ``/proc/self/status``."""
    line = next(x for x in Path("/proc/self/status").read_text().splitlines() if x.startswith(field + ":"))
    return int(line.split()[1])


def bench_mask_count(scene: Path, counts: list[float]) -> list[dict]:
    """`mask_count_row` for each count, each in its own process (peak RSS is per process)."""
    import subprocess

    print(f"\n### level stage vs mask count ({scene.name} + spurious masks)\n\n"
          "| spurious per view | masks | seconds | peak over inputs (GB) |\n|---|---|---|---|")
    rows = []
    for k in counts:
        out = subprocess.run([sys.executable, __file__, "--mask-count-row", str(scene), str(k)], check=True,
                             capture_output=True, text=True).stdout
        rows.append(json.loads(out.strip().splitlines()[-1]))
        r = rows[-1]
        print(f"| {k:g} | {r['masks']} | {r['seconds']:.1f} | {r['peak_over_inputs_gb']:.2f} |", flush=True)
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--presets", nargs="+", default=["tabletop", "room"])
    ap.add_argument("--seeds", nargs="+", type=int, default=None, help="default: 0 1 2 (tabletop), 0 1 (room)")
    ap.add_argument("--cache", type=Path, default=Path(os.environ.get("TMPDIR", tempfile.gettempdir())) / "lego-bench-levels")
    ap.add_argument("--quick", action="store_true", help="tabletop seed 0 only")
    ap.add_argument("--sweep", action="store_true", help="also one row per alternative parameter value")
    ap.add_argument("--prepare-only", action="store_true", help="only make the cached scenes")
    ap.add_argument("--json", type=Path, default=None, help="also write every figure to this JSON file")
    ap.add_argument("--mask-counts", nargs="+", type=float, default=None, metavar="K",
                    help="also time the level stage on the first scene with K spurious masks added per view")
    ap.add_argument("--mask-count-row", nargs=2, default=None, help=argparse.SUPPRESS)  # one row, in a subprocess
    args = ap.parse_args(argv)
    if args.mask_count_row is not None:
        print(json.dumps(mask_count_row(Path(args.mask_count_row[0]), float(args.mask_count_row[1]))))
        return 0
    plan = [("tabletop", 0)] if args.quick else [
        (p, s) for p in args.presets for s in (args.seeds if args.seeds is not None else ([0, 1, 2] if p == "tabletop" else [0, 1]))
    ]
    args.cache.mkdir(parents=True, exist_ok=True)
    scenes = [prepare_scene(preset, seed, args.cache, quiet=False) for preset, seed in plan]
    if args.prepare_only:
        return 0
    results = [bench_scene(scene, args.sweep) for scene in scenes]
    if args.mask_counts:
        results.append({"mask_counts": bench_mask_count(scenes[0], args.mask_counts)})
    if args.json is not None:
        args.json.write_text(json.dumps(results, indent=1, default=float))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
