"""The failure modes of SAM's automatic mask generator in the simulated SAM, one test each: every
test checks the effect with the mode on and its absence with the clean profile."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from synth_helpers import hand_truth, paint
from lego.errors import ConfigError
from lego.synthetic.sensors import PROFILES, SamModel, SamNoise, mask_statistics, simulate_sam

# a 64 x 64 view: a cardboard box (side, printed label) and a mug (body, a loop handle 1 px wide) on it
NODES = [("scene", None), ("cardboard box", 0), ("wall", 1), ("label", 1), ("mug", 0), ("body", 4), ("handle", 4)]
LAYOUT = [
    ([0, 1, 2], (30, 60, 10, 50)),
    ([0, 1, 3], (40, 50, 20, 40)),
    ([0, 4, 5], (10, 30, 20, 36)),
    ([0, 4, 6], (14, 15, 36, 39)),
    ([0, 4, 6], (25, 26, 36, 39)),
    ([0, 4, 6], (14, 26, 38, 39)),
]
BOX, SIDE, LABEL, MUG, BODY, HANDLE = 1, 2, 3, 4, 5, 6
VIEWS = 12
CLEAN = SamNoise.clean()


def _image(striped: bool) -> np.ndarray:
    img = np.full((64, 64, 3), 0.8, np.float32)
    img[30:60, 10:50] = (0.6, 0.45, 0.3)
    img[40:50, 20:40] = (0.95, 0.95, 0.9)
    img[10:30, 20:37] = (0.2, 0.35, 0.7)
    if striped:  # bands of a darker glaze across the mug's body
        for y in range(10, 30, 4):
            img[y:y + 2, 20:36] *= 0.5
    return img


@pytest.fixture(scope="module")
def truth():
    t = hand_truth([paint((64, 64), LAYOUT)] * VIEWS, NODES)
    for o in t.objects:
        o["support"] = BOX if o["id"] == MUG else None
    return t


def _run(truth, noise: SamNoise, striped: bool = False, seed: int = 0):
    return simulate_sam(truth, seed, SamModel(noise=noise), images=[_image(striped)] * VIEWS)


def _masks(masksets):
    return [m for ms in masksets for m in ms.masks]


def _with(**changes) -> SamNoise:
    return replace(CLEAN, **changes)


def test_clean_is_exact(truth):
    stats = mask_statistics(_run(truth, CLEAN), truth)
    assert stats.masks_per_view == 6 and stats.mean_iou == 1.0 and stats.non_nested == 0.0
    assert stats.duplicate_rate == 0.0 and stats.cross_object_rate == 0.0 and stats.background_rate == 0.0
    assert stats.tag_agreement == 1.0


def test_part_masks_straddle_two_parts(truth):
    def straddles(m):
        hits = [(truth.node_mask(0, n) & m).sum() for n in (SIDE, LABEL, BODY)]
        return sum(h > 0 for h in hits) >= 2 and all((truth.node_mask(0, n) & ~m).any() for n in (SIDE, LABEL, BODY))

    assert any(straddles(m) for m in _masks(_run(truth, _with(straddle_rate=1.0))))
    assert not any(straddles(m) for m in _masks(_run(truth, CLEAN)))
    assert mask_statistics(_run(truth, _with(straddle_rate=1.0)), truth).non_nested > 0.2


def test_wholes_leak_into_their_support(truth):
    mug = truth.node_mask(0, MUG)
    box = truth.node_mask(0, BOX)

    def leaky(m):
        return (m & mug).sum() == mug.sum() and 0 < (m & box).sum() < 0.2 * box.sum()

    assert any(leaky(m) for m in _masks(_run(truth, _with(leak_rate=1.0))))
    assert not any(leaky(m) for m in _masks(_run(truth, CLEAN)))


def test_near_duplicates_and_several_masks_per_node(truth):
    dup = _run(truth, _with(duplicate_rate=1.0, duplicate_shift_px=2))
    assert mask_statistics(dup, truth).duplicate_rate > 0.8
    assert len(dup[0]) > len(_run(truth, CLEAN)[0])
    body = truth.node_mask(0, BODY)
    near = [m for m in dup[0].masks if 0.5 < (m & body).sum() / (m | body).sum() < 1.0]
    assert near  # a few pixels off, not the same mask again


def test_stuff_masks_on_the_background(truth):
    stuff = _run(truth, _with(stuff_per_view=4.0))
    assert mask_statistics(stuff, truth).background_rate > 0.2
    fg = truth.view_maps(0)[0] >= 0
    assert any(not (m & fg).any() for m in _masks(stuff))


def test_shadows_below_objects_on_their_support(truth):
    mug = truth.node_mask(0, MUG)

    def shadow(m):  # beside and below the mug's lower half, on the box and the background
        ys = np.nonzero(m)[0]
        return m.any() and not (m & mug).any() and ys.min() >= 20 and ys.max() <= 40

    assert any(shadow(m) for m in _masks(_run(truth, _with(shadow_rate=1.0))))
    assert not any(shadow(m) for m in _masks(_run(truth, CLEAN)))


def test_cross_object_wholes(truth):
    both = truth.node_mask(0, MUG) | truth.node_mask(0, BOX)
    merged = [m for m in _masks(_run(truth, _with(cross_object_rate=1.0))) if np.array_equal(m, both)]
    assert merged and mask_statistics(_run(truth, _with(cross_object_rate=1.0)), truth).cross_object_rate > 0
    assert not any(np.array_equal(m, both) for m in _masks(_run(truth, CLEAN)))


def test_texture_splits_a_patterned_part(truth):
    body = truth.node_mask(0, BODY)

    def pieces(masksets):
        return [m for m in masksets[0].masks if (m & ~body).sum() == 0 and m.sum() < 0.7 * body.sum()]

    noise = _with(texture_split_rate=1.0)
    assert len(pieces(_run(truth, noise, striped=True))) >= 4  # the bands, dark and light
    assert not pieces(_run(truth, noise, striped=False))  # a plain part stays whole
    assert not pieces(_run(truth, CLEAN, striped=True))
    with pytest.raises(ConfigError, match="splits parts by colour"):
        simulate_sam(truth, 0, SamModel(noise=noise))


def test_thin_parts_are_missed(truth):
    handle = truth.node_mask(0, HANDLE)
    thin = _masks(_run(truth, _with(thin_px=2)))
    assert not any((m & handle).any() for m in thin)  # neither the handle nor the mug's whole holds it
    assert any((m & truth.node_mask(0, BODY)).sum() == truth.node_mask(0, BODY).sum() for m in thin)
    assert any(np.array_equal(m, handle) for m in _masks(_run(truth, CLEAN)))


def test_granularity_tags_are_often_wrong(truth):
    wrong = mask_statistics(_run(truth, _with(tag_error_rate=1.0)), truth)
    assert wrong.tag_agreement < 0.8
    assert mask_statistics(_run(truth, CLEAN), truth).tag_agreement == 1.0


def test_scores_correlate_only_loosely_with_quality(truth):
    honest = mask_statistics(_run(truth, _with(straddle_rate=1.0, jitter_px=1.5)), truth)
    loose = mask_statistics(_run(truth, _with(straddle_rate=1.0, jitter_px=1.5, score_quality=0.0)), truth)
    assert honest.score_iou_corr > 0.5 and abs(loose.score_iou_corr) < 0.3
    scores = np.concatenate([ms.scores for ms in _run(truth, _with(score_quality=0.0))])
    assert scores.min() >= 0.75 and scores.std() > 0.02  # confident, whatever the mask


def test_profiles_order_the_failure_modes():
    assert PROFILES == ("clean", "mild", "realistic", "harsh")
    assert SamNoise.profile("clean") == CLEAN and SamNoise.profile("mild") == SamNoise()
    real, harsh = SamNoise.profile("realistic"), SamNoise.profile("harsh")
    for name in ("straddle_rate", "leak_rate", "duplicate_rate", "stuff_per_view", "shadow_rate", "cross_object_rate",
                 "texture_split_rate", "thin_px", "tag_error_rate"):
        assert getattr(harsh, name) > getattr(real, name) > getattr(SamNoise(), name) == 0, name
    assert harsh.score_quality < real.score_quality < 1.0 and real.needs_images
    with pytest.raises(ConfigError, match="unknown SAM profile 'noisy'"):
        SamNoise.profile("noisy")
    with pytest.raises(ConfigError, match="thin_px"):
        SamNoise(thin_px=1.5)


def test_profiles_are_seeded(truth):
    real = SamNoise.profile("realistic")
    a, b, c = _run(truth, real, True, 3), _run(truth, real, True, 3), _run(truth, real, True, 4)
    assert all(np.array_equal(x.masks, y.masks) and np.array_equal(x.scores, y.scores) for x, y in zip(a, b))
    assert any(x.masks.shape != y.masks.shape or not np.array_equal(x.masks, y.masks) for x, y in zip(a, c))
