"""Dense indicator, pair sets and batches (lego.indicator) on masks small enough to check by hand."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from lego.errors import ConfigError, MaskError
from lego.indicator import ViewSupervision
from lego.kernels import counting_sort, expand_pairs
from lego.masks.maskset import MaskSet

H = W = 8


def hand_view() -> tuple[MaskSet, np.ndarray]:
    """Object A (left half, level 1) > part A1 (top-left quarter, level 2) > subpart A11 (2x2 corner,
    level 3); object B (right half, level 1) with no parts."""
    m = np.zeros((4, H, W), bool)
    m[0, :, :4] = True
    m[1, :4, :4] = True
    m[2, :2, :2] = True
    m[3, :, 4:] = True
    return MaskSet(m, np.array([0, 1, 2, 0]), np.ones(4)), np.array([1, 2, 3, 1])


def px(y: int, x: int) -> int:
    return y * W + x


def reference_active(masks: MaskSet, levels: np.ndarray, pixel: int, k: int, inherit: str = "all") -> set[int]:
    """Supp A.1 with Python sets: M_inh^k(i) U M_inc^k(i); with ``inherit="finest"`` a pixel that
    inherits (l* < k) keeps only the smallest of its level-l* masks, with ``"stepwise"`` all but the
    ``k - l*`` largest (at least one; ties by mask index)."""
    cover = {m for m in range(len(masks)) if levels[m] > 0 and masks.masks[m].reshape(-1)[pixel]}
    coarse = {m for m in cover if levels[m] <= k}
    inc = {m for m in cover if levels[m] > k}
    if coarse:
        lstar = max(levels[m] for m in coarse)
        inh = {m for m in coarse if levels[m] == lstar}
        if inherit == "finest" and lstar < k:
            smallest = min(masks.masks[m].sum() for m in inh)
            inh = {m for m in inh if masks.masks[m].sum() == smallest}
        if inherit == "stepwise":
            largest_first = sorted(inh, key=lambda m: (-int(masks.masks[m].sum()), m))
            inh = set(largest_first[min(k - lstar, len(inh) - 1):])
        return inh | inc
    return inc


def decode(bits: torch.Tensor, index: np.ndarray) -> set[int]:
    """Bitset [words] -> original mask indices."""
    out = set()
    for w, word in enumerate(bits.tolist()):
        for b in range(64):
            if (word >> b) & 1:
                out.add(int(index[64 * w + b]))
    return out


@st.composite
def random_masks(draw, nested: bool):
    """Random mask sets on a small grid with levels 0..4 (0 = dropped).

    nested=True: a forest of rectangles, each child inside its parent with a strictly finer level
    (levels may skip, as re-graded masks do); nested=False: arbitrary overlapping masks and levels.
    """
    h, w = draw(st.integers(3, 7)), draw(st.integers(3, 7))
    masks, levels = [], []
    if nested:
        def grow(y0, y1, x0, x1, level, depth):
            for _ in range(draw(st.integers(0, 2 if depth < 3 else 0))):
                ya, yb = sorted(draw(st.tuples(st.integers(y0, y1 - 1), st.integers(y0 + 1, y1))))
                xa, xb = sorted(draw(st.tuples(st.integers(x0, x1 - 1), st.integers(x0 + 1, x1))))
                if yb <= ya or xb <= xa:
                    continue
                lv = level + draw(st.integers(1, 2))
                if lv > 4:
                    continue
                m = np.zeros((h, w), bool)
                m[ya:yb, xa:xb] = True
                masks.append(m)
                levels.append(0 if draw(st.integers(0, 9)) == 0 else lv)
                grow(ya, yb, xa, xb, lv, depth + 1)
        grow(0, h, 0, w, 0, 0)
    else:
        for _ in range(draw(st.integers(0, 8))):
            masks.append(np.array(draw(st.lists(st.booleans(), min_size=h * w, max_size=h * w))).reshape(h, w))
            levels.append(draw(st.integers(0, 4)))
    arr = np.stack(masks) if masks else np.zeros((0, h, w), bool)
    ms = MaskSet(arr, np.zeros(len(masks)), np.ones(len(masks)))
    return ms, np.array(levels, dtype=np.int64), 4


@pytest.mark.parametrize("inherit", ["all", "finest", "stepwise"])
@settings(max_examples=60, deadline=None)
@given(case=random_masks(nested=False))
def test_active_sets_are_supp_a1(case, inherit):
    masks, levels, L = case
    vs = ViewSupervision.build(masks, levels, L, inherit=inherit)
    h, w = masks.shape
    pixels = torch.arange(h * w)
    act = vs.active_sets(pixels)
    assert act.shape == (h * w, L, vs.words)
    for p in range(h * w):
        for k in range(1, L + 1):
            assert decode(act[p, k - 1], vs.mask_index) == reference_active(masks, levels, p, k, inherit)


@pytest.mark.parametrize("inherit", ["all", "finest", "stepwise"])
@settings(max_examples=80, deadline=None)
@given(case=st.one_of(random_masks(nested=True), random_masks(nested=False)))
def test_axioms(case, inherit):
    masks, levels, L = case
    vs = ViewSupervision.build(masks, levels, L, inherit=inherit)
    h, w = masks.shape
    pixels = torch.arange(h * w)
    ind = vs.indicator(pixels)  # [L, P, P]
    # monotonicity: I_k is non-increasing in k
    assert not (ind[1:] & ~ind[:-1]).any()
    # recursive inclusion: I_k = 1 implies I_k' = 1 for every coarser k' < k
    for k in range(L):
        for kc in range(k):
            assert not (ind[k] & ~ind[kc]).any()
    # inheritance: a pixel covered by a mask of level <= k has a non-empty active set at k
    act = vs.active_sets(pixels)
    lv = np.where(levels > 0, levels, 99)
    flat = masks.masks.reshape(len(masks), h * w)
    for k in range(1, L + 1):
        covered_coarse = (flat & (lv <= k)[:, None]).any(0)
        nonempty = (act[:, k - 1] != 0).any(-1).numpy()
        assert nonempty[covered_coarse].all()
    # and the indicator is symmetric, with I_k(i, i) = 1 exactly on covered pixels
    assert torch.equal(ind, ind.transpose(1, 2))
    covered = (flat & (levels > 0)[:, None]).any(0)
    assert torch.equal(ind.diagonal(dim1=1, dim2=2), torch.from_numpy(covered)[None].expand(L, -1))


def test_hand_case_active_sets_indicator_and_areas():
    masks, levels = hand_view()
    vs = ViewSupervision.build(masks, levels, 3)
    p = torch.tensor([px(0, 0), px(0, 3), px(3, 3), px(7, 0), px(0, 5)])  # A11, A1, A1, A only, B
    act = vs.active_sets(p)
    expect = [  # per pixel, per level: original mask ids
        [{0, 1, 2}, {1, 2}, {2}],
        [{0, 1}, {1}, {1}],  # level 3: inherits A1 (no level-3 mask here)
        [{0, 1}, {1}, {1}],
        [{0}, {0}, {0}],
        [{3}, {3}, {3}],
    ]
    for i in range(5):
        assert [decode(act[i, k], vs.mask_index) for k in range(3)] == expect[i]
    ind = vs.indicator(p).int()
    assert ind[0].tolist() == [[1, 1, 1, 1, 0]] * 4 + [[0, 0, 0, 0, 1]]
    assert ind[2, 0].tolist() == [1, 0, 0, 0, 0]  # the subpart splits off at level 3
    assert ind[2, 1].tolist() == [0, 1, 1, 0, 0]
    # governing areas (fractions of the 64 pixels): level-k mask, else inherited, smallest on ties
    a = vs.areas(p)
    np.testing.assert_allclose(a.numpy(), [[0.5, 0.25, 4 / 64], [0.5, 0.25, 0.25], [0.5, 0.25, 0.25],
                                           [0.5, 0.5, 0.5], [0.5, 0.5, 0.5]])


def test_finest_inheritance_separates_parts_graded_at_their_whole_level():
    """A box (level 1) whose two walls were graded level 1 too, and no level-2 mask: the paper's
    inheritance keeps the box active at level 2, so the walls stay one identity there; "finest"
    inherits each pixel's smallest level-1 mask, so they split at level 2 and stay one at level 1."""
    m = np.zeros((3, H, W), bool)
    m[0, 2:6, :] = True  # box
    m[1, 2:6, :4] = True  # wall A
    m[2, 2:6, 4:] = True  # wall B
    masks, levels = MaskSet(m, np.zeros(3), np.ones(3)), np.array([1, 1, 1])
    p = torch.tensor([px(3, 1), px(3, 6)])
    paper = ViewSupervision.build(masks, levels, 2, inherit="all").indicator(p)
    finest = ViewSupervision.build(masks, levels, 2, inherit="finest")
    assert paper[:, 0, 1].tolist() == [True, True]
    assert finest.indicator(p)[:, 0, 1].tolist() == [True, False]
    assert [decode(finest.active_sets(p)[0, k], finest.mask_index) for k in range(2)] == [{0, 1}, {1}]


