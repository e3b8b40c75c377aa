"""The granularity overlay picture (lego.masks.overlay)."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from lego.errors import ImageError
from lego.masks.maskset import MaskSet
from lego.masks.overlay import GRANULARITY_COLORS, draw_overlay, save_overlay


def sample() -> tuple[np.ndarray, MaskSet]:
    H, W = 50, 60
    masks = np.zeros((3, H, W), bool)
    masks[0, 5:45, 5:55] = True  # whole
    masks[1, 10:30, 10:30] = True  # part
    masks[2, 12:16, 12:16] = True  # subpart
    return np.full((H, W, 3), 0.5, np.float32), MaskSet(masks, [0, 1, 2], [1, 1, 1])


def test_panels_are_coloured_by_granularity(tmp_path):
    image, ms = sample()
    pic = draw_overlay(image, ms)
    scale = 4  # 50 px high -> enlarged to >= 200
    assert pic.dtype == np.uint8 and pic.shape == (50 * scale, 4 * 62 * scale, 3)
    for panel, tag, (y, x) in ((1, 0, (40, 50)), (2, 1, (20, 20)), (3, 2, (14, 14))):
        pixel = pic[y * scale + 1, (panel * 62 + x) * scale + 1].astype(int)
        channel = int(np.argmax(GRANULARITY_COLORS[tag]))
        others = np.delete(pixel, channel)
        assert pixel[channel] > others.max() + 20, (tag, pixel)
    outside = pic[48 * scale, (1 * 62 + 2) * scale].astype(int)
    assert outside.max() - outside.min() < 5  # grey: no mask there
    path = save_overlay(tmp_path / "o.png", image, ms)
    assert Image.open(path).size == (pic.shape[1], pic.shape[0])


def test_unknown_panel_only_when_untagged_masks_exist():
    image, ms = sample()
    assert draw_overlay(image, ms).shape[1] == 4 * 62 * 4
    untagged = MaskSet(ms.masks, [-1, -1, 0], ms.scores)
    assert draw_overlay(image, untagged).shape[1] == 5 * 62 * 4


def test_size_mismatch_is_refused():
    image, ms = sample()
    with pytest.raises(ImageError, match="masks are 60x50"):
        draw_overlay(image[:10], ms)
