"""`lego masks` on a tiny instant-ngp scene written here (CliRunner, real loader, real mask sources)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from PIL import Image
from typer.testing import CliRunner

from lego.masks.maskset import MaskSet
from lego_cli.lego import app


@pytest.fixture()
def scene(tmp_path):
    """Two 32 x 24 views of a bright square, transforms.json (instant-ngp), masks/<stem>.npz."""
    root = tmp_path / "scene"
    (root / "images").mkdir(parents=True)
    (root / "masks").mkdir()
    frames = []
    for i, stem in enumerate(("a", "b")):
        img = np.full((24, 32, 3), 30, np.uint8)
        img[6:18, 8 + 4 * i: 20 + 4 * i] = 235
        Image.fromarray(img).save(root / "images" / f"{stem}.png")
        pose = np.eye(4)
        pose[0, 3] = i
        frames.append({"file_path": f"images/{stem}.png", "transform_matrix": pose.tolist()})
        masks = np.zeros((2, 24, 32), bool)
        masks[0] = True
        masks[1, 6:18, 8 + 4 * i: 20 + 4 * i] = True
        MaskSet(masks, [0, 1], [0.9, 0.8]).save(root / "masks" / f"{stem}.npz")
    (root / "transforms.json").write_text(json.dumps(
        {"fl_x": 30.0, "fl_y": 30.0, "cx": 16.0, "cy": 12.0, "w": 32, "h": 24, "frames": frames}))
    return root


def run(*args):
    return CliRunner().invoke(app, ["masks", *map(str, args)])


def test_files_source_round_trip_with_overlay(scene, tmp_path):
    out = tmp_path / "out"
    result = run(scene, "--out", out, "--json", "--view", "b")
    assert result.exit_code == 0, result.output
    summary = json.loads(result.stdout)
    assert summary["source"] == "files" and summary["total_masks"] == 4
    assert [v["view"] for v in summary["views"]] == ["a", "b"]
    assert summary["views"][1]["by_granularity"] == {"whole": 1, "part": 1, "subpart": 0, "unknown": 0}
    assert summary["overlay"].endswith("overlay_b.png") and Image.open(summary["overlay"]).width > 0
    back = MaskSet.load(out / "b.npz")
    np.testing.assert_array_equal(back.masks, MaskSet.load(scene / "masks" / "b.npz").masks)
    again = run(scene, "--source", f"files:{out}", "--out", tmp_path / "out2", "--json", "--downscale", "2")
    assert again.exit_code == 0, again.output
    assert json.loads(again.stdout)["views"][0]["size"] == [16, 12]


def test_sam_onnx_and_classical_sources(scene, tmp_path, sam_dir):
    result = run(scene, "--source", f"sam-onnx:{sam_dir}", "--points-per-side", "4", "--out", tmp_path / "s", "--json")
    assert result.exit_code == 0, result.output
    summary = json.loads(result.stdout)
    assert summary["total_masks"] > 0 and summary["views"][0]["by_granularity"]["unknown"] == 0
    result = run(scene, "--source", "classical", "--out", tmp_path / "c", "--quiet")
    assert result.exit_code == 0, result.output
    assert sorted(p.name for p in (tmp_path / "c").iterdir()) == ["a.npz", "b.npz", "overlay_a.png"]


@pytest.mark.parametrize("args,message", [
    (["--source", "synthetic"], "only for scenes of the synthetic world"),
    (["--source", "sam-onnx"], "needs the model directory"),
    (["--source", "classical", "--points-per-side", "8"], "--points-per-side applies to --source sam-onnx"),
    (["--view", "zzz"], "no view 'zzz'"),
    (["--device", "tpu"], "--device must be cpu or cuda"),
])
def test_bad_options_exit_2_and_write_nothing(scene, tmp_path, args, message):
    out = tmp_path / "never"
    result = run(scene, "--out", out, *args)
    assert result.exit_code == 2 and result.output.startswith("Error: ") and message in result.output, result.output
    assert not out.exists()


def test_out_must_not_be_the_source_folder(scene):
    result = run(scene, "--out", scene / "masks")
    assert result.exit_code == 2 and "is the folder the masks are read from" in result.output


def test_an_out_folder_with_files_needs_force(scene, tmp_path):
    out = tmp_path / "keep"
    out.mkdir()
    (out / "a.npz").write_bytes(b"mine")
    result = run(scene, "--out", out)
    assert result.exit_code == 2 and "already has files" in result.output and "--force" in result.output
    assert (out / "a.npz").read_bytes() == b"mine"
    result = run(scene, "--out", out, "--force", "--quiet")
    assert result.exit_code == 0, result.output
    assert MaskSet.load(out / "a.npz").masks.shape == (2, 24, 32)
    (tmp_path / "afile").write_text("x")
    result = run(scene, "--out", tmp_path / "afile")
    assert result.exit_code == 2 and "is a file" in result.output
