"""Helpers of the mask tests (a uniquely named module: `conftest` is ambiguous across folders)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from PIL import Image

from lego.scene.cameras import Cameras
from lego.scene.record import SceneRecord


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
