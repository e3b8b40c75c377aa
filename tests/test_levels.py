"""Level assignment (lego.levels) on a hand-built planar world.

The world is the plane z = 0 tiled by a grid of Gaussians; cameras look straight down, so each
pixel sees one known world point, its heaviest Gaussian is the nearest grid Gaussian and its depth is
the camera height. Objects are nested squares on the plane, so every scale is known in closed form.
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
import torch
from PIL import Image

from lego.errors import ConfigError, MaskError
from lego.levels import (
    LevelParams,
    assign_levels,
    covisibility,
    global_scale_thresholds,
    granularity_levels,
    lift_masks,
    local_peaks,
    mask_incidence,
    save_histogram_png,
    scale_levels,
)
from lego.masks.maskset import MaskSet
from lego.render.contributions import Contributions
from lego.scene.cameras import Cameras, look_at

SPACING = 0.04
EXTENT = 1.2
NX = int(round(2 * EXTENT / SPACING)) + 1


def plane_means() -> torch.Tensor:
    xs = -EXTENT + SPACING * np.arange(NX)
    gx, gy = np.meshgrid(xs, xs)  # id = iy * NX + ix
    return torch.tensor(np.stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)], 1), dtype=torch.float32)


def top_camera(cx: float, cy: float, height: float, half_width: float, res: int):
    viewmat = look_at(torch.tensor([cx, cy, height]), torch.tensor([cx, cy, 0.0]), torch.tensor([0.0, 1.0, 0.0]))
    f = (res / 2) / (half_width / height)
    K = torch.tensor([[f, 0, res / 2], [0, f, res / 2], [0, 0, 1]], dtype=torch.float32)
    return viewmat, K


def plane_view(viewmat: torch.Tensor, K: torch.Tensor, res: int):
    """World points [res, res, 2] on z = 0 and contributions (nearest Gaussian, weight 1)."""
    c2w = torch.linalg.inv(viewmat.double())
    v, u = np.mgrid[0:res, 0:res]
    Kd = K.double().numpy()
    d = np.stack([(u + 0.5 - Kd[0, 2]) / Kd[0, 0], (v + 0.5 - Kd[1, 2]) / Kd[1, 1], np.ones(u.shape)], -1)
    dw = d @ c2w[:3, :3].numpy().T
    C = c2w[:3, 3].numpy()
    t = -C[2] / dw[..., 2]  # ray parameter = camera depth (d has z = 1)
    X = C + t[..., None] * dw
    ix = np.clip(np.round((X[..., 0] + EXTENT) / SPACING), 0, NX - 1).astype(np.int64)
    iy = np.clip(np.round((X[..., 1] + EXTENT) / SPACING), 0, NX - 1).astype(np.int64)
    ids = torch.from_numpy((iy * NX + ix)[..., None].astype(np.int32))
    contrib = Contributions(ids, torch.ones(res, res, 1), torch.from_numpy(t).float(), torch.ones(res, res))
    return X[..., :2], contrib


def rect_mask(X: np.ndarray, x0, x1, y0, y1) -> np.ndarray:
    return (X[..., 0] >= x0) & (X[..., 0] < x1) & (X[..., 1] >= y0) & (X[..., 1] < y1)


# Object A (0.8 square) > part A1 (0.4) > subpart A11 (0.15); part A2 (0.25); object B (0.5) > part B1 (0.2)
RECTS = {
    "A": (-1.0, -0.2, -0.4, 0.4), "A1": (-0.95, -0.55, -0.35, 0.05), "A11": (-0.85, -0.7, -0.25, -0.1),
    "A2": (-0.5, -0.25, 0.05, 0.3), "B": (0.2, 0.7, -0.25, 0.25), "B1": (0.3, 0.5, -0.1, 0.1),
}


def square_scale(name: str) -> float:
    x0, x1, y0, y1 = RECTS[name]
    return 2 * np.sqrt(((x1 - x0) ** 2 + (y1 - y0) ** 2) / 12)


@pytest.fixture(scope="module")
def near_far():
    """A far view seeing everything (SAM tags A whole, A1 part, A11 subpart) and a near view over
    A1 (SAM tags A1 whole, A11 part): the view dependence of Fig. 2a."""
    res = 96
    far = top_camera(0.0, 0.0, 3.0, 1.5, res)
    near = top_camera(-0.75, -0.15, 1.0, 0.5, res)
    views = []
    for (vm, K), names, tags in (
        (far, ["A", "A1", "A11", "A2", "B", "B1"], [0, 1, 2, 1, 0, 1]),
        (near, ["A1", "A11"], [0, 1]),
    ):
        X, contrib = plane_view(vm, K, res)
        masks = MaskSet(np.stack([rect_mask(X, *RECTS[n]) for n in names]), np.array(tags), np.ones(len(names)))
        views.append((vm, K, names, masks, contrib))
    cams = Cameras(torch.stack([v[0] for v in views]), torch.stack([v[1] for v in views]),
                   torch.full((2,), res), torch.full((2,), res), ["far", "near"])
    return cams, [v[2] for v in views], [v[3] for v in views], [v[4] for v in views], plane_means()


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


def test_sparse_neighbours_equal_brute_force(near_far):
    cams, names, masks, contribs, means = near_far
    rng = np.random.default_rng(3)
    params = LevelParams(erosion_radius=0)
    hits, sup, pix = [], [], []
    for v in range(2):
        # give every pixel a second, random contributor so hits and support differ
        c = contribs[v]
        H, W = c.shape
        second = torch.from_numpy(rng.integers(0, means.shape[0], (H, W, 1)).astype(np.int32))
        w2 = torch.from_numpy(rng.choice([0.01, 0.2], (H, W, 1)).astype(np.float32))
        c2 = Contributions(torch.cat([c.ids, second], -1), torch.cat([c.weights * 0.7, w2], -1), c.depth, c.alpha)
        lf = lift_masks(masks[v], c2, cams.viewmats[v], cams.Ks[v], means, params)
        h, s = mask_incidence(lf.pixels, c2, means.shape[0], params.support_min_weight)
        hits.append(h)
        sup.append(s)
        pix.append((lf.pixels.toarray(), c2))
    overlap, nbrs = covisibility(sp.vstack(hits).tocsr(), sp.vstack(sup).tocsr(), 0.5)
    # brute force: Python sets per mask
    heavy, seen = [], []
    for P, c in pix:
        ids = c.ids.reshape(-1, c.top_k).numpy()
        w = c.weights.reshape(-1, c.top_k).numpy()
        for row in P:
            px = np.flatnonzero(row)
            heavy.append(ids[px, 0].tolist())
            seen.append({int(g) for p in px for g, x in zip(ids[p], w[p]) if x >= params.support_min_weight})
    T = len(heavy)
    ref = np.zeros((T, T))
    for a in range(T):
        for b in range(T):
            if a != b:
                cab = np.mean([g in seen[b] for g in heavy[a]])
                cba = np.mean([g in seen[a] for g in heavy[b]])
                ref[a, b] = max(cab, cba)
    np.testing.assert_allclose(overlap.toarray(), ref, atol=1e-12)
    assert (nbrs.toarray() == (ref >= 0.5)).all()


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
    th = global_scale_thresholds([s])
    np.testing.assert_allclose(np.log(th), [np.log(2.0), np.log(0.5)], atol=0.1)
    with pytest.raises(MaskError):
        scale_levels([ms], [np.ones(3)], [1.0])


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
