"""Benchmark of the simulated sensors: what each SAM and encoder profile looks like on generated scenes.

    python bench/bench_sensors.py            # tabletop seeds 0-1, room seed 0
    python bench/bench_sensors.py --quick    # tiny seed 0
    python bench/bench_sensors.py --presets tabletop --seeds 0 1 2 --json out.json

Each (preset, seed) is generated and rendered once (cached in ``--cache``, default
``$TMPDIR/lego-bench-sensors``: exactly what ``lego synth --preset P --seed S`` writes). Then, for
every SAM profile (`lego.synthetic.sensors.SamNoise.profile`), the simulated SAM runs on the
renders and `lego.synthetic.sensors.mask_statistics` measures its masks against the ground truth:
masks per view, share of non-nested overlapping pairs, duplicate rate, cross-object and background
rates, tag agreement with depth, mean IoU with the best ground-truth node, and how the scores
correlate with that IoU. For every encoder profile (`lego.synthetic.encoder.EncoderMix.profile`),
the ground-truth region of every visible node of the first ``--encoder-views`` views is cropped
and embedded, and the bench reports the mean cosine with the text of the true label, and the top-1
accuracy of naming it among the scene's labels, with the label's own word and with the first of
its query synonyms (`lego.synthetic.vocabulary.query_names`, nodes whose label has one).
Figures are means over the scenes; per-scene rows go to ``--json``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def prepare_scene(preset: str, seed: int, cache: Path) -> Path:
    """The cached scene directory of (preset, seed) (made on first use)."""
    from lego.synthetic.io import synthesize

    out = cache / f"{preset}-{seed}"
    if not (out / "gt.json").exists():
        t0 = time.perf_counter()
        synthesize(out, preset, seed, sam_profile="mild", encoder_profile="mild", overwrite=True, quiet=True)
        print(f"[bench] prepared {out} in {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    return out


def sam_rows(scene: Path, seed: int) -> list[dict]:
    from PIL import Image

    from lego.synthetic.io import load_ground_truth
    from lego.synthetic.sensors import PROFILES, SamModel, SamNoise, mask_statistics, simulate_sam

    truth = load_ground_truth(scene)
    images = [np.asarray(Image.open(scene / "images" / f"{n}.png"), np.float32)[..., :3] / 255 for n in truth.view_names]
    rows = []
    for profile in PROFILES:
        t0 = time.perf_counter()
        masksets = simulate_sam(truth, seed, SamModel(noise=SamNoise.profile(profile)), images=images)
        t1 = time.perf_counter()
        rows.append({"profile": profile, **mask_statistics(masksets, truth).to_json(),
                     "simulate_s": round(t1 - t0, 2), "measure_s": round(time.perf_counter() - t1, 2)})
    return rows


def encoder_rows(scene: Path, n_views: int, min_pixels: int = 16) -> list[dict]:
    from lego.language.encoders import Crop
    from lego.synthetic.encoder import PROFILES, EncoderMix, MiniLMTextEncoder, SyntheticEncoder
    from lego.synthetic.io import load_ground_truth
    from lego.synthetic.vocabulary import query_names

    truth = load_ground_truth(scene)
    crops, labels = [], []
    for v in range(min(n_views, len(truth.view_names))):
        areas = truth.node_areas(v)
        for node in truth.nodes[1:]:
            if areas[node.id] < min_pixels:
                continue
            mask = truth.node_mask(v, node.id)
            ys, xs = np.nonzero(mask)
            x0, y0, x1, y1 = int(xs.min()), int(ys.min()), int(xs.max()) + 1, int(ys.max()) + 1
            crops.append(Crop(np.zeros((y1 - y0, x1 - x0, 3), np.float32), v, (x0, y0, x1, y1), mask[y0:y1, x0:x1]))
            labels.append(node.label)
    text = MiniLMTextEncoder()
    names = sorted(set(truth.labels[1:]))
    own = text.encode(names)
    synonym_names = [n for n in names if query_names(n)]
    synonyms = text.encode([query_names(n)[0] for n in synonym_names])
    truth_idx = np.array([names.index(lb) for lb in labels])
    truth_text = own[truth_idx]
    has_syn = np.array([lb in synonym_names for lb in labels])
    syn_idx = np.array([synonym_names.index(lb) if lb in synonym_names else -1 for lb in labels])
    rows = []
    for profile in PROFILES:
        t0 = time.perf_counter()
        emb = SyntheticEncoder(truth, EncoderMix.profile(profile), text=text).encode_crops(crops)
        rows.append({
            "profile": profile, "crops": len(crops),
            "cos_true_label": round(float(np.mean(np.sum(emb * truth_text, 1))), 4),
            "top1_label": round(float(np.mean((emb @ own.T).argmax(1) == truth_idx)), 4),
            "top1_synonym": round(float(np.mean((emb[has_syn] @ synonyms.T).argmax(1) == syn_idx[has_syn])), 4),
            "encode_s": round(time.perf_counter() - t0, 2),
        })
    return rows


def _mean_rows(per_scene: list[list[dict]]) -> list[dict]:
    out = []
    for rows in zip(*per_scene):
        row = {"profile": rows[0]["profile"]}
        for key in rows[0]:
            if key != "profile":
                row[key] = round(float(np.mean([r[key] for r in rows])), 4)
        out.append(row)
    return out


def _print_table(title: str, rows: list[dict], keys: list[str]) -> None:
    print(f"\n{title}")
    print("| profile | " + " | ".join(keys) + " |")
    print("|---|" + "---|" * len(keys))
    for r in rows:
        print(f"| {r['profile']} | " + " | ".join(f"{r[k]:.3g}" if isinstance(r[k], float) else str(r[k]) for k in keys) + " |")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--presets", nargs="+", default=None, help="default: tabletop (seeds 0 1) and room (seed 0)")
    ap.add_argument("--seeds", nargs="+", type=int, default=None)
    ap.add_argument("--cache", type=Path, default=Path(os.environ.get("TMPDIR", tempfile.gettempdir())) / "lego-bench-sensors")
    ap.add_argument("--quick", action="store_true", help="tiny seed 0 only")
    ap.add_argument("--encoder-views", type=int, default=6, help="views whose node crops the encoder bench embeds")
    ap.add_argument("--json", type=Path, default=None, help="also write every figure to this JSON file")
    args = ap.parse_args(argv)
    if args.quick:
        scenes = [("tiny", 0)]
    elif args.presets is None:
        scenes = [("tabletop", s) for s in (args.seeds or [0, 1])] + ([("room", 0)] if args.seeds is None else [])
    else:
        scenes = [(p, s) for p in args.presets for s in (args.seeds or [0])]
    args.cache.mkdir(parents=True, exist_ok=True)
    results = {"scenes": [], "sam": None, "encoder": None}
    for preset, seed in scenes:
        scene = prepare_scene(preset, seed, args.cache)
        results["scenes"].append({"scene": f"{preset}-{seed}", "sam": sam_rows(scene, seed),
                                  "encoder": encoder_rows(scene, args.encoder_views)})
        print(f"[bench] measured {preset}-{seed}", file=sys.stderr)
    results["sam"] = _mean_rows([s["sam"] for s in results["scenes"]])
    results["encoder"] = _mean_rows([s["encoder"] for s in results["scenes"]])
    names = ", ".join(s["scene"] for s in results["scenes"])
    _print_table(f"simulated SAM, mean over {names}", results["sam"],
                 ["masks_per_view", "masks_per_view_min", "masks_per_view_max", "non_nested", "duplicate_rate",
                  "cross_object_rate", "background_rate", "tag_agreement", "mean_iou", "score_iou_corr", "simulate_s"])
    _print_table(f"simulated encoder, mean over {names}", results["encoder"],
                 ["crops", "cos_true_label", "top1_label", "top1_synonym", "encode_s"])
    if args.json is not None:
        args.json.write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
