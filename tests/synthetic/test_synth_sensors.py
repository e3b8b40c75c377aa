"""The simulated SAM: view-dependent granularity, clean output, noise, and the shift statistic."""

from __future__ import annotations

import numpy as np
import pytest

from synth_helpers import hand_truth, paint
from lego.errors import ConfigError
from lego.masks.maskset import MaskSet
from lego.synthetic.sensors import (
    SamModel, SamNoise, apparent_size, granularity_shift, simulate_sam, simulate_view, start_depth,
)

# a flowerpot with a 5-level tree: pot, and bouquet -> flower -> (stem, blossom -> petal, petal, center),
# and a second, bud-like flower without parts
NODES = [("scene", None), ("flowerpot", 0), ("pot", 1), ("bouquet", 1), ("flower", 3), ("blossom", 4),
         ("petal", 5), ("petal", 5), ("flower center", 5), ("stem", 4), ("flower", 3)]
LAYOUT = [  # (root-to-leaf path, (y0, y1, x0, x1)) in a 40 x 40 close-up
    ([0, 1, 2], (28, 40, 5, 35)),
    ([0, 1, 3, 4, 9], (14, 28, 18, 22)),
    ([0, 1, 3, 4, 5, 6], (0, 14, 0, 18)),
    ([0, 1, 3, 4, 5, 7], (0, 14, 22, 40)),
    ([0, 1, 3, 4, 5, 8], (0, 14, 18, 22)),
    ([0, 1, 3, 10], (14, 28, 28, 40)),
]


