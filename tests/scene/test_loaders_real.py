"""`load_scene` on the real scenes in ../shared/data (skipped when absent)."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
import torch

from _support import shared_data
from lego.errors import ImageError
from lego.scene.loaders import detect_format, load_scene
from lego.scene.undistort import UndistortedSceneRecord

pytestmark = pytest.mark.data


def test_blender_lego_scene():
    root = shared_data("lego")
    rec = load_scene(root)
    assert rec.format == "blender" == detect_format(root)
    assert len(rec) == 100 and rec.cameras.size(0) == (800, 800)
    f = 0.5 * 800 / math.tan(0.5 * 0.6911112070083618)
    assert np.allclose(rec.cameras.Ks[0].numpy(), [[f, 0, 400], [0, f, 400], [0, 0, 1]], rtol=1e-5)
    assert rec.cameras.names[0] == "r_0" and rec.image_paths[0].name == "r_0.png"
    # Camera centres are the translations of the Blender camera-to-world matrices; cameras look at the origin.
    assert torch.allclose(rec.cameras.centers[0], torch.tensor([-0.0538, 3.8455, 1.2081]), atol=1e-3)
    z_axis = rec.cameras.viewmats[0, 2, :3]  # camera forward in world coordinates
    to_origin = -rec.cameras.centers[0] / rec.cameras.centers[0].norm()
    assert torch.dot(z_axis, to_origin) > 0.95
    white = rec.image(0)
    assert white.shape == (800, 800, 3) and np.allclose(white[0, 0], 1.0)  # transparent corner over white
    black = load_scene(root, background=(0.0, 0.0, 0.0), downscale=4)
    img = black.image(0)
    assert img.shape == (200, 200, 3) and np.allclose(img[0, 0], 0.0)
    assert black.cameras.Ks[0, 0, 0].item() == pytest.approx(f / 4, rel=1e-5)
    assert rec.gaussians is None and rec.masks_dir is None and rec.missing_images == []


def test_instant_ngp_fox_missing_images_and_distortion():
    root = shared_data("fox")
    with pytest.warns(UserWarning, match=r"17 of 67 images .* missing .*images/0005.jpg"):
        rec = load_scene(root, downscale=8)
    assert rec.format == "instant-ngp" and len(rec) == 50
    assert len(rec.missing_images) == 17 and "images/0005.jpg" in rec.missing_images
    assert rec.cameras.size(0) == (135, 240)
    assert rec.cameras.Ks[0, 0, 0].item() == pytest.approx(1375.52 / 8, rel=1e-5)
    assert rec.cameras.Ks[0, 1, 2].item() == pytest.approx(965.268 / 8, rel=1e-5)
    assert rec.extra["aabb_scale"] == 4
    assert isinstance(rec, UndistortedSceneRecord)
    assert rec.distortion[0].tolist() == pytest.approx([0.0578421, -0.0805099, -0.000980296, 0.00015575, 0.0])
    img = rec.image(0)
    assert img.shape == (240, 135, 3) and 0.1 < img.mean() < 0.9
    with pytest.raises(ImageError, match=r"17 of 67 images .*images/0005.jpg.*strict=False"):
        load_scene(root, strict=True)


def test_fox_undistortion_moves_pixels_the_way_the_model_says():
    root = shared_data("fox")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        rec = load_scene(root, downscale=4)
    from lego.scene.record import read_image

    raw = read_image(rec.image_paths[0], size=rec.cameras.size(0), background=rec.background)  # the distorted source, resized only
    und = rec.image(0)
    assert raw.shape == und.shape
    H, W = raw.shape[:2]
    cy, cx = int(rec.cameras.Ks[0, 1, 2]), int(rec.cameras.Ks[0, 0, 2])
    # Near the principal point the distortion is negligible, near the corners it is not.
    assert np.abs(raw[cy - 5 : cy + 5, cx - 5 : cx + 5] - und[cy - 5 : cy + 5, cx - 5 : cx + 5]).mean() < 0.01
    assert np.abs(raw[:40, :40] - und[:40, :40]).mean() > np.abs(raw[cy - 20 : cy + 20, cx - 20 : cx + 20]
                                                                  - und[cy - 20 : cy + 20, cx - 20 : cx + 20]).mean()
