"""Fixtures of the mask tests: tiny SAM ONNX directories and hand-made scene records."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from fixtures.tiny_sam import make_model_dir
from lego.scene.cameras import Cameras
from lego.scene.record import SceneRecord


@pytest.fixture(scope="session")
def sam_dir(tmp_path_factory) -> Path:
    """The default tiny SAM: discs of radius 3 / 5 / 8 (subpart / part / whole), IoU 0.90 / 0.93 / 0.96."""
    return make_model_dir(tmp_path_factory.mktemp("models") / "tiny-sam")


@pytest.fixture(scope="session")
def make_sam_dir(tmp_path_factory):
    """Build a tiny SAM directory with other decoder settings (see fixtures.tiny_sam.build_decoder)."""

    def make(**decoder_kwargs) -> Path:
        return make_model_dir(tmp_path_factory.mktemp("models") / "tiny-sam-variant", **decoder_kwargs)

    return make


def make_record(root: Path, images: dict[str, np.ndarray], downscale: int = 1) -> SceneRecord:
    """A SceneRecord over PNG images written to ``root/images/<stem>.png`` (uint8 [H, W, 3] each).

    With `downscale`, the cameras (and so the view sizes) are the images' size floor-divided by it.
    """
    (root / "images").mkdir(parents=True, exist_ok=True)
    paths, widths, heights = [], [], []
    for stem, img in images.items():
        path = root / "images" / f"{stem}.png"
        Image.fromarray(img).save(path)
        paths.append(path)
        heights.append(img.shape[0] // downscale)
        widths.append(img.shape[1] // downscale)
    V = len(paths)
    Ks = torch.eye(3).repeat(V, 1, 1)
    cams = Cameras(torch.eye(4).repeat(V, 1, 1), Ks, torch.tensor(widths), torch.tensor(heights), list(images))
    return SceneRecord(root=root, format="test", cameras=cams, image_paths=paths, downscale=downscale)
