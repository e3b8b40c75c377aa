"""`lego batch` with 1 worker and with 2: the wall time of the same manifest and the speed-up.

    python bench/bench_batch.py [--quick] [--scenes N] [--iterations N] [--json]

Synthesises N tiny scenes (seeds 0..N-1, the mild simulated sensors), then runs ``lego batch
MANIFEST --db DB --workers W`` from nothing (fresh run directories and database) for W = 1 and W = 2,
each a subprocess as a user runs it (so the Ray start-up is counted), and prints each wall time, the
median build time of a scene inside its worker, the 1-minute load average before and after, and the
speed-up of 2 workers over 1. Each task takes one CPU (Ray runs it with one thread), so on a machine
with 2 cores the speed-up is bounded by 2 and lowered by whatever else runs there: the load average
says how busy the machine was. ``--quick``: 2 scenes.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def _lego() -> str:
    here = Path(sys.executable).with_name("lego")
    found = str(here) if here.exists() else shutil.which("lego")
    if not found:
        sys.exit("bench_batch: the `lego` command is not installed (pip install -e '.[train]')")
    return found


def run(lego: str, manifest: Path, db: Path, workers: int, iterations: int) -> dict:
    load = os.getloadavg()[0]
    t0 = time.perf_counter()
    r = subprocess.run([lego, "batch", str(manifest), "--db", str(db), "--workers", str(workers), "--set",
                        f"features.iterations={iterations}", "--json", "-q"], capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if r.returncode != 0:
        sys.exit(f"bench_batch: lego batch failed ({r.returncode}): {r.stderr.strip()[-2000:]}")
    out = json.loads(r.stdout)
    return {"workers": workers, "wall_s": wall, "committed": out["committed"], "load_before": load,
            "load_after": os.getloadavg()[0],
            "scene_median_s": statistics.median(s["seconds"] for s in out["scenes"])}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="2 scenes")
    ap.add_argument("--scenes", type=int, default=4, help="tiny scenes in the manifest (default 4)")
    ap.add_argument("--iterations", type=int, default=300, help="feature iterations per scene (default 300)")
    ap.add_argument("--json", action="store_true", help="print the figures as JSON")
    args = ap.parse_args()
    n = 2 if args.quick else args.scenes
    if n < 1 or args.iterations < 1:
        ap.error("--scenes and --iterations must be >= 1")
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    lego = _lego()
    from lego.synthetic.io import synthesize

    with tempfile.TemporaryDirectory(prefix="bench_batch_") as tmp:
        root = Path(tmp)
        for seed in range(n):
            synthesize(root / "scans" / f"tiny-{seed}", "tiny", seed, sam_profile="mild", encoder_profile="mild",
                       quiet=True)
        rows = []
        for workers in (1, 2):
            for folder in (root / "scans").iterdir():  # from nothing: no run directory, a new database
                shutil.rmtree(folder / "lego-run", ignore_errors=True)
            manifest = root / "scenes.txt"
            manifest.write_text("scans/tiny-*\n")
            rows.append(run(lego, manifest, root / f"w{workers}.db", workers, args.iterations))
    speedup = rows[0]["wall_s"] / rows[1]["wall_s"]
    figures = {"scenes": n, "iterations": args.iterations, "cpus": os.cpu_count(), "runs": rows,
               "speedup_2_over_1": speedup}
    if args.json:
        print(json.dumps(figures, indent=2))
        return 0
    print(f"lego batch: {n} tiny scenes, {args.iterations} feature iterations each, {os.cpu_count()} CPUs")
    print(f"{'workers':>8} {'wall s':>8} {'scene median s':>15} {'committed':>10} {'load before/after':>18}")
    for r in rows:
        print(f"{r['workers']:>8} {r['wall_s']:>8.1f} {r['scene_median_s']:>15.1f} {r['committed']:>10} "
              f"{r['load_before']:>9.1f}/{r['load_after']:.1f}")
    print(f"speed-up of 2 workers over 1: {speedup:.2f}x")
    return 0


if __name__ == "__main__":
    sys.exit(main())
