"""Camera rigs made from a bare Gaussian field (`lego.scene.rig`) and the scene folder rendered from
them (`lego.render.field_scene`), on a room and a tabletop made here and on the shared train PLY."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from _support import shared_data
from field_shapes import room, tabletop
from lego.errors import ConfigError
from lego.render.field_scene import write_field_scene
from lego.render.rasterize import rasterize
from lego.scene.cameras import viewmat_to_opengl_c2w
from lego.scene.loaders import load_scene
from lego.scene.ply import read_ply, write_ply
from lego.scene.rig import aim, detect_capture, field_frame, file_cameras, inside_rig, orbit_rig, rig_cameras


def _project(cams, v: int, point: torch.Tensor) -> np.ndarray:
    cam = cams.viewmats[v].double() @ torch.cat([point.double(), torch.ones(1, dtype=torch.float64)])
    uv = cams.Ks[v].double() @ cam[:3]
    return np.array([float(uv[0] / uv[2]), float(uv[1] / uv[2]), float(cam[2])])


def _coverage(g, cams, v: int) -> float:
    w, h = cams.size(v)
    with torch.no_grad():
        return float((rasterize(g, cams.viewmats[v], cams.Ks[v], w, h).alpha > 0.5).float().mean())


def test_a_room_is_seen_from_inside_and_a_tabletop_from_around():
    assert detect_capture(room()).kind == "inside"
    guess = detect_capture(tabletop())
    assert guess.kind == "orbit" and guess.side_shares[5] < 0.02  # nothing below the ground plane
    assert "6 sides" in rig_cameras(tabletop(), "auto", n_views=2, size=(32, 24))[1]
    cams, how = rig_cameras(room(), "auto", n_views=2, size=(32, 24))
    assert how.startswith("inside (inside-out") and "detected" in how and len(cams) == 2
    assert rig_cameras(room(), "orbit", n_views=3, size=(32, 24))[1].startswith("orbit (an orbit")


def test_the_orbit_rig_looks_at_the_field_from_outside():
    g = tabletop()
    frame = field_frame(g)
    cams = orbit_rig(g, 8, 64, 48)
    centres = cams.centers.double()
    assert ((centres - frame.center).norm(dim=1) > 2 * frame.radius).all()
    assert len({tuple(np.round(c.numpy(), 3)) for c in centres}) == 8
    heights = (centres - frame.center) @ frame.up
    assert (heights > 0).all()  # above the ground plane
    for v in range(8):
        u, w, z = _project(cams, v, frame.center)
        assert z > 0 and u == pytest.approx(32, abs=1e-3) and w == pytest.approx(24, abs=1e-3)
        assert _coverage(g, cams, v) > 0.05


def test_the_inside_rig_stands_in_the_middle_and_is_surrounded():
    g = room()
    frame = field_frame(g)
    cams = inside_rig(g, 6, 48, 36)
    assert torch.allclose(cams.centers.double(), frame.center.expand(6, 3), atol=1e-5)
    assert all(_coverage(g, cams, v) > 0.95 for v in range(6))
    outside = orbit_rig(g, 1, 48, 36)
    assert _coverage(g, outside, 0) < 1.0  # from outside the room is a box in the picture


def test_cameras_from_a_transforms_file_need_no_images(tmp_path):
    cams = orbit_rig(tabletop(), 3, 40, 30)
    frames = [{"file_path": f"images/cam{v}", "transform_matrix": viewmat_to_opengl_c2w(cams.viewmats[v]).tolist()}
              for v in range(3)]
    path = tmp_path / "transforms.json"
    path.write_text(json.dumps({"fl_x": float(cams.Ks[0, 0, 0]), "fl_y": float(cams.Ks[0, 1, 1]), "cx": 20.0,
                                "cy": 15.0, "w": 40, "h": 30, "frames": frames}))
    read = file_cameras(path)
    assert read.names == ["cam0", "cam1", "cam2"] and read.size(2) == (40, 30)
    assert torch.allclose(read.viewmats, cams.viewmats, atol=1e-5) and torch.allclose(read.Ks, cams.Ks, atol=1e-4)
    assert rig_cameras(tabletop(), str(path))[1] == f"file (3 views from {path})"
    bare = json.loads(path.read_text())
    del bare["w"], bare["h"]
    path.write_text(json.dumps(bare))
    with pytest.raises(ConfigError, match="--size"):
        file_cameras(path)
    assert file_cameras(path, (80, 60)).size(0) == (80, 60)
    with pytest.raises(ConfigError, match="orbit, inside or an existing transforms.json"):
        file_cameras(tmp_path / "nowhere.json")


def test_aim_moves_and_turns_a_camera():
    g = tabletop()
    frame = field_frame(g)
    cams = orbit_rig(g, 1, 64, 48)
    eye = frame.center + torch.tensor([0.0, -5.0, 1.0], dtype=torch.float64)
    moved = aim(cams.viewmats[0], frame.up, eye=eye, center=frame.center)
    moved_cams = type(cams)(moved[None], cams.Ks, cams.widths, cams.heights)
    assert torch.allclose(moved_cams.centers[0].double(), eye, atol=1e-4)
    assert _project(moved_cams, 0, frame.center)[:2] == pytest.approx([32, 24], abs=1e-3)
    target = torch.tensor([0.8, -0.2, 0.5], dtype=torch.float64)
    turned = aim(cams.viewmats[0], frame.up, target=target)
    turned_cams = type(cams)(turned[None], cams.Ks, cams.widths, cams.heights)
    assert torch.allclose(turned_cams.centers, cams.centers, atol=1e-4)
    assert _project(turned_cams, 0, target)[:2] == pytest.approx([32, 24], abs=1e-3)
    with pytest.raises(ConfigError, match="same point"):
        aim(cams.viewmats[0], frame.up, eye=target, target=target)


def test_the_field_scene_is_an_ordinary_scene_and_is_reused(tmp_path):
    write_ply(tmp_path / "room.ply", room(1500))
    made = write_field_scene(tmp_path / "room.ply", tmp_path / "scene", n_views=4, size=(48, 36), quiet=True)
    assert made.cameras.startswith("inside") and made.n_views == 4 and not made.reused
    record = load_scene(tmp_path / "scene")
    assert len(record) == 4 and record.gaussians is not None and len(record.gaussians) == 1500
    assert record.image(0).shape == (36, 48, 3) and record.image(0).max() > 0.5
    again = write_field_scene(tmp_path / "room.ply", tmp_path / "scene", n_views=4, size=(48, 36), quiet=True)
    assert again.reused and again.cameras == made.cameras
    other = write_field_scene(tmp_path / "room.ply", tmp_path / "scene", cameras="orbit", n_views=3, size=(48, 36),
                              quiet=True)
    assert not other.reused and len(load_scene(tmp_path / "scene")) == 3
    assert sorted(p.name for p in (tmp_path / "scene" / "images").iterdir()) == [
        "view_0000.png", "view_0001.png", "view_0002.png"]
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("keep")
    with pytest.raises(ConfigError, match="did not write"):
        write_field_scene(tmp_path / "room.ply", tmp_path / "mine", quiet=True)
    assert [p.name for p in (tmp_path / "mine").iterdir()] == ["notes.txt"]


@pytest.mark.data
def test_the_train_ply_gets_an_orbit_and_a_scene_folder(tmp_path):
    ply = shared_data("gaussians", "train-1000.ply")
    guess = detect_capture(read_ply(ply))
    assert guess.kind == "orbit" and guess.hollow < 0.5
    made = write_field_scene(ply, tmp_path / "train", n_views=3, size=(64, 48), quiet=True)
    assert made.cameras.startswith("orbit")
    record = load_scene(tmp_path / "train")
    assert len(record) == 3 and len(record.gaussians) == 1000
    assert all((record.image(v).sum(-1) > 0.1).mean() > 0.01 for v in range(3))