def test_stepwise_inheritance_keeps_the_nesting_of_masks_of_one_level():
    """A box, its walls, the two single walls and the lid, all graded level 1: "finest" splits every
    part at level 2; "stepwise" drops one nesting step per level, so the walls stay one identity at
    level 2 (apart from the lid) and split at level 3."""
    m = np.zeros((5, H, W), bool)
    m[0, 2:6, :] = True  # box
    m[1, 2:6, :6] = True  # walls
    m[2, 2:6, :3] = True  # wall A
    m[3, 2:6, 3:6] = True  # wall B
    m[4, 2:6, 6:] = True  # lid
    masks, levels = MaskSet(m, np.zeros(5), np.ones(5)), np.ones(5, np.int64)
    p = torch.tensor([px(3, 1), px(3, 4), px(3, 7)])  # wall A, wall B, lid
    finest = ViewSupervision.build(masks, levels, 3, inherit="finest").indicator(p)
    stepwise = ViewSupervision.build(masks, levels, 3, inherit="stepwise").indicator(p)
    assert finest[:, 0, 1].tolist() == [True, False, False]
    assert stepwise[:, 0, 1].tolist() == [True, True, False]
    assert stepwise[:, 0, 2].tolist() == [True, False, False] == stepwise[:, 1, 2].tolist()


