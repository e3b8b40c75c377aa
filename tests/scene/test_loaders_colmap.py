"""COLMAP text and binary models written by the tests, read by `load_scene`."""

from __future__ import annotations

import struct

import numpy as np
import pytest
import torch
from PIL import Image

from lego.errors import SceneError
from lego.scene.cameras import look_at
from lego.scene.loaders import load_scene
from lego.scene.undistort import UndistortedSceneRecord

# model -> (COLMAP model id, params for a 64x48 image)
MODELS = {
    "SIMPLE_PINHOLE": (0, [50.0, 32.0, 24.0]),
    "PINHOLE": (1, [50.0, 52.0, 31.5, 24.5]),
    "SIMPLE_RADIAL": (2, [50.0, 32.0, 24.0, 0.05]),
    "RADIAL": (3, [50.0, 32.0, 24.0, 0.05, -0.01]),
    "OPENCV": (4, [50.0, 52.0, 31.5, 24.5, 0.05, -0.01, 0.001, -0.002]),
}
EYES = [(2.0, -3.0, 1.0), (-2.5, -2.0, 1.5), (0.5, 3.0, 2.0)]
POINTS = np.array([[0.1, 0.2, 0.3], [-0.5, 0.0, 0.2], [0.3, -0.4, -0.1]])
COLORS = np.array([[255, 0, 0], [0, 128, 255], [10, 20, 30]])


def _rotmat_to_qvec(R: np.ndarray) -> np.ndarray:
    w = np.sqrt(max(1e-12, 1 + R[0, 0] + R[1, 1] + R[2, 2])) / 2
    return np.array([w, (R[2, 1] - R[1, 2]) / (4 * w), (R[0, 2] - R[2, 0]) / (4 * w), (R[1, 0] - R[0, 1]) / (4 * w)])


def _poses():
    vms = [look_at(torch.tensor(e), torch.zeros(3)).double().numpy() for e in EYES]
    return vms, [(_rotmat_to_qvec(v[:3, :3]), v[:3, 3]) for v in vms]


def _write_model(root, model: str, binary: bool):
    sparse = root / "sparse" / "0"
    sparse.mkdir(parents=True)
    (root / "images").mkdir()
    model_id, params = MODELS[model]
    _, poses = _poses()
    names = [f"img_{i}.png" for i in range(len(EYES))]
    for n in names:
        Image.fromarray(np.full((48, 64, 3), 100, np.uint8)).save(root / "images" / n)
    if binary:
        with open(sparse / "cameras.bin", "wb") as f:
            f.write(struct.pack("<Q", 1) + struct.pack("<iiQQ", 1, model_id, 64, 48) + struct.pack(f"<{len(params)}d", *params))
        with open(sparse / "images.bin", "wb") as f:
            f.write(struct.pack("<Q", len(names)))
            for i, ((q, t), n) in enumerate(zip(poses, names)):
                f.write(struct.pack("<i7di", i + 1, *q, *t, 1) + n.encode() + b"\0")
                f.write(struct.pack("<Q", 2) + struct.pack("<ddq", 10.0, 12.0, 1) + struct.pack("<ddq", 3.0, 4.0, -1))
        with open(sparse / "points3D.bin", "wb") as f:
            f.write(struct.pack("<Q", len(POINTS)))
            for i, (p, c) in enumerate(zip(POINTS, COLORS)):
                f.write(struct.pack("<Q3d3Bd", i + 1, *p, *[int(v) for v in c], 0.5) + struct.pack("<Q", 2)
                        + struct.pack("<ii", 1, 0) + struct.pack("<ii", 2, 0))
    else:
        (sparse / "cameras.txt").write_text(
            "# Camera list with one line of data per camera:\n" f"1 {model} 64 48 " + " ".join(map(repr, params)) + "\n")
        lines = ["# Image list with two lines of data per image:"]
        for i, ((q, t), n) in enumerate(zip(poses, names)):
            lines.append(f"{i + 1} " + " ".join(repr(float(v)) for v in [*q, *t]) + f" 1 {n}")
            lines.append("10.0 12.0 1 3.0 4.0 -1" if i else "")
        (sparse / "images.txt").write_text("\n".join(lines) + "\n")
        (sparse / "points3D.txt").write_text("# 3D point list\n" + "".join(
            f"{i + 1} {float(p[0])!r} {float(p[1])!r} {float(p[2])!r} {c[0]} {c[1]} {c[2]} 0.5 1 0 2 0\n"
            for i, (p, c) in enumerate(zip(POINTS, COLORS))))
    return names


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
