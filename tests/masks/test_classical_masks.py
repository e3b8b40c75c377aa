"""The Felzenszwalb fallback generator (lego.masks.classical)."""

from __future__ import annotations

import numpy as np
import pytest

from lego.errors import ConfigError, ImageError
from lego.masks.classical import ClassicalSettings, classical_masks

EXACT = ClassicalSettings(sigma=0.0)  # no smoothing: regions follow colour edges exactly


def test_two_colour_image_gives_its_two_halves_at_every_scale():
    img = np.zeros((20, 30, 3), np.float32)
    img[:, :15] = (1.0, 0.1, 0.1)
    img[:, 15:] = (0.1, 0.1, 1.0)
    ms = classical_masks(img, EXACT)
    left = np.zeros((20, 30), bool)
    left[:, :15] = True
    assert ms.granularity.tolist() == [0, 0, 1, 1, 2, 2]
    for tag in (0, 1, 2):
        got = {m.tobytes() for m in ms.masks[ms.granularity == tag]}
        assert got == {left.tobytes(), (~left).tobytes()}
    assert (ms.scores == 1).all()


def test_masks_of_one_scale_are_disjoint_and_large_enough():
    rng = np.random.default_rng(0)
    img = (rng.random((40, 40, 3)) * 0.2).astype(np.float32)
    img[5:25, 5:25] += 0.7
    img[28:36, 10:30, 1] += 0.7
    ms = classical_masks(img)
    s = ClassicalSettings()
    for tag in (0, 1, 2):
        sub = ms.masks[ms.granularity == tag]
        assert (sub.sum(axis=0) <= 1).all()
        assert (sub.reshape(len(sub), -1).sum(1) >= s.min_area_fractions[tag] * 1600).all()
    assert (ms.granularity == 2).sum() >= (ms.granularity == 0).sum()  # finer scale, more regions


def test_uniform_image_is_all_background():
    ms = classical_masks(np.full((16, 16, 3), 128, np.uint8))
    assert len(ms) == 0 and ms.shape == (16, 16)


def test_settings_and_input_are_validated():
    with pytest.raises(ConfigError, match="scales"):
        ClassicalSettings(scales=(1.0, 2.0))
    with pytest.raises(ConfigError, match="max_area_fraction"):
        ClassicalSettings(max_area_fraction=0.0)
    with pytest.raises(ImageError, match=r"\[H, W, 3\]"):
        classical_masks(np.zeros((4, 4)))
