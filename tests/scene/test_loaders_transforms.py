"""transforms.json scenes made by the tests: conventions, per-frame overrides, pick-ups, errors."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from PIL import Image

from lego.errors import ConfigError, ImageError, SceneError
from lego.scene.cameras import look_at
from lego.scene.gaussians import Gaussians
from lego.scene.loaders import detect_format, find_gaussians, load_scene
from lego.scene.ply import write_ply

GL = np.diag([1.0, -1.0, -1.0, 1.0])
EYES = [(0.0, -3.0, 1.0), (3.0, 0.5, 1.2), (-2.0, 2.0, 2.0)]


def _c2w_gl(eye) -> list:
    vm = look_at(torch.tensor(eye), torch.zeros(3)).double().numpy()
    return (np.linalg.inv(vm) @ GL).tolist()


def _gaussians(n=5) -> Gaussians:
    return Gaussians(torch.rand(n, 3) - 0.5, torch.tensor([[1.0, 0, 0, 0]] * n), torch.full((n, 3), 0.1),
                     torch.full((n,), 0.5), torch.zeros(n, 1, 3))


def _ngp_scene(root, *, ext_in_path=True, size=(40, 30), **top):
    (root / "images").mkdir(parents=True)
    frames = []
    for i, eye in enumerate(EYES):
        Image.fromarray(np.full((size[1], size[0], 3), 40 * i, np.uint8)).save(root / "images" / f"view_{i:04d}.png")
        frames.append({"file_path": f"images/view_{i:04d}" + (".png" if ext_in_path else ""),
                       "transform_matrix": _c2w_gl(eye)})
    data = {"fl_x": 30.0, "fl_y": 31.0, "cx": 20.0, "cy": 15.0, "w": 40, "h": 30, "frames": frames, **top}
    (root / "transforms.json").write_text(json.dumps(data))
    return data


@pytest.mark.parametrize("ext_in_path", [True, False])
def test_instant_ngp_poses_intrinsics_and_names(tmp_path, ext_in_path):
    _ngp_scene(tmp_path, ext_in_path=ext_in_path)
    rec = load_scene(tmp_path)
    assert rec.format == "instant-ngp" and len(rec) == 3
    assert rec.cameras.names == ["view_0000", "view_0001", "view_0002"]
    for v, eye in enumerate(EYES):  # the OpenGL camera-to-world poses come back as the OpenCV look-at matrices
        assert torch.allclose(rec.cameras.viewmats[v], look_at(torch.tensor(eye), torch.zeros(3)), atol=1e-5)
    assert np.allclose(rec.cameras.Ks[0].numpy(), [[30, 0, 20], [0, 31, 15], [0, 0, 1]])
    assert rec.image(1).shape == (30, 40, 3) and np.allclose(rec.image(1), 40 / 255, atol=1e-6)
    assert rec.gaussians is None and rec.masks_dir is None and rec.depth_paths is None and rec.points is None
    half = load_scene(tmp_path, downscale=2)
    assert half.cameras.size(0) == (20, 15) and half.image(0).shape == (15, 20, 3)
    assert np.allclose(half.cameras.Ks[0].numpy(), [[15, 0, 10], [0, 15.5, 7.5], [0, 0, 1]])


def test_per_frame_overrides_camera_angle_and_rescaled_images(tmp_path):
    data = _ngp_scene(tmp_path)
    data["frames"][1].update({"fl_x": 60.0, "fl_y": 62.0, "cx": 21.0})
    del data["fl_x"], data["fl_y"]
    data["camera_angle_x"] = 2 * math.atan(20 / 25.0)  # fx = 25 from the angle
    data["frames"][2].update({"w": 80, "h": 60, "cx": 40.0, "cy": 30.0})  # intrinsics for 2x the real image
    (tmp_path / "transforms.json").write_text(json.dumps(data))
    with pytest.warns(UserWarning, match="K rescaled"):
        rec = load_scene(tmp_path)
    assert rec.cameras.Ks[0, 0, 0].item() == pytest.approx(25.0) and rec.cameras.Ks[0, 1, 1].item() == pytest.approx(25.0)
    assert rec.cameras.Ks[1].tolist()[0] == pytest.approx([60.0, 0, 21.0])
    assert rec.cameras.Ks[2].tolist()[0] == pytest.approx([25.0, 0, 20.0])  # the angle holds for any width
    assert rec.cameras.size(2) == (40, 30)


def test_blender_style_rgba_over_the_chosen_background(tmp_path):
    (tmp_path / "train").mkdir()
    rgba = np.zeros((8, 8, 4), np.uint8)
    rgba[2:6, 2:6] = (255, 0, 0, 255)
    Image.fromarray(rgba, "RGBA").save(tmp_path / "train" / "r_0.png")
    data = {"camera_angle_x": 0.69, "frames": [{"file_path": "./train/r_0", "transform_matrix": _c2w_gl(EYES[0])}]}
    (tmp_path / "transforms_train.json").write_text(json.dumps(data))
    white = load_scene(tmp_path)
    assert white.format == "blender" and white.background == (1.0, 1.0, 1.0)
    assert white.image(0)[0, 0].tolist() == [1.0, 1.0, 1.0] and white.image(0)[3, 3].tolist() == [1.0, 0.0, 0.0]
    grey = load_scene(tmp_path / "transforms_train.json", background=(0.5, 0.5, 0.5))
    assert np.allclose(grey.image(0)[0, 0], 0.5)
    assert grey.cameras.Ks[0, 0, 0].item() == pytest.approx(4 / math.tan(0.345), rel=1e-5)
    with pytest.raises(ConfigError, match="background"):
        load_scene(tmp_path, background=(2.0, 0, 0))


def test_scene_pick_ups_gaussians_masks_depth(tmp_path):
    _ngp_scene(tmp_path)
    (tmp_path / "masks").mkdir()
    (tmp_path / "depth").mkdir()
    for i in range(3):
        np.save(tmp_path / "depth" / f"view_{i:04d}.npy", np.ones((30, 40), np.float32))
    for it in (7000, 30000, 500):
        (tmp_path / "point_cloud" / f"iteration_{it}").mkdir(parents=True)
        write_ply(tmp_path / "point_cloud" / f"iteration_{it}" / "point_cloud.ply", _gaussians(it // 100))
    rec = load_scene(tmp_path)
    assert rec.gaussians_path == tmp_path / "point_cloud" / "iteration_30000" / "point_cloud.ply"
    assert len(rec.gaussians) == 300  # numerically largest iteration, not lexicographic
    assert rec.masks_dir == tmp_path / "masks"
    assert rec.depth_paths == [tmp_path / "depth" / f"view_{i:04d}.npy" for i in range(3)]
    write_ply(tmp_path / "gaussians.ply", _gaussians(7))
    assert len(load_scene(tmp_path).gaussians) == 7  # gaussians.ply wins over the INRIA layout
    (tmp_path / "depth" / "view_0001.npy").unlink()
    with pytest.warns(UserWarning, match="depth maps are missing for 1 of 3"):
        assert load_scene(tmp_path).depth_paths is None


def test_lego_synth_and_nerfstudio_keys(tmp_path):
    data = _ngp_scene(tmp_path, lego_synth={"preset": "tiny", "background": [0.8, 0.82, 0.85]},
                      ply_file_path="field.ply", camera_model="PINHOLE")
    (tmp_path / "d").mkdir()
    for i, f in enumerate(data["frames"]):
        f["depth_file_path"] = f"d/{i}.npy"
        np.save(tmp_path / "d" / f"{i}.npy", np.zeros((30, 40), np.float32))
    (tmp_path / "transforms.json").write_text(json.dumps(data))
    write_ply(tmp_path / "field.ply", _gaussians(4))
    rec = load_scene(tmp_path)
    assert rec.format == "lego-synth" == detect_format(tmp_path)
    assert rec.background == (0.8, 0.82, 0.85)
    assert rec.gaussians_path == tmp_path / "field.ply" and len(rec.gaussians) == 4
    assert rec.depth_paths[2] == tmp_path / "d" / "2.npy"
    # A ply_file_path that is a plain point cloud (nerfstudio) becomes the initial points.
    pts = np.zeros(3, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1")])
    pts["x"], pts["red"] = [1, 2, 3], [255, 0, 51]
    head = "ply\nformat binary_little_endian 1.0\nelement vertex 3\n" + "".join(
        f"property {t} {n}\n" for t, n in [("float", "x"), ("float", "y"), ("float", "z"),
                                          ("uchar", "red"), ("uchar", "green"), ("uchar", "blue")]) + "end_header\n"
    (tmp_path / "field.ply").write_bytes(head.encode() + pts.tobytes())
    rec = load_scene(tmp_path)
    assert rec.gaussians is None and rec.points.xyz[:, 0].tolist() == [1, 2, 3]
    assert rec.points.rgb[:, 0].tolist() == pytest.approx([1.0, 0.0, 0.2])
    assert find_gaussians(tmp_path, tmp_path / "field.ply") is None


def test_missing_images_strict_and_all_missing(tmp_path):
    _ngp_scene(tmp_path)
    (tmp_path / "images" / "view_0001.png").unlink()
    (tmp_path / "images" / "view_0002.png").write_bytes(b"not an image")
    with pytest.warns(UserWarning, match=r"2 of 3 images .*view_0001.png, images/view_0002.png"):
        rec = load_scene(tmp_path)
    assert len(rec) == 1 and rec.missing_images == ["images/view_0001.png", "images/view_0002.png"]
    with pytest.raises(ImageError, match="2 of 3 images"):
        load_scene(tmp_path, strict=True)
    (tmp_path / "images" / "view_0000.png").unlink()
    with pytest.raises(ImageError, match="no image left"):
        load_scene(tmp_path)


def test_malformed_scenes(tmp_path):
    with pytest.raises(SceneError, match="scene not found"):
        load_scene(tmp_path / "nothing")
    with pytest.raises(SceneError, match="not a recognised scene"):
        load_scene(tmp_path)
    with pytest.raises(ConfigError, match="downscale"):
        load_scene(tmp_path, downscale=0)
    cases = [
        ("{", "cannot read"),
        (json.dumps({"frames": []}), "no 'frames'"),
        (json.dumps({"fl_x": 1.0, "frames": [{"transform_matrix": np.eye(4).tolist()}]}), "file_path"),
        (json.dumps({"fl_x": 1.0, "frames": [{"file_path": "a.png", "transform_matrix": [[1, 2]]}]}), "4x4"),
        (json.dumps({"frames": [{"file_path": "a.png", "transform_matrix": np.eye(4).tolist()}]}), "no focal"),
        (json.dumps({"fl_x": "big", "frames": [{"file_path": "a.png", "transform_matrix": np.eye(4).tolist()}]}),
         "fl_x must be a finite number"),
        (json.dumps({"camera_model": "OPENCV_FISHEYE", "fl_x": 1.0, "frames": [{"file_path": "a"}]}), "not supported"),
        (json.dumps({"fl_x": 1.0, "ply_file_path": 123, "frames": [{"file_path": "a.png", "transform_matrix":
                                                                   np.eye(4).tolist()}]}), "ply_file_path must be"),
    ]
    for text, message in cases:
        (tmp_path / "transforms.json").write_text(text)
        with pytest.raises(SceneError, match=message):
            load_scene(tmp_path)
    write_ply(tmp_path / "g.ply", _gaussians())
    with pytest.raises(SceneError, match="PLY file, not a scene"):
        load_scene(tmp_path / "g.ply")


def _broken(c2w: np.ndarray) -> list:
    """A look-at pose whose 3x3 rotation block is replaced (translation kept)."""
    m = np.array(_c2w_gl(EYES[1]))
    m[:3, :3] = c2w
    return m.tolist()


@pytest.mark.parametrize("matrix, message", [
    (np.zeros((4, 4)).tolist(), r"det = 0"),
    (_broken([[1.0, 0, 0], [0, 1.0, 0], [1.0, 0, 0]]), r"det = 0"),  # rank 2: z axis equals x axis
    (_broken(np.eye(3) * 2.0), r"\|R\^T R - I\| = 3"),  # scaled
    (_broken(np.diag([1.0, 1.0, -1.0])), r"det = -1"),  # mirrored
    (np.vstack([np.array(_c2w_gl(EYES[1]))[:3], np.zeros(4)]).tolist(), "last row .* must be 0 0 0 1"),
])
def test_poses_that_are_not_rigid_are_refused_naming_the_frame(tmp_path, matrix, message):
    data = _ngp_scene(tmp_path)
    data["frames"][1]["transform_matrix"] = matrix
    (tmp_path / "transforms.json").write_text(json.dumps(data))
    with pytest.raises(SceneError, match=rf"transforms.json frame 1: .*{message}") as err:
        load_scene(tmp_path)
    assert str(err.value).endswith("re-export the poses or remove this frame")
    data["frames"][1]["transform_matrix"] = (np.array(_c2w_gl(EYES[1])) + 1e-5).tolist()  # rounding is tolerated
    (tmp_path / "transforms.json").write_text(json.dumps(data))
    assert len(load_scene(tmp_path)) == 3


@pytest.mark.parametrize("key, value", [("camera_angle_x", 0), ("camera_angle_x", 10), ("camera_angle_x", -0.5),
                                        ("camera_angle_y", math.pi)])
def test_camera_angle_outside_zero_to_pi_is_refused(tmp_path, key, value):
    data = _ngp_scene(tmp_path)
    del data["fl_x"], data["fl_y"]
    data["camera_angle_x"] = 0.69
    data["frames"][2][key] = value
    (tmp_path / "transforms.json").write_text(json.dumps(data))
    with pytest.raises(SceneError, match=rf"transforms.json frame 2: {key} must be .* radians, between 0 and pi"):
        load_scene(tmp_path)
