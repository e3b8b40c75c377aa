"""Benchmark: the mask sources' own CPU cost per view (lego.masks).

    python bench/bench_masks.py [--quick]

1. **SAM AMG host side.** `SamOnnxMaskGenerator.generate` with the tiny SAM-shaped ONNX pair of the
   tests (tests/fixtures/tiny_sam.py) on an H x W image with SAM's default 32 x 32 grid. The tiny
   decoder returns full-resolution logits [64, 4, H, W] per batch as SAM's does; the time of the
   decoder runs alone is printed too, and the difference is what the AMG logic itself (stability
   scores, thresholds, boxes, NMS, packing) adds to the real networks' time, on the CPU, even when
   the networks run on a GPU. The image holds 12 bright squares so many prompts produce masks.
2. **Compressed RLE import.** `read_sam_json` on 100 compressed-RLE masks of random blobs at H x W
   (the pure-Python decoder of `rle_string_to_counts`).
3. **Classical fallback.** `classical_masks` (Felzenszwalb at three scales) on a view of the fox
   scene at 1/4 and 1/8 of 1080 x 1920, when ../shared/data is present.

Prints seconds per view. Timings depend on the machine (report them with the command line).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests"))

from fixtures.coco_rle import encode_counts  # noqa: E402
from fixtures.tiny_sam import make_model_dir  # noqa: E402
from lego.masks.classical import classical_masks  # noqa: E402
from lego.masks.files import read_sam_json  # noqa: E402
from lego.masks.maskset import MaskSet  # noqa: E402
from lego.masks.sam_onnx import (  # noqa: E402
    SamAmgSettings, SamOnnxMaskGenerator, build_point_grid, preprocess_shape)


def timed(fn, repeats: int) -> tuple[float, object]:
    best, result = float("inf"), None
    for _ in range(repeats):
        t = time.perf_counter()
        result = fn()
        best = min(best, time.perf_counter() - t)
    return best, result


def bench_amg(tmp: Path, H: int, W: int, repeats: int) -> None:
    model = make_model_dir(tmp / "tiny-sam")
    img = np.zeros((H, W, 3), np.uint8)
    rng = np.random.default_rng(0)
    for _ in range(12):
        y, x = rng.integers(0, H - H // 5), rng.integers(0, W - W // 5)
        img[y: y + H // 5, x: x + W // 5] = 255
    gen = SamOnnxMaskGenerator(model, SamAmgSettings())
    seconds, ms = timed(lambda: gen.generate(img), repeats)
    emb = gen.embed(img)
    nh, nw = preprocess_shape(H, W, gen.config.image_size)
    points = build_point_grid(32) * [W, H] * [nw / W, nh / H]

    def decode_only():
        for start in range(0, len(points), 64):
            gen.decode(emb, points[start:start + 64].astype(np.float32), (H, W))

    decode_s, _ = timed(decode_only, repeats)
    print(f"SAM AMG, {W}x{H}, 32x32 grid: {seconds:.2f} s/view in all, of which the tiny networks "
          f"{decode_s:.2f} s; AMG logic {seconds - decode_s:.2f} s/view; {len(ms)} masks kept")


def bench_rle(tmp: Path, H: int, W: int, repeats: int) -> None:
    rng = np.random.default_rng(1)
    yy, xx = np.mgrid[:H, :W]
    masks = np.stack([((yy - rng.uniform(0, H)) ** 2 + (xx - rng.uniform(0, W)) ** 2
                       < rng.uniform(0.02, 0.2) * H * W) ^ (rng.random((H, W)) < 0.002) for _ in range(100)])
    rles = MaskSet(masks, np.full(100, -1), np.ones(100)).to_rle()
    path = tmp / "view.json"
    path.write_text(json.dumps([{"segmentation": {"size": r["size"], "counts": encode_counts(r["counts"])},
                                 "predicted_iou": 0.9, "stability_score": 0.95} for r in rles]))
    seconds, _ = timed(lambda: read_sam_json(path), repeats)
    runs = sum(len(r["counts"]) for r in rles)
    print(f"compressed RLE import, 100 masks {W}x{H} ({runs} runs): {seconds:.2f} s/view")


def bench_classical(quick: bool) -> None:
    path = REPO.parent / "shared" / "data" / "fox" / "images" / "0001.jpg"
    if not path.exists():
        print(f"classical: skipped ({path} not found)")
        return
    from PIL import Image

    with Image.open(path) as im:
        im = im.convert("RGB")
        for factor in ((8,) if quick else (4, 8)):
            small = np.asarray(im.resize((im.width // factor, im.height // factor), Image.Resampling.BOX))
            seconds, ms = timed(lambda: classical_masks(small), 1 if quick else 2)
            counts = np.bincount(ms.granularity, minlength=3).tolist()
            print(f"classical (Felzenszwalb x3), fox {small.shape[1]}x{small.shape[0]}: {seconds:.2f} s/view, "
                  f"masks whole/part/subpart {counts}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="smaller images, one repeat")
    args = parser.parse_args()
    H, W = (135, 240) if args.quick else (270, 480)
    repeats = 1 if args.quick else 3
    with tempfile.TemporaryDirectory() as tmp:
        bench_amg(Path(tmp), H, W, repeats)
        bench_rle(Path(tmp), H * 2, W * 2, repeats)
    bench_classical(args.quick)


if __name__ == "__main__":
    main()
