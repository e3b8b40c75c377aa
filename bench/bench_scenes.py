"""The eight-scene protocol behind the downstream figures in docs/: ``lego demo`` then ``lego eval
scene`` on tabletop seeds 0-5 and room seeds 0-1, one table.

    python bench/bench_scenes.py [--quick] [--scenes tabletop:0,room:1] [--iterations N] [--train-seed S]
                                 [--out DIR] [--json]

Each scene is built from nothing, exactly as a user would (``lego demo --seed S --preset P --out
DIR/P_S``, 5,000 iterations by default, then ``lego eval scene DIR/P_S/scene --db ... --run-dir ...
--json``), so a row is reproducible with those two commands. One seed of one scene moves by a few
points with small changes, so a choice is judged on the mean row over the eight scenes (and, with
``--train-seed``, passed to ``lego demo``, over other seeds of training on the same scenes). Per scene:
3D mIoU of levels 1-5 and their mean, the rendered 2D mean, tree nodes, compound-query mIoU with
Chain-of-Retrieval and with flat retrieval, CoR accuracy, the level stage's view consistency, and
the wall time of the two commands. ``--quick``: the tiny preset, seed 0, 300 iterations.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

SCENES = [("tabletop", s) for s in range(6)] + [("room", 0), ("room", 1)]


def _lego() -> str:
    here = Path(sys.executable).with_name("lego")
    found = str(here) if here.exists() else shutil.which("lego")
    if not found:
        sys.exit("bench_scenes: the `lego` command is not installed (pip install -e '.[train]')")
    return found


def run_scene(preset: str, seed: int, out: Path, iterations: int | None, train_seed: int = 0) -> dict:
    """Build one scene with ``lego demo`` and score it with ``lego eval scene``; the row's figures."""
    lego, d = _lego(), out / f"{preset}_{seed}"
    env = {**os.environ, "OMP_WAIT_POLICY": "PASSIVE"}
    demo = [lego, "demo", "--seed", str(seed), "--train-seed", str(train_seed), "--preset", preset, "--out", str(d),
            "--overwrite", "--quiet"]
    if iterations is not None:
        demo += ["--iterations", str(iterations)]
    t0 = time.perf_counter()
    subprocess.run(demo, check=True, env=env, stdout=subprocess.DEVNULL)
    evaluated = subprocess.run([lego, "eval", "scene", str(d / "scene"), "--db", str(d / "scene.db"),
                                "--run-dir", str(d / "run"), "--json"], check=True, env=env,
                               capture_output=True, text=True)
    seconds = time.perf_counter() - t0
    report = json.loads(evaluated.stdout)
    seg, q = report["segments"], report["queries"]["summary"]
    return {
        "scene": f"{preset} {seed}", "levels": [lv["miou3d"] for lv in seg["levels"]],
        "mean_3d": seg["mean_miou3d"], "mean_2d": seg["mean_miou2d"], "nodes": seg["n_nodes"],
        "cor": q["cor"]["mIoU"], "flat": q["flat"]["mIoU"], "cor_accuracy": q["cor"]["accuracy"],
        "view_consistency": report["levels"]["lego"]["view_consistency"], "seconds": round(seconds, 1),
    }


def table(rows: list[dict]) -> str:
    depth = max(len(r["levels"]) for r in rows)
    cells = lambda values: "| " + " | ".join(values) + " |"  # noqa: E731
    head = ["scene", *(f"L{k}" for k in range(1, depth + 1)), "mean 3D", "mean 2D", "nodes", "CoR mIoU",
            "flat mIoU", "CoR acc.", "VC", "s"]
    lines = [cells(head), cells(["---"] * len(head))]
    for r in rows:
        levels = [f"{x:.3f}" for x in r["levels"]] + [""] * (depth - len(r["levels"]))
        lines.append(cells([r["scene"], *levels, f"{r['mean_3d']:.3f}", f"{r['mean_2d']:.3f}", str(r["nodes"]),
                            f"{r['cor']:.3f}", f"{r['flat']:.3f}", f"{r['cor_accuracy']:.3f}",
                            f"{r['view_consistency']:.3f}", f"{r['seconds']:.0f}"]))
    if len(rows) > 1:
        mean = lambda key: f"{sum(r[key] for r in rows) / len(rows):.3f}"  # noqa: E731
        lines.append(cells(["**mean**", *[""] * depth, mean("mean_3d"), mean("mean_2d"), "", mean("cor"),
                            mean("flat"), mean("cor_accuracy"), mean("view_consistency"),
                            f"{sum(r['seconds'] for r in rows):.0f}"]))
    return "\n".join(lines)


def _scenes(text: str) -> list[tuple[str, int]]:
    out = []
    for item in filter(None, text.split(",")):
        preset, _, seed = item.partition(":")
        if preset not in ("tabletop", "room", "tiny") or not seed.isdigit():
            raise argparse.ArgumentTypeError(f"a scene is PRESET:SEED with PRESET tabletop|room|tiny, got {item!r}")
        out.append((preset, int(seed)))
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="the tiny preset, seed 0, 300 iterations")
    parser.add_argument("--scenes", type=_scenes, default=None, help="PRESET:SEED,... (default: the eight)")
    parser.add_argument("--iterations", type=int, default=None, help="feature iterations (default: lego demo's)")
    parser.add_argument("--train-seed", type=int, default=0, help="seed of feature training and of the tree (default 0)")
    parser.add_argument("--out", type=Path, default=None, help="folder for the built scenes (default: a temporary one)")
    parser.add_argument("--json", action="store_true", help="print the rows as JSON instead of a table")
    args = parser.parse_args()
    scenes = [("tiny", 0)] if args.quick else (args.scenes or SCENES)
    iterations = 300 if args.quick and args.iterations is None else args.iterations
    with tempfile.TemporaryDirectory(prefix="lego-bench-scenes-") as tmp:
        out = args.out or Path(tmp)
        rows = []
        for preset, seed in scenes:
            rows.append(run_scene(preset, seed, out, iterations, args.train_seed))
            print(f"[bench] {preset} {seed}: mean 3D {rows[-1]['mean_3d']:.3f}, CoR {rows[-1]['cor']:.3f} "
                  f"({rows[-1]['seconds']:.0f} s)", file=sys.stderr, flush=True)
    print(json.dumps(rows, indent=1) if args.json else table(rows))


if __name__ == "__main__":
    main()