def test_no_contrastive_positive_through_a_small_inherited_mask():
    """Two 4-px objects and a 32-px one, all at level 1 with no parts in this view: with
    ``min_inherit_pixels`` 8, two pixels of a 4-px object are no positive at levels 2-3 (weight 0;
    the view is too coarse to show whether it has parts), but still one at its own level 1; they
    stay negatives of the other objects, and the 32-px object inherits as before."""
    m = np.zeros((3, H, W), bool)
    m[0, :2, :2] = True  # small object S1
    m[1, :2, 6:] = True  # small object S2
    m[2, 4:, :] = True  # large object
    masks, levels = MaskSet(m, np.zeros(3), np.ones(3)), np.array([1, 1, 1])
    p = torch.tensor([px(0, 0), px(1, 1), px(0, 7), px(5, 0), px(6, 6)])  # S1, S1, S2, large, large
    lv = torch.tensor([1, 2, 3])
    b = ViewSupervision.build(masks, levels, 3, min_inherit_pixels=8).batch(p, lv, torch.Generator().manual_seed(0))
    base = ViewSupervision.build(masks, levels, 3).batch(p, lv, torch.Generator().manual_seed(0))
    assert (base.weight > 0).all()
    pair = {(int(i), int(j)): n for n, (i, j) in enumerate(zip(b.i, b.j))}
    w = b.weight
    assert w[0, pair[0, 1]] > 0 and (w[1:, pair[0, 1]] == 0).all()  # the S1 positive: its own level only
    negatives = ~b.same.any(0)
    assert negatives.any() and (w[:, negatives] > 0).all()  # negatives kept
    assert (w[:, pair[3, 4]] > 0).all()  # the large object's positive kept
    np.testing.assert_allclose(w.sum(1).numpy(), 1.0, rtol=1e-5)
    with pytest.raises(ConfigError, match="min_inherit_pixels"):
        ViewSupervision.build(masks, levels, 3, min_inherit_pixels=-1)


