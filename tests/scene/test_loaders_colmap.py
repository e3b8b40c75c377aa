"""COLMAP text and binary models written by the tests, read by `load_scene`."""

from __future__ import annotations

import numpy as np
import pytest
from input_files import COLMAP_MODELS as MODELS
from input_files import COLORS, POINTS
from input_files import colmap_poses as _poses
from input_files import write_colmap_model as _write_model

from lego.errors import SceneError
from lego.scene.loaders import load_scene
from lego.scene.undistort import UndistortedSceneRecord


@pytest.mark.parametrize("binary", [False, True], ids=["text", "binary"])
@pytest.mark.parametrize("model", list(MODELS))
def test_colmap_models(tmp_path, model, binary):
    names = _write_model(tmp_path, model, binary)
    rec = load_scene(tmp_path)
    assert rec.format == "colmap" and len(rec) == 3
    assert rec.cameras.names == [n[:-4] for n in names] and rec.image_paths[0] == tmp_path / "images" / names[0]
    vms, _ = _poses()
    assert np.allclose(rec.cameras.viewmats.numpy(), np.stack(vms), atol=1e-5)
    p = MODELS[model][1]
    fx, fy, cx, cy = (p[0], p[0], p[1], p[2]) if model in ("SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL") else p[:4]
    assert np.allclose(rec.cameras.Ks[0].numpy(), [[fx, 0, cx], [0, fy, cy], [0, 0, 1]])
    assert rec.cameras.size(2) == (64, 48)
    assert np.allclose(rec.points.xyz, POINTS) and np.allclose(rec.points.rgb, COLORS / 255.0)
    distorted = model in ("SIMPLE_RADIAL", "RADIAL", "OPENCV")
    assert isinstance(rec, UndistortedSceneRecord) == distorted
    if distorted:
        expect = {"SIMPLE_RADIAL": [0.05, 0, 0, 0, 0], "RADIAL": [0.05, -0.01, 0, 0, 0],
                  "OPENCV": [0.05, -0.01, 0.001, -0.002, 0]}[model]
        assert rec.distortion[1].tolist() == pytest.approx(expect)
    assert rec.image(0).shape == (48, 64, 3)


def test_colmap_model_folder_given_directly_and_missing_image(tmp_path):
    names = _write_model(tmp_path, "PINHOLE", binary=True)
    (tmp_path / "images" / names[1]).unlink()
    with pytest.warns(UserWarning, match="img_1.png"):
        rec = load_scene(tmp_path / "sparse" / "0")
    assert len(rec) == 2 and rec.missing_images == ["img_1.png"] and rec.root == tmp_path


def test_colmap_errors(tmp_path):
    _write_model(tmp_path, "PINHOLE", binary=True)
    data = (tmp_path / "sparse" / "0" / "images.bin").read_bytes()
    (tmp_path / "sparse" / "0" / "images.bin").write_bytes(data[:60])
    with pytest.raises(SceneError, match="truncated"):
        load_scene(tmp_path)
    fish = tmp_path / "fish"
    _write_model(fish, "PINHOLE", binary=False)
    (fish / "sparse" / "0" / "cameras.txt").write_text("1 OPENCV_FISHEYE 64 48 50 50 32 24 0.1 0 0 0\n")
    with pytest.raises(SceneError, match="OPENCV_FISHEYE.*image_undistorter"):
        load_scene(fish)
    bad = tmp_path / "bad"
    _write_model(bad, "PINHOLE", binary=False)
    (bad / "sparse" / "0" / "cameras.txt").write_text("1 PINHOLE 64 48 50 50 32\n")
    with pytest.raises(SceneError, match="3 parameters, expected 4"):
        load_scene(bad)
