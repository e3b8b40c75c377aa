"""`lego view` in a real headless browser (Debian's chromium + chromedriver, driven by selenium).

The tiny synthetic scene is built for real (few feature iterations), the viewer serves it on
loopback, and the browser is driven through the viewer's own controls: the page loads and the canvas
shows the splats, moving the level slider to 2 re-colours them, a query typed into the box
highlights the node the query engine answers. Screenshots are kept in ``test-artifacts/``.
"""

from __future__ import annotations

import io
import json
import os
import shutil
import time
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from lego_cli.lego import app as lego_app

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
DRIVER = shutil.which("chromedriver")
ARTIFACTS = Path(__file__).resolve().parents[2] / "test-artifacts"

if not (CHROMIUM and DRIVER):
    if os.environ.get("CI"):
        raise RuntimeError("CI needs Debian's chromium and chromium-driver for the viewer test (see .ci/run)")
    pytest.skip("chromium and chromedriver are not installed (apt-get install chromium chromium-driver)",
                allow_module_level=True)


@pytest.fixture(scope="module")
def tiny_db(tmp_path_factory):
    root = tmp_path_factory.mktemp("view")
    scene, db = root / "scene", root / "scene.db"
    r = CliRunner().invoke(lego_app, ["synth", "--preset", "tiny", "--out", str(scene), "--quiet",
                                      "--sam-profile", "mild", "--encoder-profile", "mild"])  # about the viewer, not the sensors
    assert r.exit_code == 0, r.output
    r = CliRunner().invoke(lego_app, ["build", str(scene), "--db", str(db), "--run-dir", str(root / "run"),
                                      "--masks", "synthetic", "--encoder", "synthetic", "--iterations", "300", "-q"])
    assert r.exit_code == 0, r.output
    return db


@pytest.fixture(scope="module")
def browser():
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    opts = webdriver.ChromeOptions()
    opts.binary_location = CHROMIUM
    for arg in ("--headless=new", "--no-sandbox", "--disable-dev-shm-usage", "--window-size=1100,700",
                "--enable-unsafe-swiftshader", "--use-angle=swiftshader", "--ignore-gpu-blocklist"):
        opts.add_argument(arg)
    driver = webdriver.Chrome(service=Service(DRIVER), options=opts)
    driver.set_page_load_timeout(180)
    driver.set_script_timeout(180)
    yield driver
    driver.quit()


def _shot(driver, name: str) -> np.ndarray:
    from PIL import Image

    for _ in range(5):  # a renderer busy with software WebGL can miss one screenshot request
        try:
            png = driver.get_screenshot_as_png()
            break
        except Exception:  # selenium's TimeoutException and friends
            time.sleep(2)
    else:
        raise AssertionError("the browser never answered a screenshot request")
    ARTIFACTS.mkdir(exist_ok=True)
    (ARTIFACTS / f"viewer-{name}.png").write_bytes(png)
    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(np.float32)


def _until(predicate, timeout: float = 90.0, what: str = "") -> None:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if predicate():
            return
        time.sleep(0.2)
    raise AssertionError(f"timed out waiting for {what}")


def _scene_area(img: np.ndarray) -> np.ndarray:
    """The left 55 % of the page: the 3D canvas, beside the control panel."""
    return img[:, : int(img.shape[1] * 0.55)]


def _settle(driver, viewer, seconds: float = 4.0) -> None:
    """Wait until the browser has drawn the latest splats (two animation frames), then a little more
    for the splat sorter."""
    driver.execute_async_script("const done = arguments[0]; requestAnimationFrame(() => requestAnimationFrame(done));")
    time.sleep(seconds)