def test_area_of_a_pixel_with_only_finer_masks():
    m = np.zeros((2, H, W), bool)
    m[0, :4] = True  # level 3, no coarser mask: at levels 1 and 2 it is active by inclusion
    m[1, :2] = True  # level 3 too, smaller: governs where both cover
    vs = ViewSupervision.build(MaskSet(m, np.zeros(2), np.ones(2)), np.array([3, 3]), 3)
    a = vs.areas(torch.tensor([px(0, 0), px(3, 0)]))
    np.testing.assert_allclose(a.numpy(), [[16 / 64] * 3, [32 / 64] * 3])


def test_pair_sets_and_batch_agree_with_the_dense_indicator():
    masks, levels = hand_view()
    vs = ViewSupervision.build(masks, levels, 3)
    g = torch.Generator().manual_seed(0)
    pixels = torch.arange(H * W)
    P = pixels.numel()
    ind = vs.indicator(pixels)
    for lv in ([1, 3], [2, 3], [1, 2, 3]):
        lv = torch.tensor(lv)
        qs = vs.pair_sets(pixels, lv)
        assert int(qs.q_in.sum() + qs.q_pos.sum() + qs.q_neg.sum()) == P * (P - 1) // 2
        assert not (qs.q_in & qs.q_pos).any() and not (qs.q_in & qs.q_neg).any() and not (qs.q_pos & qs.q_neg).any()
        sub = ind[lv - 1][:, qs.i, qs.j]  # [S, Q]
        assert torch.equal(qs.q_pos, sub.all(0)) and torch.equal(qs.q_neg, ~sub.any(0))
        b = vs.batch(pixels, lv, g)
        n_in, n_pos, n_neg = int(qs.q_in.sum()), int(qs.q_pos.sum()), int(qs.q_neg.sum())
        assert (b.n_in, b.n_pos, b.n_neg) == (n_in, n_pos, n_neg)
        take = n_in // 2
        assert b.i.numel() == n_in + min(n_pos, take) + min(n_neg, take)
        assert (b.i < b.j).all()
        key = b.i * P + b.j
        assert key.unique().numel() == key.numel()
        assert torch.equal(b.same, ind[lv - 1][:, b.i, b.j])
        in_keys = set((qs.i[qs.q_in] * P + qs.j[qs.q_in]).tolist())
        assert in_keys <= set(key.tolist())
        pos_keys = set((qs.i[qs.q_pos] * P + qs.j[qs.q_pos]).tolist())
        neg_keys = set((qs.i[qs.q_neg] * P + qs.j[qs.q_neg]).tolist())
        assert len(set(key.tolist()) & pos_keys) == min(n_pos, take)
        assert len(set(key.tolist()) & neg_keys) == min(n_neg, take)


def test_weights_are_capped_and_normalised_per_level():
    masks, levels = hand_view()
    pixels = torch.tensor([px(0, 0), px(1, 1), px(3, 3), px(7, 0), px(0, 5), px(7, 7)])
    for tau in (1e5, 20.0):
        vs = ViewSupervision.build(masks, levels, 3, tau_max=tau)
        lv = torch.tensor([1, 2, 3])
        b = vs.batch(pixels, lv, torch.Generator().manual_seed(1))
        a = vs.areas(pixels)[:, lv - 1].numpy()  # [P, S]
        raw = np.minimum(1.0 / (a[b.i] * a[b.j]), tau).T
        np.testing.assert_allclose(b.weight.numpy(), raw / raw.sum(1, keepdims=True), rtol=1e-6)
        np.testing.assert_allclose(b.weight.sum(1).numpy(), 1.0, rtol=1e-6)
        assert b.weight.dtype == torch.float32
    # with tau = 20 the subpart pair (1 / (4/64)^2 = 256 at level 3) is capped
    k = int(torch.nonzero((b.i == 0) & (b.j == 1)).reshape(-1)[0])
    assert raw[2, k] == 20.0 and raw[0, k] == 4.0  # level 1: A is half the view, 1 / 0.5^2


