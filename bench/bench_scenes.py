"""The scene protocol behind the downstream figures: ``lego demo`` then ``lego eval scene`` on the
scenes of a split, one table.

    python bench/bench_scenes.py --split dev|test --out DIR [--jobs N] [--iterations N] [--train-seed S]
                                 [--paper] [--set STAGE.FIELD=VALUE ...] [--sam-profile P] [--encoder-profile P]
    python bench/bench_scenes.py --quick [--out DIR]

Splits: ``dev`` is tabletop seeds 0-3 and room seeds 0-1, ``test`` tabletop seeds 100-103 and room
seeds 100-101. A default is chosen on dev only; test is run after a choice and reported beside dev,
never used to choose. ``--scenes PRESET:SEED,...`` runs other scenes; ``--quick`` the tiny preset,
seed 0, 300 iterations.

Each scene is built from nothing, as a user would: ``lego synth --preset P --seed S [profiles] --out
DIR/P_S/scene``, ``lego demo --seed S --preset P --out DIR/P_S [--iterations N] [--paper] [--set ...]``
(which reuses that scene), then ``lego eval scene DIR/P_S/scene --db ... --run-dir ... --json [--paper]
[--set query.FIELD=VALUE ...]`` (the query stage's settings), so a row is reproducible with those three
commands. Scenes run in ``--jobs`` parallel workers, each with
``OMP_NUM_THREADS=1``. Per scene, ``DIR/results/P_S.json`` holds the options, the row and the whole
evaluation; a rerun skips the scenes whose result is there (with the same options: other options
need another ``--out``), and ``DIR/table.md`` is rewritten after every scene. ``--rescore`` runs only
``lego eval scene`` again on the scenes already built there (after a change to the scoring or the
query stage), keeping each build's wall time.

Columns (`lego.eval.segments`, `lego.eval.queries`, `lego.eval.levels`): 3D mIoU over every Gaussian
per level and its mean, the mean precision and recall at IoU >= 0.5, the rendered 2D mean, the
share of Gaussians clustered and the old clustered-only 3D mean; query mIoU and accuracy with
Chain-of-Retrieval and flat, CoR's false positives and no-match precision / recall, the share of
queries parsed as meant, the old clustered-only CoR mIoU; the view consistency of the level stage,
of the granularity baseline and of the scale baseline, and the level stage's margin over the better
baseline (negative: a baseline is more consistent); the wall time of the three commands.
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
from concurrent.futures import ThreadPoolExecutor, as_completed
from pathlib import Path

SPLITS = {
    "dev": [("tabletop", s) for s in range(4)] + [("room", s) for s in range(2)],
    "test": [("tabletop", s) for s in range(100, 104)] + [("room", s) for s in range(100, 102)],
}
QUICK = [("tiny", 0)]
QUICK_ITERATIONS = 300


def _lego() -> str:
    here = Path(sys.executable).with_name("lego")
    found = str(here) if here.exists() else shutil.which("lego")
    if not found:
        sys.exit("bench_scenes: the `lego` command is not installed (pip install -e '.[train]')")
    return found


def commands(preset: str, seed: int, d: Path, options: dict) -> list[list[str]]:
    """The three commands of one scene (synth, demo, eval), with the options passed through."""
    lego = _lego()
    profiles = [arg for flag in ("sam_profile", "encoder_profile") if options[flag] is not None
                for arg in (f"--{flag.replace('_', '-')}", options[flag])]
    synth = [lego, "synth", "--preset", preset, "--seed", str(seed), "--out", str(d / "scene"), "--overwrite", "--quiet",
             *profiles]
    demo = [lego, "demo", "--seed", str(seed), "--train-seed", str(options["train_seed"]), "--preset", preset,
            "--out", str(d), "--quiet", *profiles]  # the same profiles, so the demo reuses that scene
    if options["iterations"] is not None:
        demo += ["--iterations", str(options["iterations"])]
    if options["paper"]:
        demo.append("--paper")
    for item in options["set"]:
        demo += ["--set", item]
    evaluate = [lego, "eval", "scene", str(d / "scene"), "--db", str(d / "scene.db"), "--run-dir", str(d / "run"),
                "--json"]
    if options["paper"]:
        evaluate.append("--paper")
    for item in options["set"]:  # the scoring runs the query stage only
        if item.startswith("query."):
            evaluate += ["--set", item]
    return [synth, demo, evaluate]


def row(scene: str, report: dict, seconds: float) -> dict:
    """The table's figures of one scene's `lego eval scene --json` report."""
    seg, q, lv = report["segments"], report["queries"]["summary"], report["levels"]
    return {
        "scene": scene, "levels": [x["miou3d"] for x in seg["levels"]], "mean_3d": seg["mean_miou3d"],
        "precision": seg["mean_precision"], "recall": seg["mean_recall"], "mean_2d": seg["mean_miou2d"],
        "clustered": seg["clustered"], "mean_3d_clustered": seg["mean_miou3d_clustered"],
        "depth": f"{seg['tree_depth']}/{seg['gt_depth']}", "nodes": seg["n_nodes"],
        "cor": q["cor"]["mIoU"], "cor_accuracy": q["cor"]["accuracy"], "flat": q["flat"]["mIoU"],
        "flat_accuracy": q["flat"]["accuracy"], "false_positives": q["cor"]["false_positives"],
        "negatives": q["negatives"], "no_match_precision": q["cor"]["no_match_precision"],
        "no_match_recall": q["cor"]["no_match_recall"], "parsed": q["parsed_as_generated"],
        "cor_clustered": q["cor"]["mIoU_clustered"],
        "vc_lego": lv["lego"]["view_consistency"], "vc_granularity": lv["granularity"]["view_consistency"],
        "vc_scale": lv["scale"]["view_consistency"],
        "vc_margin": lv["lego"]["view_consistency"] - max(lv["granularity"]["view_consistency"],
                                                          lv["scale"]["view_consistency"]),
        "seconds": round(seconds, 1),
    }


ENV = {"OMP_NUM_THREADS": "1", "NUMBA_NUM_THREADS": "1", "OMP_WAIT_POLICY": "PASSIVE"}


def run_scene(preset: str, seed: int, out: Path, options: dict, rescore: dict | None = None) -> dict:
    """Build and score one scene (see the module docstring); writes and returns its result. With
    `rescore` (the scene's stored result) only ``lego eval scene`` runs again, on the stored build, and
    the row keeps the build's wall time."""
    name, d = f"{preset}_{seed}", out / f"{preset}_{seed}"
    env = {**os.environ, **ENV}
    t0 = time.perf_counter()
    *build, evaluate = commands(preset, seed, d, options)
    for cmd in build if rescore is None else []:
        subprocess.run(cmd, check=True, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    evaluated = subprocess.run(evaluate, check=True, env=env, capture_output=True, text=True)
    seconds = time.perf_counter() - t0 if rescore is None else rescore["row"]["seconds"]
    report = json.loads(evaluated.stdout)
    result = {"scene": name, "options": options, "row": row(f"{preset} {seed}", report, seconds), "report": report}
    if rescore is not None:
        result["rescored"] = True  # scored by a later `lego eval scene` than the one of the build
    path = out / "results" / f"{name}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(result, indent=1))
    tmp.replace(path)
    return result


COLUMNS = [  # (header, key, format)
    ("mean 3D", "mean_3d", ".3f"), ("prec.", "precision", ".3f"), ("recall", "recall", ".3f"),
    ("mean 2D", "mean_2d", ".3f"), ("clustered", "clustered", ".3f"), ("3D clustered", "mean_3d_clustered", ".3f"),
    ("depth", "depth", ""), ("CoR mIoU", "cor", ".3f"), ("CoR acc.", "cor_accuracy", ".3f"),
    ("flat mIoU", "flat", ".3f"), ("flat acc.", "flat_accuracy", ".3f"), ("FP", "false_positives", "d"),
    ("neg.", "negatives", "d"), ("no-match P", "no_match_precision", ".3f"), ("no-match R", "no_match_recall", ".3f"),
    ("parsed", "parsed", ".3f"), ("CoR clustered", "cor_clustered", ".3f"), ("VC", "vc_lego", ".3f"),
    ("VC gran.", "vc_granularity", ".3f"), ("VC scale", "vc_scale", ".3f"), ("VC margin", "vc_margin", "+.3f"),
    ("s", "seconds", ".0f"),
]


def table(rows: list[dict]) -> str:
    """Markdown: one line per scene, then the mean over them (the sum for the time)."""
    depth = max(len(r["levels"]) for r in rows)
    cells = lambda values: "| " + " | ".join(values) + " |"  # noqa: E731
    head = ["scene", *(f"L{k}" for k in range(1, depth + 1)), *(h for h, _, _ in COLUMNS)]
    lines = [cells(head), cells(["---"] * len(head))]
    for r in rows:
        levels = [f"{x:.3f}" for x in r["levels"]] + [""] * (depth - len(r["levels"]))
        lines.append(cells([r["scene"], *levels, *(format(r[k], f) for _, k, f in COLUMNS)]))
    if len(rows) > 1:
        def summary(key: str, fmt: str) -> str:
            if key == "depth":
                return ""
            values = [r[key] for r in rows]
            total = sum(values) if key in ("seconds", "false_positives", "negatives") else sum(values) / len(values)
            return format(total, ".0f" if fmt in ("d", ".0f") else fmt)
        lines.append(cells(["**mean**", *[""] * depth, *(summary(k, f) for _, k, f in COLUMNS)]))
    return "\n".join(lines)


def _scenes(text: str) -> list[tuple[str, int]]:
    out = []
    for item in filter(None, text.split(",")):
        preset, _, seed = item.partition(":")
        if preset not in ("tabletop", "room", "tiny") or not seed.isdigit():
            raise argparse.ArgumentTypeError(f"a scene is PRESET:SEED with PRESET tabletop|room|tiny, got {item!r}")
        out.append((preset, int(seed)))
    return out


def _positive(text: str) -> int:
    if not text.isdigit() or int(text) < 1:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {text!r}")
    return int(text)


def _done(out: Path, name: str, options: dict) -> dict | None:
    """The stored result of scene `name` when it was run with `options` (None when there is none);
    exits when it was run with other options."""
    path = out / "results" / f"{name}.json"
    if not path.exists():
        return None
    try:
        result = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None
    if result.get("options") != options:
        sys.exit(f"bench_scenes: {path} holds a run with other options ({result.get('options')}); "
                 f"give another --out for these ({options})")
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    what = parser.add_mutually_exclusive_group(required=True)
    what.add_argument("--split", choices=sorted(SPLITS), help="dev: tabletop 0-3, room 0-1; test: tabletop 100-103, "
                                                              "room 100-101")
    what.add_argument("--scenes", type=_scenes, help="PRESET:SEED,... instead of a split")
    what.add_argument("--quick", action="store_true", help="the tiny preset, seed 0, 300 iterations")
    parser.add_argument("--out", type=Path, default=None, help="folder of the scenes, results/ and table.md; a rerun "
                                                               "resumes there (required but with --quick)")
    parser.add_argument("--jobs", type=_positive, default=1, help="scenes run at once, each on one thread (default 1)")
    parser.add_argument("--iterations", type=_positive, default=None, help="feature iterations (default: lego demo's)")
    parser.add_argument("--train-seed", type=int, default=0, help="seed of feature training and of the tree (default 0)")
    parser.add_argument("--paper", action="store_true", help="pass --paper to lego demo and lego eval scene (the "
                                                             "paper's method)")
    parser.add_argument("--set", action="append", default=[], metavar="STAGE.FIELD=VALUE",
                        help="pass --set to lego demo, and to lego eval scene for the query stage (repeatable)")
    parser.add_argument("--sam-profile", default=None, help="pass --sam-profile to lego synth (default: its own)")
    parser.add_argument("--encoder-profile", default=None, help="pass --encoder-profile to lego synth (default: its own)")
    parser.add_argument("--rescore", action="store_true", help="run only `lego eval scene` again, with the installed "
                                                               "code, on the scenes already built in --out")
    parser.add_argument("--json", action="store_true", help="print the rows as JSON instead of the table")
    args = parser.parse_args()
    if args.out is None and not args.quick:
        parser.error("--out is required (results are kept there, so a rerun resumes)")
    if args.out is not None and args.out.exists() and not args.out.is_dir():
        parser.error(f"--out {args.out} is a file; give a folder (created if absent)")
    scenes = QUICK if args.quick else SPLITS[args.split] if args.split else args.scenes
    iterations = QUICK_ITERATIONS if args.quick and args.iterations is None else args.iterations
    options = {"iterations": iterations, "train_seed": args.train_seed, "paper": args.paper, "set": args.set,
               "sam_profile": args.sam_profile, "encoder_profile": args.encoder_profile}
    with tempfile.TemporaryDirectory(prefix="lego-bench-scenes-") as tmp:
        out = args.out or Path(tmp)
        results = {f"{p}_{s}": _done(out, f"{p}_{s}", options) for p, s in scenes}
        if args.rescore:  # the built scenes, scored again
            todo = [(p, s, results[f"{p}_{s}"]) for p, s in scenes if results[f"{p}_{s}"] is not None]
        else:
            todo = [(p, s, None) for p, s in scenes if results[f"{p}_{s}"] is None]
        for name, r in results.items():
            if args.rescore and r is None:
                print(f"[bench] {name}: not built in {out}, left out", file=sys.stderr, flush=True)
            elif r is not None and not args.rescore:
                print(f"[bench] {name}: done before, skipped", file=sys.stderr, flush=True)
        failed = []
        with ThreadPoolExecutor(max_workers=args.jobs) as pool:
            running = {pool.submit(run_scene, p, s, out, options, r): f"{p}_{s}" for p, s, r in todo}
            for future in as_completed(running):
                name = running[future]
                try:
                    results[name] = future.result()
                except subprocess.CalledProcessError as e:
                    failed.append(name)
                    tail = (e.stderr or "").strip().splitlines()[-3:]
                    print(f"[bench] {name}: `{' '.join(map(str, e.cmd[:3]))}` failed (exit {e.returncode}): "
                          f"{' / '.join(tail)}", file=sys.stderr, flush=True)
                    continue
                r = results[name]["row"]
                print(f"[bench] {name}: mean 3D {r['mean_3d']:.3f}, CoR {r['cor']:.3f}, FP {r['false_positives']} "
                      f"({r['seconds']:.0f} s)", file=sys.stderr, flush=True)
                done = [results[f"{p}_{s}"]["row"] for p, s in scenes if results[f"{p}_{s}"] is not None]
                (out / "table.md").write_text(table(done) + "\n")
        rows = [results[f"{p}_{s}"]["row"] for p, s in scenes if results[f"{p}_{s}"] is not None]
        if rows:
            (out / "table.md").write_text(table(rows) + "\n")
            print(json.dumps(rows, indent=1) if args.json else table(rows))
    if failed:
        sys.exit(f"bench_scenes: {len(failed)} scene(s) failed: {', '.join(failed)}")


if __name__ == "__main__":
    main()
