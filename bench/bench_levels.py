"""Benchmark of the level stage (Sec 3.1) on the synthetic world: LEGO vs the two baselines.

    python bench/bench_levels.py                       # tabletop seeds 0-2, room seeds 0-1
    python bench/bench_levels.py --quick               # tabletop seed 0 only
    python bench/bench_levels.py --presets room --seeds 3 4 --sweep   # + the parameter sweep

For each (preset, seed) a scene directory is prepared once in the cache (``--cache``, default
``$TMPDIR/lego-bench-levels``): exactly what ``lego synth --preset P --seed S`` writes, plus the
rasterizer's top-K contributions of every view in ``contributions/<stem>.npz`` (rendered once, with
the same render that made the images, so nothing is rasterised twice). Then the level assignment
runs on the noisy simulated SAM masks and `lego.eval.levels` scores LEGO, the granularity baseline
and the global-scale baseline on the same masks: view consistency (macro over ground-truth nodes seen
in >= 2 views), level agreement (AMI with the ground-truth depth), and the time of the assignment
(masks per second). ``--sweep`` adds one row per alternative of the choices the paper leaves open
(lifting, boundary handling, overlap threshold, histogram bins and prominence, log/linear
assignment), each changed alone from the defaults.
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
    import torch

    from lego.render.contributions import Contributions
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
    masksets = simulate_sam(world.truth, seed, model)  # as `lego synth` does
    write_scene(out, world, renders, masksets, overwrite=True, sam_settings=model.to_json())
    (out / "contributions").mkdir(exist_ok=True)
    for name, r in zip(world.cameras.names, renders):
        r.contributions.save(out / "contributions" / f"{name}.npz")
    done.write_text(f"{len(renders)} views, top-{renders[0].contributions.top_k}\n")
    print(f"[bench] prepared {out} in {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    del torch, Contributions
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--presets", nargs="+", default=["tabletop", "room"])
    ap.add_argument("--seeds", nargs="+", type=int, default=None, help="default: 0 1 2 (tabletop), 0 1 (room)")
    ap.add_argument("--cache", type=Path, default=Path(os.environ.get("TMPDIR", tempfile.gettempdir())) / "lego-bench-levels")
    ap.add_argument("--quick", action="store_true", help="tabletop seed 0 only")
    ap.add_argument("--prepare-only", action="store_true", help="only make the cached scenes")
    args = ap.parse_args(argv)
    plan = [("tabletop", 0)] if args.quick else [
        (p, s) for p in args.presets for s in (args.seeds if args.seeds is not None else ([0, 1, 2] if p == "tabletop" else [0, 1]))
    ]
    args.cache.mkdir(parents=True, exist_ok=True)
    for preset, seed in plan:
        prepare_scene(preset, seed, args.cache, quiet=False)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
