"""The README's benchmark table: the per-scene results of several `bench_scenes.py` runs, one row per
run and scene family, each the mean over the scenes that finished.

    python bench/bench_table.py "dev, defaults, realistic=OUT1" "dev, paper, realistic=OUT2" ...

Each OUT is the ``--out`` folder of a ``bench/bench_scenes.py`` run; its ``results/*.json`` are read
(the rows `bench_scenes.row` wrote). A row names the scenes it averages, and those that were tried
(their folder exists) but left no result: a build that failed (bench_scenes prints why) or one still
running. The time is the mean wall time of one scene (``lego synth`` + ``lego demo`` + ``lego eval
scene``).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

COLUMNS = (  # header, row key, format
    ("3D mIoU (every Gaussian)", "mean_3d", ".3f"),
    ("precision", "precision", ".3f"),
    ("recall", "recall", ".3f"),
    ("3D mIoU (clustered only)", "mean_3d_clustered", ".3f"),
    ("CoR mIoU", "cor", ".3f"),
    ("flat mIoU", "flat", ".3f"),
    ("CoR acc.", "cor_accuracy", ".3f"),
    ("no-match P", "no_match_precision", ".3f"),
    ("no-match R", "no_match_recall", ".3f"),
    ("view consistency - best baseline", "vc_margin", "+.3f"),
)


def load(out: Path) -> tuple[list[dict], list[str]]:
    """The rows of `out`'s results, and the scenes tried there without a result (``tabletop 0``)."""
    rows = []
    for path in sorted((out / "results").glob("*.json")):
        try:
            rows.append(json.loads(path.read_text())["row"])
        except (OSError, ValueError, KeyError) as exc:
            sys.exit(f"bench_table: cannot read {path}: {exc}")
    done = {r["scene"] for r in rows}
    tried = [d.name.replace("_", " ") for d in sorted(out.iterdir()) if d.is_dir() and (d / "scene").is_dir()]
    return rows, [t for t in tried if t not in done]


def table(runs: list[tuple[str, tuple[list[dict], list[str]]]]) -> str:
    cells = lambda values: "| " + " | ".join(values) + " |"  # noqa: E731
    head = ["run", "scenes", *(h for h, _, _ in COLUMNS), "FP / negatives", "min / scene"]
    lines = [cells(head), cells(["---"] * len(head))]
    for label, (rows, missing) in runs:
        for family in ("tabletop", "room"):
            mine = [r for r in rows if r["scene"].startswith(family)]
            if not mine:
                continue
            mean = lambda key: sum(r[key] for r in mine) / len(mine)  # noqa: E731
            seeds = ", ".join(r["scene"].split()[-1] for r in mine)
            absent = [m.split()[-1] for m in missing if m.startswith(family)]
            if absent:
                seeds += f" (no result: {', '.join(absent)})"
            fp = f"{sum(r['false_positives'] for r in mine)} / {sum(r['negatives'] for r in mine)}"
            lines.append(cells([label, f"{family} {seeds}", *(format(mean(k), f) for _, k, f in COLUMNS), fp,
                                f"{mean('seconds') / 60:.1f}"]))
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("runs", nargs="+", metavar="LABEL=OUT", help="a row label and a bench_scenes --out folder")
    args = ap.parse_args()
    runs = []
    for item in args.runs:
        label, sep, out = item.rpartition("=")
        if not sep or not Path(out).is_dir():
            ap.error(f"expected LABEL=OUT with OUT a bench_scenes --out folder, got {item!r}")
        runs.append((label, load(Path(out))))
    print(table(runs))


if __name__ == "__main__":
    main()
