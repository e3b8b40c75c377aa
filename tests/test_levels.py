"""Level assignment (lego.levels) on the hand-built planar world of `planar_world`."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import scipy.sparse as sp
import torch
from PIL import Image
from planar_world import near_far_scene, plane_means, plane_view, rect_mask, square_scale, top_camera

from lego.config import LevelParams, paper
from lego.errors import ConfigError, MaskError
from lego.eval.levels import global_scale_thresholds, granularity_levels, scale_levels
from lego.levels import (
    assign_levels,
    LevelAssignment,
    apart_from_containers,
    consensus_levels,
    consensus_scales,
    containers,
    covisibility,
    lift_masks,
    local_peaks,
    mask_incidence,
    mutual_groups,
    nest_levels,
    save_histogram_png,
    view_holders,
    view_support,
)
from lego.masks.maskset import MaskSet
from lego.render.contributions import Contributions
from lego.scene.cameras import Cameras


@pytest.fixture(scope="module")
def near_far():
    return near_far_scene()


def test_near_and_far_views_give_the_same_part_the_same_level(near_far):
    cams, names, masks, contribs, means = near_far
    out = assign_levels(masks, contribs, cams, means, quiet=True)
    far = dict(zip(names[0], out.levels[0].tolist()))
    near = dict(zip(names[1], out.levels[1].tolist()))
    assert far["A"] == 1 and far["B"] == 1
    assert near["A1"] == far["A1"] == 2  # SAM said "whole" near and "part" far
    assert near["A11"] == far["A11"] == 3
    assert far["B1"] == 2 and far["A2"] == 2
    assert out.n_levels == 3
    # the granularity baseline keeps SAM's view-dependent answer
    gran = granularity_levels(masks)
    assert gran[1][0] != gran[0][1]


def test_scales_match_the_squares(near_far):
    cams, names, masks, contribs, means = near_far
    out = assign_levels(masks, contribs, cams, means, LevelParams(erosion_radius=0), quiet=True)
    for v in range(2):
        X, _ = plane_view(cams.viewmats[v], cams.Ks[v], int(cams.widths[v]))
        for m, (n, s) in enumerate(zip(names[v], out.scales[v])):
            pts = X[masks[v].masks[m]]  # the pixel centres on the plane: exactly what depth lifting sees
            assert s == pytest.approx(2 * np.sqrt(pts.var(0).sum()), rel=1e-4), n
            assert s == pytest.approx(square_scale(n), rel=0.1), n
    # the same square seen near and far gets the same scale (3D, not apparent size)
    assert out.scales[1][0] == pytest.approx(out.scales[0][1], rel=0.05)


def test_gaussian_lift_is_quantised_to_the_grid(near_far):
    cams, names, masks, contribs, means = near_far
    params = LevelParams(lift="gaussian", erosion_radius=0)
    lf = lift_masks(masks[0], contribs[0], cams.viewmats[0], cams.Ks[0], means, params)
    ids = contribs[0].ids[..., 0].reshape(-1).long()
    pts = means[ids].double().numpy()
    for m, s in enumerate(lf.scales):
        sel = masks[0].masks[m].reshape(-1)
        assert s == pytest.approx(2 * np.sqrt(pts[sel].var(0).sum()), rel=1e-9)
        assert s == pytest.approx(square_scale(names[0][m]), rel=0.15)


def test_erosion_removes_flying_boundary_pixels():
    res = 64
    vm, K = top_camera(0.0, 0.0, 2.0, 1.0, res)
    X, contrib = plane_view(vm, K, res)
    mask = rect_mask(X, -0.5, 0.5, -0.5, 0.5)
    inner = np.zeros_like(mask)
    inner[1:-1, 1:-1] = mask[:-2, 1:-1] & mask[2:, 1:-1] & mask[1:-1, :-2] & mask[1:-1, 2:]
    depth = contrib.depth.clone()
    depth[torch.from_numpy(mask & ~inner)] = 6.0  # boundary pixels mix in a far background
    noisy = Contributions(contrib.ids, contrib.weights, depth, contrib.alpha)
    ms = MaskSet(mask[None], np.zeros(1), np.ones(1))
    raw = lift_masks(ms, noisy, vm, K, plane_means(), LevelParams(erosion_radius=0)).scales[0]
    eroded = lift_masks(ms, noisy, vm, K, plane_means(), LevelParams(erosion_radius=1)).scales[0]
    clean = lift_masks(ms, contrib, vm, K, plane_means(), LevelParams(erosion_radius=0)).scales[0]
    assert raw > 1.5 * clean  # flying pixels blow the std up
    assert eroded == pytest.approx(clean, rel=0.1)


def test_tiny_and_background_masks_are_dropped():
    res = 32
    vm, K = top_camera(0.0, 0.0, 2.0, 1.0, res)
    X, contrib = plane_view(vm, K, res)
    alpha = contrib.alpha.clone()
    alpha[:, :8] = 0.0  # nothing rendered on the left strip
    contrib = Contributions(contrib.ids, contrib.weights, contrib.depth, alpha)
    big = rect_mask(X, -0.5, 0.5, -0.5, 0.5)
    tiny = np.zeros_like(big)
    tiny[15:17, 15:17] = True  # 4 pixels < min_points
    left = np.zeros_like(big)
    left[:, :8] = True  # only transparent pixels
    ms = MaskSet(np.stack([big, tiny, left]), np.zeros(3), np.ones(3))
    cams = Cameras(vm[None], K[None], torch.tensor([res]), torch.tensor([res]))
    out = assign_levels([ms], [contrib], cams, plane_means(), quiet=True)
    assert out.levels[0].tolist() == [1, 0, 0]
    assert np.isfinite(out.scales[0][0]) and np.isnan(out.scales[0][1:]).all()
    assert out.diagnostics.n_points[1:].tolist() == [0, 0]


@pytest.mark.parametrize("share", [0.0, 0.5])
def test_sparse_neighbours_equal_brute_force(near_far, share):
    cams, names, masks, contribs, means = near_far
    rng = np.random.default_rng(3)
    params = LevelParams(erosion_radius=0, support_share=share)
    hits, sup, pix = [], [], []
    for v in range(2):
        # give every pixel a second, random contributor so hits and support differ
        c = contribs[v]
        H, W = c.shape
        second = torch.from_numpy(rng.integers(0, means.shape[0], (H, W, 1)).astype(np.int32))
        w2 = torch.from_numpy(rng.choice([0.01, 0.2], (H, W, 1)).astype(np.float32))
        c2 = Contributions(torch.cat([c.ids, second], -1), torch.cat([c.weights * 0.7, w2], -1), c.depth, c.alpha)
        lf = lift_masks(masks[v], c2, cams.viewmats[v], cams.Ks[v], means, params)
        h, s = mask_incidence(lf.pixels, c2, means.shape[0], params.support_min_weight, params.support_share)
        hits.append(h)
        sup.append(s)
        pix.append((lf.pixels.toarray(), c2))
    contain, nbrs = covisibility(sp.vstack(hits).tocsr(), sp.vstack(sup).tocsr(), 0.5)
    # brute force: Python sets per mask
    heavy, seen = [], []
    for P, c in pix:
        ids = c.ids.reshape(-1, c.top_k).numpy()
        w = c.weights.reshape(-1, c.top_k).numpy()
        total = {}  # each Gaussian's weight over the whole view
        for g, x in zip(ids.ravel(), w.ravel()):
            if g >= 0 and x > 0:
                total[int(g)] = total.get(int(g), 0.0) + float(x)
        for row in P:
            px = np.flatnonzero(row)
            heavy.append(ids[px, 0].tolist())
            held = {}
            for p in px:
                for g, x in zip(ids[p], w[p]):
                    held[int(g)] = held.get(int(g), 0.0) + float(x)
            seen.append({int(g) for p in px for g, x in zip(ids[p], w[p])
                         if g >= 0 and x >= params.support_min_weight and x > 0
                         and held[int(g)] / total[int(g)] >= params.support_share})
    T = len(heavy)
    ref = np.zeros((T, T))
    for a in range(T):
        for b in range(T):
            if a != b:
                ref[a, b] = np.mean([g in seen[b] for g in heavy[a]])
    np.testing.assert_allclose(contain.toarray(), ref, atol=1e-12)
    assert (nbrs.toarray() == (np.maximum(ref, ref.T) >= 0.5)).all()
    mutual = mutual_groups(contain, 0.5).toarray()
    assert (mutual == ((ref >= 0.5) & (ref.T >= 0.5))).all()
    # formed a few rows at a time and pruned under `keep`: the kept entries and the neighbours are the same
    pruned, nbrs_pruned = covisibility(sp.vstack(hits).tocsr(), sp.vstack(sup).tocsr(), 0.5, keep=0.3, block_rows=3)
    np.testing.assert_allclose(pruned.toarray(), np.where(ref >= 0.3, ref, 0.0), atol=1e-12)
    assert (nbrs_pruned.toarray() == nbrs.toarray()).all()
    with pytest.raises(ConfigError, match="threshold >= keep"):
        covisibility(sp.vstack(hits).tocsr(), sp.vstack(sup).tocsr(), 0.5, keep=0.6)
    # more kept containments than the memory allows: a clear error, not a machine out of memory
    kept = int((ref >= 0.3).sum())
    covisibility(sp.vstack(hits).tocsr(), sp.vstack(sup).tocsr(), 0.5, keep=0.3, max_pairs=kept)
    with pytest.raises(MaskError, match="too many overlapping masks.*fewer masks per view"):
        covisibility(sp.vstack(hits).tocsr(), sp.vstack(sup).tocsr(), 0.5, keep=0.3, block_rows=3, max_pairs=kept - 1)
    # the far and near views of A1 are the same region seen twice: mutual; A1 and its whole A are not
    assert mutual[1, 6] and not mutual[0, 1] and nbrs[0, 1]
    # framed: for target masks, only the hits on Gaussians the target's view sees count
    seen_v = [view_support(c, means.shape[0], params.support_min_weight) for _, c in pix]
    view = np.repeat([0, 1], [len(masks[0]), len(masks[1])])
    target = rng.random(T) < 0.5
    framed, _ = covisibility(sp.vstack(hits).tocsr(), sp.vstack(sup).tocsr(), 0.5,
                             (sp.vstack(seen_v).tocsr(), view, target), block_rows=4)
    vis = [set(np.flatnonzero(s.toarray()[0]).tolist()) for s in seen_v]
    for a in range(T):
        for b in np.flatnonzero(target):
            if a != b:
                shown = [g for g in heavy[a] if g in vis[view[b]]]
                ref[a, b] = np.mean([g in seen[b] for g in shown]) if shown else 0.0
    np.testing.assert_allclose(framed.toarray(), ref, atol=1e-12)


def test_a_gaussian_bleeding_into_a_masks_edge_is_not_the_masks():
    # one row of 4 pixels: the arm (pixels 0-1, Gaussian 0) lies beside the table (pixels 2-3,
    # Gaussian 1), and Gaussian 0's soft edge reaches pixel 2 with a little weight
    ids = torch.tensor([[[0, -1], [0, -1], [1, 0], [1, -1]]], dtype=torch.int32)
    weights = torch.tensor([[[0.8, 0.0], [0.8, 0.0], [0.9, 0.05], [0.9, 0.0]]])
    contrib = Contributions(ids, weights, torch.ones(1, 4), torch.ones(1, 4))
    pixels = sp.csr_matrix(np.array([[1, 1, 0, 0], [0, 0, 1, 1]], bool))
    for share, arm_in_table in ((0.0, 1.0), (0.5, 0.0)):
        hits, support = mask_incidence(pixels, contrib, 2, min_weight=0.01, share=share)
        contain, _ = covisibility(hits, support, 0.5)
        assert contain[0, 1] == arm_in_table  # c(arm -> table): the arm's hits on the table's Gaussians
        assert contain[1, 0] == 0.0  # the table's hits are on Gaussian 1 alone
    # Gaussian 0 puts 0.05 / 1.65 of its weight on the table's pixels, so shares up to that keep it there
    assert mask_incidence(pixels, contrib, 2, 0.01, share=0.03)[1][1, 0]
    assert not mask_incidence(pixels, contrib, 2, 0.01, share=0.031)[1][1, 0]


def test_local_peaks_count_adapts_and_is_capped():
    rng = np.random.default_rng(0)
    centres = np.log([4.0, 1.0, 0.25])
    ls = np.concatenate([c + rng.normal(0, 0.03, 6) for c in centres])
    T = ls.size
    everyone = sp.csr_matrix(~np.eye(T, dtype=bool))
    levels, peaks = local_peaks(ls, everyone, LevelParams())
    assert len(peaks[0]) == 3
    np.testing.assert_allclose(peaks[0], centres, atol=0.1)  # coarse to fine
    assert levels.tolist() == [1] * 6 + [2] * 6 + [3] * 6
    # ten well separated scales, but at most max_levels peaks
    ls10 = np.repeat(np.log(2.0) * np.arange(10), 3)
    full = sp.csr_matrix(~np.eye(30, dtype=bool))
    lv, pk = local_peaks(ls10, full, LevelParams(max_levels=8))
    assert len(pk[0]) == 8 and lv.max() == 8
    assert np.all(np.diff(pk[0]) < 0)


def test_isolated_masks_are_their_own_region():
    ls = np.log([1.0, 0.5, 0.1])
    lv, pk = local_peaks(ls, sp.csr_matrix((3, 3), dtype=bool), LevelParams())
    assert lv.tolist() == [1, 1, 1]  # no neighbours: each mask is the coarsest of its region
    assert all(len(p) == 1 for p in pk)


def test_log_versus_linear_assignment():
    # peaks at 4 and 1; a mask of scale 2.1 is nearer 4 in ratio but nearer 1 in absolute terms
    ls = np.log(np.array([4.0] * 20 + [1.0] * 20 + [2.1]))  # the lone 2.1 is no peak (rel. prominence)
    T = ls.size
    everyone = sp.csr_matrix(~np.eye(T, dtype=bool))
    lv_log, _ = local_peaks(ls, everyone, LevelParams(log_assignment=True))
    lv_lin, _ = local_peaks(ls, everyone, LevelParams(log_assignment=False))
    assert lv_log[-1] == 1 and lv_lin[-1] == 2


def test_baselines():
    ms = MaskSet(np.zeros((4, 2, 2), bool), np.array([0, 1, 2, -1]), np.ones(4))
    assert granularity_levels([ms])[0].tolist() == [1, 2, 3, 0]
    scales = [np.array([5.0, 1.5, 0.2, np.nan])]
    assert scale_levels([ms], scales, [1.0, 3.0])[0].tolist() == [1, 2, 3, 0]
    assert scale_levels([ms], scales, [3.0, 1.0])[0].tolist() == [1, 2, 3, 0]
    rng = np.random.default_rng(1)
    s = np.exp(np.concatenate([np.log(c) + rng.normal(0, 0.03, 20) for c in (4.0, 1.0, 0.25)]))
    th = global_scale_thresholds([s], 3)
    np.testing.assert_allclose(np.log(th), [np.log(2.0), np.log(0.5)], atol=0.1)
    assert global_scale_thresholds([s], 1).size == 0
    with pytest.raises(ConfigError):
        global_scale_thresholds([s], 0)
    with pytest.raises(MaskError):
        scale_levels([ms], [np.ones(3)], [1.0])


def test_consensus_scale_and_level():
    ls = np.log(np.array([1.0, 2.0, 4.0, 0.5, 8.0]))
    mutual = sp.csr_matrix(np.array([[0, 1, 1, 0, 0], [1, 0, 1, 0, 0], [1, 1, 0, 0, 0], [0, 0, 0, 0, 0],
                                     [0, 0, 0, 0, 0]], bool))
    voters = np.array([True, True, False, True, True])  # mask 2 is cut by the border
    out = consensus_scales(ls, mutual, voters)
    np.testing.assert_allclose(np.exp(out), [np.sqrt(2.0), np.sqrt(2.0), np.sqrt(2.0), 0.5, 8.0])
    lv = np.array([2, 2, 3, 1, 0])
    assert consensus_levels(lv, mutual, np.ones(5)).tolist() == [2, 2, 2, 1, 0]
    tie = sp.csr_matrix(np.array([[0, 1], [1, 0]], bool))
    # a two-view tie goes to the better observed mask (more lifted points), for both masks
    assert consensus_levels(np.array([1, 2]), tie, np.array([10, 50])).tolist() == [2, 2]
    assert consensus_levels(np.array([1, 2]), tie, np.array([50, 10])).tolist() == [1, 1]
    assert consensus_levels(np.array([1, 2]), tie, np.array([7, 7])).tolist() == [1, 1]  # then the lower index


def test_consensus_vote_is_repeated_to_a_fixed_point():
    chain = sp.csr_matrix(np.array([[0, 0, 0, 1, 1], [0, 0, 1, 0, 1], [0, 1, 0, 1, 1], [1, 0, 1, 0, 0],
                                    [1, 1, 1, 0, 0]], bool))
    strength = np.arange(5, 0, -1).astype(float)
    lv = np.array([3, 3, 2, 2, 2])
    once = consensus_levels(lv, chain, strength)
    assert once.tolist() == [2, 2, 2, 2, 3]  # mask 4 saw the old levels of masks 0 and 1
    assert consensus_levels(lv, chain, strength, rounds=10).tolist() == [2, 2, 2, 2, 2]
    assert consensus_levels(once, chain, strength).tolist() == [2, 2, 2, 2, 2]
    # masks 1 and 2 swap levels every round: the repetition stops instead of running all rounds
    swap = sp.csr_matrix(np.array([[0, 0, 0, 0, 0], [0, 0, 1, 1, 0], [0, 1, 0, 0, 1], [0, 1, 0, 0, 0],
                                   [0, 0, 1, 0, 0]], bool))
    start = np.array([1, 1, 2, 2, 1])
    flipped = consensus_levels(start, swap, strength)
    assert flipped.tolist() == [1, 2, 1, 1, 2] and consensus_levels(flipped, swap, strength).tolist() == start.tolist()
    assert consensus_levels(start, swap, strength, rounds=10).tolist() == flipped.tolist()


def test_containers_are_larger_coarser_holders_that_are_not_the_same_region():
    # 0: a whole; 1: its part (held by 0 at 0.9, holding 0.3 of it); 2: the part from another view
    # (mutual with 1); 3: the whole seen again (mutual with 0, holds 1 too); 4: a cut whole; 5: a
    # holder only 0.05 larger; 6: a holder of the same tag, larger by 1.0; 7: dropped
    T = 8
    c = np.zeros((T, T))
    c[1, [0, 3, 4, 5, 6]] = 0.9
    c[[0, 3, 4, 5, 6], 1] = 0.3
    c[1, 2] = c[2, 1] = 0.8
    c[0, 3] = c[3, 0] = 0.9
    c[2, 0] = 0.75
    c[7, 0] = 0.9
    contain = sp.csr_matrix(c)
    ls = np.array([-1.0, -1.5, -1.5, -1.0, -1.0, -1.45, -0.5, np.nan])
    tags = np.array([0, 1, 1, 0, 0, 0, 1, 1])
    cut = np.array([0, 0, 0, 0, 1, 0, 0, 0], bool)
    mutual = mutual_groups(contain, LevelParams().mutual_threshold)
    i, j = containers(contain, mutual, ls, tags, cut, LevelParams())
    assert sorted(zip(i.tolist(), j.tolist())) == [(1, 0), (1, 3), (1, 6), (2, 0)]
    # without the tags (all -1) only the holder larger by more than nest_margin_untagged is left
    i, j = containers(contain, mutual, ls, np.full(T, -1), cut, LevelParams())
    assert sorted(zip(i.tolist(), j.tolist())) == [(1, 6)]


def test_nesting_is_a_fixed_point_capped_at_max_levels():
    # a chain 3 in 2 in 1 in 0, all at level 1; mask 4 is dropped and nests nothing
    pairs = (np.array([1, 2, 3, 4]), np.array([0, 1, 2, 3]))
    assert nest_levels(np.array([1, 1, 1, 1, 0]), pairs).tolist() == [1, 2, 3, 4, 0]
    assert nest_levels(np.array([1, 1, 1, 1, 0]), pairs, max_levels=3).tolist() == [1, 2, 3, 3, 0]
    assert nest_levels(np.array([1, 3, 1, 5, 2]), pairs).tolist() == [1, 3, 4, 5, 6]  # levels only grow


def test_the_vote_leaves_out_the_containers_and_their_partners():
    # 0 and 1: a whole from two views (mutual); 2 and 3: a part from two views (mutual); 2 is also
    # mutual with 1 (a chain through the mutual graph); 0 contains 2
    mutual = sp.csr_matrix(np.array([[0, 1, 0, 0], [1, 0, 1, 0], [0, 1, 0, 1], [0, 0, 1, 0]], bool))
    kept = apart_from_containers(mutual, (np.array([2]), np.array([0]))).toarray()
    assert kept.tolist() == [[0, 1, 0, 0], [1, 0, 0, 0], [0, 0, 0, 1], [0, 0, 1, 0]]
    # so the nested part keeps its level: without the cut the whole's partner pulls it back
    nested = nest_levels(np.array([1, 1, 1, 1]), (np.array([2]), np.array([0])))
    assert nested.tolist() == [1, 1, 2, 1]
    strength = np.array([4.0, 3.0, 2.0, 1.0])
    assert consensus_levels(nested, sp.csr_matrix(kept), strength).tolist() == [1, 1, 2, 2]
    assert consensus_levels(nested, mutual, strength)[2] == 1


def test_the_vote_cut_holds_with_hundreds_of_containers():
    # mask 0 is held by 256 containers (1..256) that are mutual with each other and with 257, and 0 is
    # mutual with 257: 256 paths link 0 to 257, which a count in int8 wraps to 0
    T = 258
    dense = np.zeros((T, T), bool)
    dense[1:, 1:] = True
    dense[0, 257] = dense[257, 0] = True
    np.fill_diagonal(dense, False)
    pairs = (np.zeros(256, np.int64), np.arange(1, 257))
    expected = dense.copy()
    expected[0, 257] = expected[257, 0] = False
    for block_rows in (2048, 7):
        assert (apart_from_containers(sp.csr_matrix(dense), pairs, block_rows).toarray() == expected).all()


def test_a_part_of_nearly_its_wholes_scale_is_nested_below_it():
    # a whole W (0.8 square) and its part P (its top 0.8 x 0.35 strip) in three top views: P's
    # scale is e^-0.27 of W's, one histogram peak, but P holds less than half of W (not mutual)
    W, P = (-0.4, 0.4, -0.4, 0.4), (-0.4, 0.4, 0.05, 0.4)
    res, views = 96, []
    for cx, cy, height in ((0.0, 0.0, 3.0), (0.1, -0.1, 2.5), (-0.1, 0.05, 2.8)):
        vm, K = top_camera(cx, cy, height, 1.5, res)
        X, contrib = plane_view(vm, K, res)
        views.append((vm, K, MaskSet(np.stack([rect_mask(X, *W), rect_mask(X, *P)]), np.array([0, 1]),
                                     np.ones(2)), contrib))
    cams = Cameras(torch.stack([v[0] for v in views]), torch.stack([v[1] for v in views]),
                   torch.full((3,), res), torch.full((3,), res), ["a", "b", "c"])
    masks, contribs = [v[2] for v in views], [v[3] for v in views]
    flat = assign_levels(masks, contribs, cams, plane_means(), LevelParams(nest_containers=False, view_stacking=False),
                         quiet=True)
    assert [lv.tolist() for lv in flat.levels] == [[1, 1]] * 3
    for params in (LevelParams(), LevelParams(view_stacking=False), LevelParams(nest_containers=False)):
        nested = assign_levels(masks, contribs, cams, plane_means(), params, quiet=True)  # in 3D, in each view, both
        assert [lv.tolist() for lv in nested.levels] == [[1, 2]] * 3
        assert nested.diagnostics.nested.tolist() == [False, True] * 3


def _three_top_views(rects, tags, res=96):
    """Cameras, masks and contributions of three top views of the plane, each with the masks `rects`."""
    views = []
    for cx, cy, height in ((0.0, 0.0, 3.0), (0.1, -0.1, 2.5), (-0.1, 0.05, 2.8)):
        vm, K = top_camera(cx, cy, height, 1.5, res)
        X, contrib = plane_view(vm, K, res)
        views.append((vm, K, MaskSet(np.stack([rect_mask(X, *r) for r in rects]), np.array(tags),
                                     np.ones(len(rects))), contrib))
    cams = Cameras(torch.stack([v[0] for v in views]), torch.stack([v[1] for v in views]),
                   torch.full((3,), res), torch.full((3,), res), ["a", "b", "c"])
    return cams, [v[2] for v in views], [v[3] for v in views]


def test_masks_of_one_level_stacked_in_a_view_grade_what_they_hold_below_them_all():
    # a whole F, its part B of 0.75 of it (mutual with F: one level by the vote) and B's part Q
    F, B, Q = (-0.4, 0.4, -0.4, 0.4), (-0.4, 0.4, -0.4, 0.2), (-0.4, -0.1, -0.4, 0.2)
    cams, masks, contribs = _three_top_views((F, B, Q), [0, 1, 2])
    plain = assign_levels(masks, contribs, cams, plane_means(), LevelParams(view_stacking=False), quiet=True)
    assert [lv.tolist() for lv in plain.levels] == [[1, 1, 2]] * 3  # Q below F and B, B at F's level
    stacked = assign_levels(masks, contribs, cams, plane_means(), quiet=True)
    assert [lv.tolist() for lv in stacked.levels] == [[1, 2, 3]] * 3  # each below all that hold it in its view
    i, j = view_holders(masks, 0.9)
    assert sorted(zip(i.tolist(), j.tolist())) == sorted((3 * v + a, 3 * v + b) for v in range(3)
                                                         for a, b in ((1, 0), (2, 0), (2, 1)))
    # a mask half inside another is not held, and of two equal masks neither holds the other
    half = MaskSet(np.stack([masks[0].masks[0], masks[0].masks[0], masks[0].masks[2] | ~masks[0].masks[1]]),
                   np.zeros(3), np.ones(3))
    assert view_holders([half], 0.9)[0].size == 0
    # a near-copy a few pixels smaller (SAM's one region twice) is not held either
    copy = masks[0].masks[0].copy()
    copy[np.flatnonzero(copy.any(1))[0]] = False  # the whole less its first row
    assert 0.9 < copy.sum() / masks[0].masks[0].sum() < 1
    twins = MaskSet(np.stack([masks[0].masks[0], copy]), np.zeros(2), np.ones(2))
    assert view_holders([twins], 0.9)[0].size == 0
    with pytest.raises(ConfigError, match="stack_containment"):
        LevelParams(stack_containment=1.5).validate()


def test_the_nesting_holds_after_the_vote_moves_a_container_deeper():
    # views a and b: a whole W (SAM: whole) and its part P (part); view c: P tagged a whole and P's
    # sub-part Q (its left 0.35). P in c has no container (same tag as W, e^0.27 smaller) and Q's
    # container is P in c; the vote moves P in c to the level of P's other views, below W
    W, P, Q = (-0.4, 0.4, -0.4, 0.4), (-0.4, 0.4, 0.05, 0.4), (-0.4, -0.05, 0.05, 0.4)
    res, views = 96, []
    for (cx, cy, height), rects, tags in (((0.0, 0.0, 3.0), (W, P), [0, 1]), ((0.1, -0.1, 2.5), (W, P), [0, 1]),
                                          ((-0.1, 0.05, 2.8), (P, Q), [0, 1])):
        vm, K = top_camera(cx, cy, height, 1.5, res)
        X, contrib = plane_view(vm, K, res)
        views.append((vm, K, MaskSet(np.stack([rect_mask(X, *r) for r in rects]), np.array(tags), np.ones(2)),
                      contrib))
    cams = Cameras(torch.stack([v[0] for v in views]), torch.stack([v[1] for v in views]),
                   torch.full((3,), res), torch.full((3,), res), ["a", "b", "c"])
    masks, contribs = [v[2] for v in views], [v[3] for v in views]
    alone = LevelParams(view_stacking=False)  # the stacking would put Q below P in c too
    once = assign_levels(masks, contribs, cams, plane_means(), replace(alone, nest_after_vote=False), quiet=True)
    assert [lv.tolist() for lv in once.levels] == [[1, 2], [1, 2], [2, 2]]  # Q at its container's level
    final = assign_levels(masks, contribs, cams, plane_means(), alone, quiet=True)
    assert [lv.tolist() for lv in final.levels] == [[1, 2], [1, 2], [2, 3]]
    assert final.diagnostics.nested.tolist() == [False, True, False, True, False, True]


def test_cut_masks_do_not_vote():
    res = 64
    vm, K = top_camera(0.0, 0.0, 1.0, 0.5, res)
    X, contrib = plane_view(vm, K, res)
    whole = rect_mask(X, -0.45, 0.45, -0.45, 0.45)
    cut = rect_mask(X, 0.2, 0.9, -0.1, 0.1)  # runs off the right edge
    ms = MaskSet(np.stack([whole, cut]), np.zeros(2), np.ones(2))
    lf = lift_masks(ms, contrib, vm, K, plane_means(), LevelParams())
    assert lf.cut.tolist() == [False, True]
    cams = Cameras(vm[None], K[None], torch.tensor([res]), torch.tensor([res]))
    out = assign_levels([ms], [contrib], cams, plane_means(), quiet=True)
    assert out.diagnostics.voters.tolist() == [True, False]
    _, raw, _ = out.diagnostics.histogram(0)
    assert raw.sum() == 1  # the cut mask is a neighbour but does not count in the whole's histogram
    voting = assign_levels([ms], [contrib], cams, plane_means(), LevelParams(cut_masks_vote=True), quiet=True)
    assert voting.diagnostics.histogram(0)[1].sum() == 2


def test_a_cut_mask_is_compared_with_what_its_view_sees():
    res = 64
    cams, masks, contribs = [], [], []
    for cx in (0.0, 0.55):  # view 1 sees x in [0.05, 1.05]: 25 / 60 of the rectangle, cut by the border
        vm, K = top_camera(cx, 0.0, 1.0, 0.5, res)
        X, contrib = plane_view(vm, K, res)
        cams.append((vm, K))
        masks.append(MaskSet(rect_mask(X, -0.3, 0.3, -0.2, 0.2)[None], np.zeros(1), np.ones(1)))
        contribs.append(contrib)
    cameras = Cameras(torch.stack([c[0] for c in cams]), torch.stack([c[1] for c in cams]),
                      torch.tensor([res, res]), torch.tensor([res, res]))
    runs = {mode: assign_levels(masks, contribs, cameras, plane_means(), LevelParams(framed_overlap=mode), quiet=True)
            for mode in ("none", "cut", "all")}
    assert runs["cut"].diagnostics.cut.tolist() == [False, True]
    # unframed, 42 % of the whole's hits fall in the cut mask: not the same region
    assert runs["none"].diagnostics.n_mutual.tolist() == [0, 0]
    # framed, all of the whole's hits that view 1 sees do: mutual, one consensus scale and level
    assert runs["cut"].diagnostics.n_mutual.tolist() == [1, 1]
    assert runs["all"].diagnostics.n_mutual.tolist() == [1, 1]
    d = runs["cut"].diagnostics
    assert d.log_scales[1] == d.log_scales[0]  # the cut mask takes its uncut partner's scale
    with pytest.raises(ConfigError, match="framed_overlap"):
        LevelParams(framed_overlap="some").validate()


def test_paper_preset_is_the_literal_reading(near_far):
    p = paper().build.levels
    assert (p.consensus_scale, p.consensus_level, p.cut_masks_vote, p.log_assignment, p.framed_overlap,
            p.nest_containers, p.view_stacking) == (False, False, True, False, "none", False, False)
    cams, names, masks, contribs, means = near_far
    out = assign_levels(masks, contribs, cams, means, p, quiet=True)
    assert isinstance(out, LevelAssignment)
    assert dict(zip(names[1], out.levels[1].tolist())) == {"A1": 2, "A11": 3}
    d = out.diagnostics
    assert np.array_equal(d.argmin_levels, np.concatenate(out.levels))  # no consensus step


def test_histogram_picture(near_far, tmp_path):
    cams, names, masks, contribs, means = near_far
    out = assign_levels(masks, contribs, cams, means, quiet=True)
    d = out.diagnostics
    t = d.pooled(1, 0)  # near view's A1
    assert d.view[t] == 1 and d.index[t] == 0
    assert d.n_neighbours[t] >= 3  # A far, A1 far, A11 far and near
    centres, raw, smooth = d.histogram(t)
    assert raw.sum() == d.n_neighbours[t] + 1
    path = save_histogram_png(out, 1, 0, tmp_path / "hist.png")
    with Image.open(path) as im:
        assert im.size[0] > 300 and im.size[1] > 200


def test_input_validation(near_far):
    cams, names, masks, contribs, means = near_far
    with pytest.raises(MaskError, match="one MaskSet"):
        assign_levels(masks[:1], contribs, cams, means, quiet=True)
    with pytest.raises(MaskError, match="means"):
        assign_levels(masks, contribs, cams, means[:, :2], quiet=True)
    with pytest.raises(MaskError, match="only 10 means"):
        assign_levels(masks, contribs, cams, means[:10], quiet=True)
    small = MaskSet(masks[0].masks[:, :50], masks[0].granularity, masks[0].scores)
    with pytest.raises(MaskError, match="camera's resolution"):
        assign_levels([small, masks[1]], contribs, cams, means, quiet=True)
    for bad in (dict(lift="mesh"), dict(max_levels=9), dict(overlap_threshold=1.5), dict(bin_width=0)):
        with pytest.raises(ConfigError):
            assign_levels(masks, contribs, cams, means, LevelParams(**bad), quiet=True)
    out = assign_levels(masks, contribs, cams, means, quiet=True)
    with pytest.raises(ConfigError):
        out.diagnostics.pooled(1, 5)
