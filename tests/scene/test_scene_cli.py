"""`lego render` and `lego inspect` through Typer's CliRunner."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from PIL import Image
from typer.testing import CliRunner

from _support import shared_data
from lego.render.rasterize import rasterize
from lego.scene.cameras import look_at
from lego.scene.gaussians import Gaussians, rgb_to_sh_dc
from lego.scene.ply import write_ply
from lego_cli.lego import app

GL = np.diag([1.0, -1.0, -1.0, 1.0])
runner = CliRunner()


def _field() -> Gaussians:
    """A red ball left of a blue ball, both at z = 0."""
    means = torch.tensor([[-0.4, 0.0, 0.0], [0.4, 0.0, 0.0]])
    rgb = torch.tensor([[[0.9, 0.1, 0.1]], [[0.1, 0.1, 0.9]]])
    return Gaussians(means, torch.tensor([[1.0, 0, 0, 0]] * 2), torch.full((2, 3), 0.2), torch.tensor([0.95, 0.95]),
                     rgb_to_sh_dc(rgb))


def _scene(root, with_gaussians=True):
    (root / "images").mkdir(parents=True)
    g = _field()
    K = torch.tensor([[40.0, 0, 24], [0, 40.0, 16], [0, 0, 1]])
    frames = []
    for i, eye in enumerate([(0.0, -3.0, 0.0), (0.0, 3.0, 0.0)]):
        vm = look_at(torch.tensor(eye), torch.zeros(3))
        img = rasterize(g, vm, K, 48, 32, background=torch.ones(3)).image.numpy()
        Image.fromarray(np.round(img * 255).astype(np.uint8)).save(root / "images" / f"v{i}.png")
        frames.append({"file_path": f"images/v{i}.png", "transform_matrix": (np.linalg.inv(vm.double().numpy()) @ GL).tolist()})
    (root / "transforms.json").write_text(json.dumps({"fl_x": 40.0, "fl_y": 40.0, "cx": 24, "cy": 16, "w": 48, "h": 32,
                                                      "frames": frames}))
    if with_gaussians:
        write_ply(root / "gaussians.ply", g)


def test_render_a_scene_view_rgb_depth_and_compare(tmp_path):
    _scene(tmp_path / "s")
    out = tmp_path / "v0.png"
    r = runner.invoke(app, ["render", str(tmp_path / "s"), "--view", "0", "--out", str(out), "--background", "white"])
    assert r.exit_code == 0, r.output
    img = np.asarray(Image.open(out)).astype(float)
    assert img.shape == (32, 48, 3)
    photo = np.asarray(Image.open(tmp_path / "s" / "images" / "v0.png")).astype(float)
    assert np.abs(img - photo).max() <= 1.0  # the render reproduces the view it was made from
    assert img[16, 19, 0] > 150 > img[16, 19, 2]  # from the -y side the red ball is on the left
    r = runner.invoke(app, ["render", str(tmp_path / "s"), "--view", "1", "--out", str(out), "--json"])
    assert r.exit_code == 0, r.output
    info = json.loads(r.stdout)
    assert info["view"] == 1 and info["name"] == "v1" and info["gaussians"] == 2 and info["mode"] == "rgb"
    assert np.asarray(Image.open(out))[16, 19, 2] > 150  # from the +y side the blue ball is on the left
    r = runner.invoke(app, ["render", str(tmp_path / "s"), "--depth", "--compare", "--out", str(out), "--json"])
    assert r.exit_code == 0, r.output
    assert np.asarray(Image.open(out)).shape == (32, 96, 3)
    assert (json.loads(r.stdout)["width"], json.loads(r.stdout)["height"]) == (96, 32)  # the PNG's size


def test_render_refuses_scene_without_gaussians_and_bad_input(tmp_path):
    _scene(tmp_path / "s", with_gaussians=False)
    out = tmp_path / "x.png"
    r = runner.invoke(app, ["render", str(tmp_path / "s"), "--out", str(out)])
    assert r.exit_code == 2 and "has no Gaussians" in r.output and "--gaussians" in r.output
    assert not out.exists()
    write_ply(tmp_path / "g.ply", _field())
    r = runner.invoke(app, ["render", str(tmp_path / "s"), "--gaussians", str(tmp_path / "g.ply"), "--out", str(out)])
    assert r.exit_code == 0 and out.exists()
    (tmp_path / "dir.png").mkdir()
    for args, message in [(["--view", "5"], "out of range"), (["--out", str(tmp_path / "x.jpg")], "PNG"),
                          (["--background", "purple"], "--background"), (["--downscale", "0"], "--downscale"),
                          (["--out", str(tmp_path / "dir.png")], "is a folder")]:
        r = runner.invoke(app, ["render", str(tmp_path / "s"), "--gaussians", str(tmp_path / "g.ply"),
                                "--out", str(tmp_path / "y.png"), *args])
        assert r.exit_code == 2 and message in r.output, r.output


def test_render_a_bare_ply_from_its_camera_rig(tmp_path):
    write_ply(tmp_path / "g.ply", _field())
    out = tmp_path / "ply.png"
    r = runner.invoke(app, ["render", str(tmp_path / "g.ply"), "--out", str(out), "--size", "80x60"])
    assert r.exit_code == 0, r.output
    img = np.asarray(Image.open(out))
    assert img.shape == (60, 80, 3)
    red = (img[..., 0] > 100) & (img[..., 2] < 60)
    blue = (img[..., 2] > 100) & (img[..., 0] < 60)
    assert red.sum() > 20 and blue.sum() > 20  # both balls are in the picture
    r = runner.invoke(app, ["render", str(tmp_path / "g.ply"), "--view", "24", "--out", str(out)])
    assert r.exit_code == 2 and "the camera rig has 24 views" in r.output
    r = runner.invoke(app, ["render", str(tmp_path / "g.ply"), "--compare", "--out", str(out)])
    assert r.exit_code == 2 and "without photos" in r.output
    r = runner.invoke(app, ["render", str(tmp_path / "g.ply"), "--out", str(tmp_path / "big.png"), "--size", "9000x10"])
    assert r.exit_code == 2 and "at most 8192 pixels a side" in r.output and not (tmp_path / "big.png").exists()


def test_render_train_1000(tmp_path):
    ply = shared_data("gaussians", "train-1000.ply")
    out = tmp_path / "train.png"
    r = runner.invoke(app, ["render", str(ply), "--out", str(out), "--json"])
    assert r.exit_code == 0, r.output
    assert json.loads(r.stdout)["gaussians"] == 1000
    img = np.asarray(Image.open(out)).astype(float)
    assert img.shape == (480, 640, 3) and img.max() > 100 and (img.sum(-1) > 30).mean() > 0.02


def test_inspect_scene_and_ply(tmp_path):
    _scene(tmp_path / "s")
    (tmp_path / "s" / "images" / "v1.png").unlink()
    r = runner.invoke(app, ["inspect", str(tmp_path / "s"), "--json"])
    assert r.exit_code == 0, r.output
    s = json.loads(r.stdout)
    assert s["format"] == "instant-ngp" and s["cameras"] == 1 and s["image_sizes"] == {"48x32": 1}
    assert s["missing_images"] == ["images/v1.png"] and s["masks"] is None and s["distortion"] is None
    assert s["gaussians"]["count"] == 2 and s["gaussians"]["sh_degree"] == 0
    assert s["gaussians"]["bbox_min"] == pytest.approx([-0.4, 0, 0]) and s["intrinsics"]["fx"] == [40.0, 40.0]
    r = runner.invoke(app, ["inspect", str(tmp_path / "s")])
    assert r.exit_code == 0 and "missing images" in r.output and "images/v1.png" in r.output
    r = runner.invoke(app, ["inspect", str(tmp_path / "s" / "gaussians.ply"), "--json"])
    assert r.exit_code == 0 and json.loads(r.stdout)["gaussians"]["count"] == 2
    r = runner.invoke(app, ["inspect", str(tmp_path / "nowhere")])
    assert r.exit_code == 2 and "scene not found" in r.output


@pytest.mark.parametrize("key, value, message", [
    ("transform_matrix", np.zeros((4, 4)).tolist(), "is not a rotation"),
    ("camera_angle_x", 0, "camera_angle_x must be"),
])
def test_inspect_refuses_a_broken_camera_with_one_error_line(tmp_path, key, value, message):
    _scene(tmp_path / "s")
    path = tmp_path / "s" / "transforms.json"
    data = json.loads(path.read_text())
    data["frames"][1][key] = value
    path.write_text(json.dumps(data))
    r = runner.invoke(app, ["inspect", str(tmp_path / "s")])
    assert r.exit_code == 2, r.output
    lines = r.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("Error: ") and "frame 1" in lines[0] and message in lines[0], r.output
