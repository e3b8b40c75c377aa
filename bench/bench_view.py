"""The viewer's figures: time to open, the page's own frame time, a field of a million Gaussians.

For each case: the seconds from the command to a served viewer (reading the database or scene and the
field, starting viser), the seconds until a headless chromium page is connected, the median interval
between the page's animation frames over 3 s (software WebGL here: a GPU browser is far faster), and
the page's JavaScript heap after the field arrived.

    python bench/bench_view.py --db demo-out/scene.db      # the demo scene
    python bench/bench_view.py --million                    # 1,000,000 random Gaussians (points mode)
    python bench/bench_view.py --quick                      # the tiny synthetic scene folder

Needs Debian's chromium and chromium-driver.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def _browser():
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    opts = webdriver.ChromeOptions()
    opts.binary_location = shutil.which("chromium")
    for arg in ("--headless=new", "--no-sandbox", "--disable-dev-shm-usage", "--window-size=1100,700",
                "--enable-unsafe-swiftshader", "--use-angle=swiftshader", "--ignore-gpu-blocklist",
                "--enable-precise-memory-info"):
        opts.add_argument(arg)
    driver = webdriver.Chrome(service=Service(shutil.which("chromedriver")), options=opts)
    driver.set_page_load_timeout(300)
    driver.set_script_timeout(300)
    return driver


def measure(source: Path, ref: str | None = None, scene: Path | None = None) -> dict:
    from lego.view.app import Viewer
    from lego.view.data import load_view_data

    t0 = time.perf_counter()
    data = load_view_data(source, ref, scene=scene)
    viewer = Viewer(data, port=0)
    served = time.perf_counter() - t0
    driver = _browser()
    try:
        t1 = time.perf_counter()
        driver.get(viewer.url)
        viewer.wait_for_client(300)
        connected = time.perf_counter() - t1
        time.sleep(5)
        stamps = driver.execute_async_script(
            "const done = arguments[0]; const t = []; const t0 = performance.now();"
            "function f(now) { t.push(now); if (now - t0 < 3000) requestAnimationFrame(f); else done(t); }"
            "requestAnimationFrame(f);")
        heap = driver.execute_script("return performance.memory ? performance.memory.usedJSHeapSize : null")
        gaps = np.diff(np.asarray(stamps, float))
        return {"source": str(source), "gaussians": data.n, "points_mode": data.points_mode,
                "served_s": round(served, 2), "page_connected_s": round(connected, 2),
                "median_frame_ms": round(float(np.median(gaps)), 1) if gaps.size else None,
                "js_heap_mb": round(heap / 2**20, 1) if heap else None}
    finally:
        driver.quit()
        viewer.stop()


def million_field(folder: Path, n: int = 1_000_000) -> Path:
    """A scene folder holding `n` random Gaussians in a unit ball and one camera looking at them."""
    import torch

    from lego.scene.gaussians import Gaussians
    from lego.scene.ply import write_ply

    rng = np.random.default_rng(0)
    means = rng.normal(size=(n, 3)).astype(np.float32)
    g = Gaussians(torch.from_numpy(means), torch.tensor([[1.0, 0, 0, 0]]).repeat(n, 1),
                  torch.full((n, 3), 0.01), torch.full((n,), 0.8), torch.from_numpy(rng.normal(size=(n, 1, 3)).astype(np.float32)))
    folder.mkdir(parents=True, exist_ok=True)
    write_ply(folder / "gaussians.ply", g)
    from PIL import Image

    (folder / "images").mkdir(exist_ok=True)
    Image.fromarray(np.zeros((64, 64, 3), np.uint8)).save(folder / "images" / "v0.png")
    c2w = [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 6], [0, 0, 0, 1]]  # OpenGL: looking down -z at the ball
    (folder / "transforms.json").write_text(json.dumps({"camera_angle_x": 0.8, "frames": [
        {"file_path": "images/v0", "transform_matrix": c2w}]}))
    return folder


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--db", type=Path)
    ap.add_argument("--ref")
    ap.add_argument("--scene", type=Path)
    ap.add_argument("--million", action="store_true")
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args()
    if not (shutil.which("chromium") and shutil.which("chromedriver")):
        sys.exit("needs chromium and chromedriver (apt-get install chromium chromium-driver)")
    if not (args.quick or args.db or args.million):
        ap.error("choose --db, --million or --quick")
    with tempfile.TemporaryDirectory() as tmp:  # each case printed as soon as it is measured
        if args.quick:
            from lego.synthetic.io import synthesize

            synthesize(Path(tmp) / "tiny", preset="tiny", seed=0)
            print(json.dumps(measure(Path(tmp) / "tiny")), flush=True)
        if args.db:
            print(json.dumps(measure(args.db, args.ref, args.scene)), flush=True)
        if args.million:
            print(json.dumps(measure(million_field(Path(tmp) / "million"))), flush=True)


if __name__ == "__main__":
    main()