def _far(offset=100):  # the same object at half the size in a 200 x 200 view
    return [(p, (y0 // 2 + offset, y1 // 2 + offset, x0 // 2 + offset, x1 // 2 + offset)) for p, (y0, y1, x0, x1) in LAYOUT]


@pytest.fixture()
def truth():
    return hand_truth([paint((40, 40), LAYOUT), paint((200, 200), _far())], NODES)


def _tags(truth, v, ms: MaskSet) -> set[tuple[int, int]]:
    out = set()
    for mask, g in zip(ms.masks, ms.granularity):
        m = truth.match_mask(v, mask)
        assert m.iou == 1.0
        out.add((m.node, int(g)))
    return out


def test_start_depth_follows_apparent_size():
    model = SamModel()
    assert start_depth(0.1, 5, model) == 1 and start_depth(0.3, 5, model) == 1
    assert start_depth(0.5, 5, model) == 2 and start_depth(0.9, 5, model) == 3
    assert start_depth(0.9, 4, model) == 2  # three depths stay available
    assert start_depth(0.9, 2, model) == 1
    region = np.zeros((10, 10), bool)
    region[2:4, 3:8] = True
    region[2, 3] = False
    assert apparent_size(region) == pytest.approx(np.sqrt(10 / 100))  # the bounding box, not the pixel count
    assert apparent_size(np.zeros((4, 4), bool)) == 0.0


def test_clean_masks_are_gt_regions_tagged_by_view(truth):
    model = SamModel(noise=SamNoise.clean())
    close = simulate_view(truth, 0, model, np.random.default_rng(0))
    far = simulate_view(truth, 1, model, np.random.default_rng(0))
    # close: "whole" starts at depth 3 (flowers; the pot repeats from depth 2), then blossom/stem, petals
    assert _tags(truth, 0, close) == {(4, 0), (10, 0), (2, 0), (5, 1), (9, 1), (6, 2), (7, 2), (8, 2)}
    # far: flowerpot -> pot, bouquet -> flowers (the 14-pixel center is below the minimum area)
    assert _tags(truth, 1, far) == {(1, 0), (2, 1), (3, 1), (4, 2), (10, 2)}
    assert (close.scores == 1).all() and (far.scores == 1).all()
    assert isinstance(close, MaskSet) and close.shape == (40, 40)


def test_tiny_regions_are_not_emitted(truth):
    ms = simulate_view(truth, 0, SamModel(min_pixels=100, noise=SamNoise.clean()), np.random.default_rng(0))
    assert ms.areas.min() >= 100
    assert {n for n, _ in _tags(truth, 0, ms)} == {2, 4, 10, 5, 6, 7}  # stem and center (56 px) dropped


def test_granularity_shift_is_measured(truth):
    masks = simulate_sam(truth, 0, SamModel(noise=SamNoise.clean()))
    shift = granularity_shift(masks, truth)
    # the pot (0 close, 1 far) and both flowers (0 close, 2 far) are seen in both views, all shifted
    assert (shift.n_nodes, shift.n_shifted, shift.fraction) == (3, 3, 1.0)
    assert shift.monotonic == 1.0  # the view where a node is larger gives it the coarser tag
    assert shift.by_depth == {2: {"nodes": 1, "shifted": 1, "fraction": 1.0}, 3: {"nodes": 2, "shifted": 2, "fraction": 1.0}}
    same = granularity_shift([masks[0], masks[0]], truth, views=[0, 0])
    assert same.n_shifted == 0


def test_noise_is_deterministic_and_does_what_it_says(truth):
    noisy = SamModel()
    a, b = simulate_sam(truth, 7, noisy), simulate_sam(truth, 7, noisy)
    assert all(np.array_equal(x.masks, y.masks) and np.array_equal(x.scores, y.scores) for x, y in zip(a, b))
    merged = simulate_view(truth, 0, SamModel(noise=SamNoise(
        drop_rate=0, jitter_px=0, merge_rate=1.0, spurious_per_view=0, level_slip_rate=0, score_std=0)),
        np.random.default_rng(0))
    subparts = merged.masks[merged.granularity == 2]
    assert len(subparts) < 3 and max(m.sum() for m in subparts) > 14 * 18  # siblings merged into one mask
    assert (merged.scores < 1).any()  # a merged mask has IoU < 1 with its source region
    dropped = simulate_view(truth, 0, SamModel(noise=SamNoise(drop_rate=1.0, spurious_per_view=0)), np.random.default_rng(0))
    assert len(dropped) == 0
    jitter = SamNoise(drop_rate=0, jitter_px=1.5, merge_rate=0, spurious_per_view=0, level_slip_rate=0, score_std=0)
    jittered = simulate_view(truth, 0, SamModel(noise=jitter), np.random.default_rng(0))
    clean = simulate_view(truth, 0, SamModel(noise=SamNoise.clean()), np.random.default_rng(0))
    assert len(jittered) == len(clean)
    assert any(not np.array_equal(x, y) for x, y in zip(jittered.masks, clean.masks))
    assert np.median(jittered.scores) > 0.75 and jittered.scores.max() <= 1.0  # score = IoU with the source
    spurious = simulate_view(truth, 1, SamModel(noise=SamNoise(drop_rate=1.0, spurious_per_view=30)), np.random.default_rng(0))
    assert len(spurious) > 0 and spurious.areas.max() <= np.pi * 4.0**2 + 8
    assert set(spurious.granularity.tolist()) <= {1, 2}


def test_bad_noise_settings_are_rejected():
    with pytest.raises(ConfigError, match="drop_rate"):
        SamNoise(drop_rate=1.5)
    with pytest.raises(ConfigError, match="jitter_px"):
        SamNoise(jitter_px=-1)
    with pytest.raises(ConfigError, match="whole_size"):
        SamModel(whole_size=0)
    assert SamNoise.clean().is_clean and not SamNoise().is_clean


def test_shift_on_a_rendered_scene(tiny_scene):
    from lego.synthetic.io import load_ground_truth, load_masks

    out, summary = tiny_scene
    truth = load_ground_truth(out)
    shift = granularity_shift(load_masks(out), truth)
    assert shift.to_json() == summary["granularity_shift"]
    assert shift.n_nodes >= 5 and shift.n_shifted >= 1 and shift.monotonic > 0.5
