"""Multi-view mask consensus (lego.masks.consensus) on hand-built views whose pixels' Gaussians are known."""

import numpy as np
import pytest
import scipy.sparse as sp
import torch

from lego.errors import ConfigError, MaskError
from lego.config import FeatureConfig
from lego.indicator import supervise
from lego.masks.consensus import confirmed_masks
from lego.masks.maskset import MaskSet
from lego.render.contributions import Contributions

H = W = 4


def view(ids: np.ndarray) -> Contributions:
    """One view whose pixel (y, x) has the single contributor ids[y, x] (-1: none), weight 1."""
    ids = torch.as_tensor(ids, dtype=torch.int32)[..., None]
    w = (ids >= 0).float()
    return Contributions(ids, w, torch.ones(H, W), w[..., 0])


def one_mask(cover: np.ndarray) -> MaskSet:
    return MaskSet(cover[None].astype(bool), np.zeros(1), np.ones(1))


def scene():
    """Three views of Gaussians 0..15 on a 4 x 4 grid (the same pixel sees the same Gaussian in each);
    the object is the left half. View 0's mask leaks onto one pixel of the right half (Gaussian 2)."""
    grid = np.arange(16).reshape(H, W)
    obj = np.zeros((H, W), bool)
    obj[:, :2] = True
    leaky = obj.copy()
    leaky[0, 2] = True
    masks = [one_mask(leaky), one_mask(obj), one_mask(obj)]
    contributions = [view(grid), view(grid), view(grid)]
    mutual = sp.csr_matrix(~np.eye(3, dtype=bool))
    return masks, contributions, mutual


def test_a_pixel_the_other_views_do_not_confirm_leaves_the_mask():
    masks, contributions, mutual = scene()
    out = confirmed_masks(masks, contributions, mutual)
    expect = masks[1].masks[0]
    assert np.array_equal(out[0].masks[0], expect)  # the leaked pixel is gone
    assert all(np.array_equal(o.masks, m.masks) for o, m in zip(out[1:], masks[1:]))  # confirmed: unchanged
    assert np.array_equal(out[0].granularity, masks[0].granularity) and np.array_equal(out[0].scores, masks[0].scores)
    # 0 turns it off; with a single partner (min_views 2) nobody can judge; a mask without partners stays
    assert confirmed_masks(masks, contributions, mutual, min_support=0.0) == masks
    lone = sp.csr_matrix(np.array([[0, 1, 0], [1, 0, 0], [0, 0, 0]], bool))
    assert np.array_equal(confirmed_masks(masks, contributions, lone)[0].masks, masks[0].masks)
    assert np.array_equal(confirmed_masks(masks, contributions, lone, min_views=1)[0].masks[0], expect)


def test_a_pixel_hidden_from_the_partners_views_stays():
    masks, contributions, mutual = scene()
    hidden = np.arange(16).reshape(H, W)
    hidden[0, 2] = 7  # views 1 and 2 never show Gaussian 2: they cannot judge the pixel of view 0
    out = confirmed_masks(masks, [contributions[0], view(hidden), view(hidden)], mutual)
    assert np.array_equal(out[0].masks, masks[0].masks)


def test_a_mask_the_partners_mostly_disagree_with_stays_whole():
    masks, contributions, mutual = scene()
    right = np.zeros((H, W), bool)
    right[:, 2:] = True  # a view-0 mask of the right half, "mutual" with left-half masks: a region question
    out = confirmed_masks([one_mask(right), masks[1], masks[2]], contributions, mutual)
    assert np.array_equal(out[0].masks[0], right)


def test_the_supervision_uses_the_confirmed_masks():
    masks, contributions, mutual = scene()
    levels = [np.array([1]), np.array([1]), np.array([1])]
    leaky = supervise(masks, levels, 1, FeatureConfig(min_view_support=0.0), contributions, mutual)[0]
    clean = supervise(masks, levels, 1, FeatureConfig(), contributions, mutual)[0]
    px = torch.tensor([0, 2])  # (0, 0) on the object and (0, 2), the leaked pixel
    assert leaky.indicator(px)[0, 0, 1] and not clean.indicator(px)[0, 0, 1]


def test_bad_input():
    masks, contributions, mutual = scene()
    with pytest.raises(ConfigError, match="min_support"):
        confirmed_masks(masks, contributions, mutual, min_support=1.5)
    with pytest.raises(ConfigError, match="min_views"):
        confirmed_masks(masks, contributions, mutual, min_views=0)
    with pytest.raises(MaskError, match="mutual"):
        confirmed_masks(masks, contributions, sp.csr_matrix((2, 2), dtype=bool))
    with pytest.raises(ConfigError, match="min_view_support"):
        FeatureConfig(min_view_support=-0.1).validate()
