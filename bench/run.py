"""Run every benchmark in bench/ one after another and keep their printed figures.

    python bench/run.py [--quick] [--only render,store] [--out bench/out]

Each benchmark is a plain script (`python bench/bench_<name>.py [--quick]`) that prints its own
table; this runner only sequences them (one at a time, so they do not disturb each other's timings),
sets ``OMP_WAIT_POLICY=PASSIVE``, and saves each one's output under ``--out/<name>.txt``. Timings are
never asserted: the figures are for people (issue notes, README), measured on the machine at hand.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent


def main() -> int:
    names = sorted(p.stem.removeprefix("bench_") for p in HERE.glob("bench_*.py"))
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="pass --quick to every benchmark")
    ap.add_argument("--only", default="", help=f"comma-separated subset of: {', '.join(names)}")
    ap.add_argument("--out", type=Path, default=HERE / "out", help="folder for the outputs")
    args = ap.parse_args()
    chosen = [n for n in args.only.split(",") if n] or names
    unknown = sorted(set(chosen) - set(names))
    if unknown:
        ap.error(f"unknown benchmarks {unknown}; known: {names}")
    args.out.mkdir(parents=True, exist_ok=True)
    env = {**os.environ, "OMP_WAIT_POLICY": "PASSIVE", "PYTHONUNBUFFERED": "1"}
    failed = []
    for name in chosen:
        cmd = [sys.executable, str(HERE / f"bench_{name}.py"), *(["--quick"] if args.quick else [])]
        print(f"== {name}: {' '.join(cmd[1:])}", flush=True)
        t0 = time.perf_counter()
        proc = subprocess.run(cmd, env=env, capture_output=True, text=True)
        (args.out / f"{name}.txt").write_text(proc.stdout + proc.stderr)
        print(proc.stdout, end="", flush=True)
        print(f"== {name}: exit {proc.returncode} in {time.perf_counter() - t0:.0f} s", flush=True)
        if proc.returncode:
            failed.append(name)
            print(proc.stderr[-2000:], file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