def test_empty_q_in_takes_p_pairs_from_each_set():
    masks, levels = hand_view()
    vs = ViewSupervision.build(masks, levels, 3)
    pixels = torch.arange(H * W)
    b = vs.batch(pixels, torch.tensor([2]), torch.Generator().manual_seed(0))  # one level: nothing inconsistent
    assert b.n_in == 0
    P = pixels.numel()
    assert b.i.numel() == min(b.n_pos, P) + min(b.n_neg, P)
    assert int(b.same.sum()) == min(b.n_pos, P)


def test_quantifier_over_all_levels():
    masks, levels = hand_view()
    vs = ViewSupervision.build(masks, levels, 3)
    p = torch.tensor([px(0, 0), px(0, 3)])  # A11 and A1: same at levels 1-2, split at 3
    assert vs.pair_sets(p, torch.tensor([1, 2])).q_pos.tolist() == [True]
    assert vs.pair_sets(p, torch.tensor([1, 2]), q_levels="all").q_in.tolist() == [True]
    assert vs.pair_sets(p).q_in.tolist() == [True]


def test_levels_above_the_finest_behave_as_the_finest():
    masks, levels = hand_view()
    vs = ViewSupervision.build(masks, levels, 3)
    pixels = torch.arange(H * W)
    g = torch.Generator().manual_seed(0)
    b8 = vs.batch(pixels, torch.tensor([1, 8]), g)
    b3 = vs.batch(pixels, torch.tensor([1, 3]), torch.Generator().manual_seed(0))
    assert torch.equal(b8.same, b3.same) and torch.equal(b8.i, b3.i)
    assert b8.levels.tolist() == [1, 8]


def test_sample_pixels():
    m = np.zeros((2, 32, 32), bool)
    m[0, :, :16] = True  # big mask, level 1
    m[1, 0, 20:22] = True  # 2-pixel mask, level 1
    vs = ViewSupervision.build(MaskSet(m, np.zeros(2), np.ones(2)), np.array([1, 1]), 1)
    assert vs.valid.numel() == 512 + 2
    g = torch.Generator().manual_seed(0)
    s = vs.sample_pixels(100, g)
    assert s.numel() == 100 and s.unique().numel() == 100
    assert torch.isin(s, vs.valid).all()  # uncovered pixels are never drawn
    again = vs.sample_pixels(100, torch.Generator().manual_seed(0))
    assert torch.equal(s, again)
    assert torch.equal(vs.sample_pixels(10_000, g).sort().values, vs.valid)
    # p(i) ∝ 1/A: the two pixels of the tiny mask carry 256x the weight of a big-mask pixel each
    hits = sum(int(torch.isin(torch.tensor([20, 21]), vs.sample_pixels(10, torch.Generator().manual_seed(k),
                                                                         uniform_fraction=0.0)).sum())
               for k in range(20))
    assert hits >= 30  # uniform sampling would hit them ~0.8 times in 20 draws of 10
    with pytest.raises(ConfigError):
        vs.sample_pixels(10, g, uniform_fraction=1.5)


def test_uncovered_pixels_get_zero_weight_and_no_masks_at_all():
    masks, levels = hand_view()
    m = masks.masks.copy()
    m[3] = False  # B gone: the right half is uncovered
    vs = ViewSupervision.build(MaskSet(m, masks.granularity, masks.scores), levels, 3)
    p = torch.tensor([px(0, 0), px(3, 3), px(0, 6), px(5, 6)])
    assert not vs.indicator(p)[:, 2, 3].any()  # two uncovered pixels are never "the same"
    b = vs.batch(p, torch.tensor([1, 3]), torch.Generator().manual_seed(0))
    touches = (b.i >= 2) | (b.j >= 2)
    assert (b.weight[:, touches] == 0).all() and (b.weight.sum(1) > 0.99).all()
    empty = ViewSupervision.build(masks, np.zeros(4, np.int64), 3)  # every mask dropped
    assert empty.valid.numel() == 0
    assert empty.sample_pixels(10, torch.Generator()).numel() == 0