def test_the_viewer_in_a_browser(tiny_db, browser):
    from selenium.webdriver.common.by import By
    from selenium.webdriver.common.keys import Keys

    from lego.view.app import Viewer
    from lego.view.data import load_view_data
    from lego_graph.query import query

    data = load_view_data(tiny_db)
    viewer = Viewer(data, port=0)
    try:
        browser.get(viewer.url)
        assert viewer.wait_for_client(120), "the page never connected to the viewer"
        _until(lambda: browser.find_elements(By.CSS_SELECTOR, "canvas"), what="the canvas")
        _settle(browser, viewer, 8.0)

        # The page loads and the canvas is not blank: the splats differ from the background.
        first = _scene_area(_shot(browser, "level0"))
        assert first.std() > 12.0, f"the canvas looks blank (pixel std {first.std():.1f})"
        frame_ms = browser.execute_async_script(
            "const done = arguments[0]; const t = []; const t0 = performance.now();"
            "function f(now) { t.push(now); if (now - t0 < 2000) requestAnimationFrame(f); else done(t); }"
            "requestAnimationFrame(f);")
        gaps = np.diff(np.asarray(frame_ms, float))
        ARTIFACTS.mkdir(exist_ok=True)
        (ARTIFACTS / "viewer-frames.json").write_text(json.dumps(
            {"frames": len(frame_ms), "median_frame_ms": float(np.median(gaps)) if gaps.size else None}))

        # The level control, typed into as a person would: level 2 re-colours the splats.
        updates = viewer.state.updates
        level = browser.find_element(By.XPATH, "//label[normalize-space()='Level']/following::input[@inputmode='decimal'][1]")
        level.click()
        level.send_keys(Keys.CONTROL, "a")
        level.send_keys("2", Keys.ENTER)
        _until(lambda: viewer.state.level == 2 and viewer.state.updates > updates, what="level 2")
        _settle(browser, viewer)
        level2 = _scene_area(_shot(browser, "level2"))
        changed = np.abs(level2 - first).mean(axis=2) > 30
        assert changed.mean() > 0.01, f"level 2 changed only {100 * changed.mean():.2f} % of the canvas"

        # A query typed into the box highlights the node the query engine answers.
        text = "the handle of the mug"
        expected = query(data.graph, text).results[0].node_id
        box = browser.find_element(By.XPATH, "//label[normalize-space()='Ask']/following::input[1]")
        box.click()
        box.send_keys(text)
        _until(lambda: viewer.query_box.value == text, what="the query text")
        browser.find_element(By.XPATH, "//button[normalize-space()='Find']").click()
        _until(lambda: viewer.state.highlighted and viewer.state.selected is not None, what="the answer")
        assert viewer.state.highlighted[0] == expected and viewer.state.selected == expected
        assert f"#{expected}" in viewer.state.answer
        _settle(browser, viewer)
        answered = _scene_area(_shot(browser, "query"))
        # Everything but the answer is dimmed to pale grey: the canvas loses most of its saturation.
        sat = lambda img: (img.max(axis=2) - img.min(axis=2)).mean()  # noqa: E731
        assert sat(answered) < sat(level2), (sat(answered), sat(level2))
    finally:
        viewer.stop()


def test_a_scene_folder_before_a_build_shows_the_field_alone(tmp_path):
    r = CliRunner().invoke(lego_app, ["synth", "--preset", "tiny", "--out", str(tmp_path / "s"), "--quiet"])
    assert r.exit_code == 0, r.output
    r = CliRunner().invoke(lego_app, ["view", str(tmp_path / "s"), "--port", "0", "--seconds", "0.5", "--json", "-q"])
    assert r.exit_code == 0, r.output
    info = json.loads(r.stdout)
    assert info["levels"] == [] and info["gaussians"] > 1000 and info["cameras"] > 3
    assert info["url"].startswith("http://127.0.0.1:")


def test_bad_input_is_refused_before_anything_starts(tmp_path):
    r = CliRunner().invoke(lego_app, ["view", str(tmp_path / "missing.db")])
    assert r.exit_code == 2 and "does not exist" in r.stderr
    r = CliRunner().invoke(lego_app, ["view", str(tmp_path), "--port", "70000"])
    assert r.exit_code == 2 and "--port" in r.stderr