def _pixel_pairs(g, picks, ga, gb, start, size):
    """The (i, j) of the pair numbers `picks` of pattern pair g (pixels in pattern order), sorted."""
    n = int((start + size).max())
    count = np.where(ga == gb, size[ga] * (size[ga] - 1) // 2, size[ga] * size[gb])
    parts = [(np.array([g]), None if picks is None else np.asarray(picks, np.int64))]
    i, j, group, runs = expand_pairs(parts, count, ga, gb, start, size, np.arange(n), n)
    assert runs == (i.size,)
    assert (group == g).all() and (np.diff(i) >= 0).all()  # sorted by i
    order = np.lexsort((j, i))
    return i[order], j[order]


def test_expand_pairs_enumerates_every_pair_once():
    size = np.array([800, 4, 3_000_000])
    start = np.array([0, 800, 804])
    ga, gb = np.array([0, 0, 2, 0]), np.array([0, 1, 2, 2])  # pattern pairs (0, 0), (0, 1), (2, 2), (0, 2)
    i, j = _pixel_pairs(0, None, ga, gb, start, size)
    assert i.size == 800 * 799 // 2 and (i < j).all() and (j < 800).all()
    assert np.unique(i * 800 + j).size == i.size
    i, j = _pixel_pairs(1, None, ga, gb, start, size)
    assert set(zip(i.tolist(), j.tolist())) == {(a, 800 + b) for a in range(800) for b in range(4)}
    # a huge group: pairs (c, d) with c < d are numbered d (d - 1) / 2 + c; check around row starts
    d = np.array([2, 1000, 65_537, 2_999_999])
    c = np.stack([np.zeros_like(d), d - 1], 1).reshape(-1)
    dd = d.repeat(2)
    i, j = _pixel_pairs(2, dd * (dd - 1) // 2 + c, ga, gb, start, size)
    order = np.lexsort((dd, c))
    assert np.array_equal(i - 804, c[order]) and np.array_equal(j - 804, dd[order])
    # a huge product block (a < b): r = first * size[b] + second, around row starts
    first = np.array([0, 1, 2, 799])
    second = np.array([0, 2_999_999, 1, 2_999_998])
    i, j = _pixel_pairs(3, first * 3_000_000 + second, ga, gb, start, size)
    assert np.array_equal(i, first) and np.array_equal(j - 804, second)


def test_counting_sort_is_a_stable_sort():
    keys = np.random.default_rng(0).integers(0, 37, 5_000)
    perm, offsets = counting_sort(keys, 40, np.arange(keys.size))
    assert np.array_equal(perm, np.argsort(keys, kind="stable"))
    assert np.array_equal(offsets, np.searchsorted(np.sort(keys), np.arange(41)))


def test_validation():
    masks, levels = hand_view()
    with pytest.raises(MaskError):
        ViewSupervision.build(masks, levels[:3], 3)
    with pytest.raises(MaskError):
        ViewSupervision.build(masks, levels + 5, 3)
    with pytest.raises(ConfigError):
        ViewSupervision.build(masks, levels, 9)
    with pytest.raises(ConfigError, match="inherit"):
        ViewSupervision.build(masks, levels, 3, inherit="smallest")
    vs = ViewSupervision.build(masks, levels, 3)
    g = torch.Generator()
    with pytest.raises(ConfigError):
        vs.active_sets(torch.tensor([H * W]))
    with pytest.raises(ConfigError):
        vs.batch(torch.arange(4), torch.tensor([0, 1]), g)
    with pytest.raises(ConfigError):
        vs.batch(torch.arange(4), torch.tensor([1.0]), g)
    with pytest.raises(ConfigError):
        vs.pair_sets(torch.arange(4), torch.tensor([1]), q_levels="some")
