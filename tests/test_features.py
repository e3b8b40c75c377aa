"""The identity feature field (lego.features): loss terms on hand-made batches, gradient routing,
Adam, checkpoints and resumption, and training on a tiny two-object scene (with lego.segment)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from lego.config import FeatureConfig, TreeConfig
from lego.errors import ConfigError, RunDirError
from lego.features import (
    CHECKPOINT_FILE, check_against_rasterizer, init_state, load_checkpoint,
    render_sampled, sample_levels, save_checkpoint, train_features, training_step, view_levels,
)
from lego.feature_losses import feature_losses
from lego.indicator import PairBatch, ViewSupervision
from lego.masks.maskset import MaskSet
from lego.render.contributions import Contributions
from lego.scene.cameras import Cameras, look_at
from lego.scene.gaussians import Gaussians, rgb_to_sh_dc
from lego.segment import build_tree, segmentable_gaussians


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    """These tensors are tiny: one thread avoids OpenMP hand-off stalls on a shared 2-core machine."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def _batch(P, levels, pairs, same, weight):
    """A PairBatch built by hand."""
    i, j = zip(*pairs)
    return PairBatch.of_pairs(torch.arange(P), torch.tensor(levels), torch.tensor(i), torch.tensor(j),
                              torch.tensor(same, dtype=torch.bool), torch.tensor(weight, dtype=torch.float32))


def _rendered(*vectors):  # one level: [P, 1, d]
    return torch.tensor(vectors, dtype=torch.float32)[:, None, :]


# -- loss terms, values checked by hand ------------------------------------------------------------


def test_loss_terms_by_hand():
    # F0 = (1, 0); F1 = (1.2, 1.6) (length 2, cos(F0, F1) = 0.6); F2 = (-1, 0) (cos(F0, F2) = -1);
    # F3 = (0.8, 0.6) (cos(F1, F3) = 0.6 * 0.8 + 0.8 * 0.6 = 0.96).
    F = _rendered([1.0, 0.0], [1.2, 1.6], [-1.0, 0.0], [0.8, 0.6])
    batch = _batch(4, [1], [(0, 1), (0, 2), (1, 3)], [[True, False, False]], [[0.5, 0.25, 0.25]])
    prim = torch.tensor([[[3.0, 4.0]], [[0.0, 1.0]]])  # lengths 5 and 1
    out = feature_losses(F, batch, prim, FeatureConfig(w_pos=2.0, w_3d=0.5, w_2d=0.25))
    # contrast: positive -0.5 * 0.6, negative with cos -1 clamped to 0, negative 0.25 * 0.96
    assert out["contrast"].item() == pytest.approx(-0.3 + 0.0 + 0.24)
    # pos: only (0, 1): |(1, 0) - (1.2, 1.6)|^2 = 0.04 + 2.56 = 2.6, averaged over the 3 pairs
    assert out["pos"].item() == pytest.approx(2.6 / 3)
    # 2D norm: |1 - 1|, |1 - 2|, |1 - 1|, |1 - 1| -> 0.25 ; 3D norm: |1 - 5|, |1 - 1| -> 2
    assert out["norm2d"].item() == pytest.approx(0.25)
    assert out["norm3d"].item() == pytest.approx(2.0)
    assert out["total"].item() == pytest.approx(-0.06 + 2.0 * 2.6 / 3 + 0.5 * 2.0 + 0.25 * 0.25)


def test_zero_clamp_of_negative_pairs():
    F = _rendered([1.0, 0.0], [-0.6, 0.8], [0.6, 0.8]).requires_grad_(True)
    # pair (0, 1): negative with cos -0.6 (clamped: no loss, no gradient); (0, 2): negative, cos 0.6
    batch = _batch(3, [2], [(0, 1), (0, 2)], [[False, False]], [[0.5, 0.5]])
    out = feature_losses(F, batch, None, FeatureConfig(normalise=False))
    assert out["contrast"].item() == pytest.approx(0.5 * 0.6)
    out["contrast"].backward()
    assert F.grad[1].abs().max().item() == 0.0  # only in the clamped pair
    assert F.grad[2].abs().max().item() > 0.0
    # a positive pair with a negative cosine is NOT clamped: it still pulls
    G = _rendered([1.0, 0.0], [-0.6, 0.8])
    pos = feature_losses(G, _batch(2, [1], [(0, 1)], [[True]], [[1.0]]), None, FeatureConfig(normalise=False))
    assert pos["contrast"].item() == pytest.approx(0.6)


def test_ablation_switches():
    F = _rendered([1.0, 0.0], [0.0, 2.0], [0.6, 0.8])
    batch = _batch(3, [1], [(0, 1), (0, 2), (1, 2)], [[True, False, True]], [[0.8, 0.1, 0.1]])
    full = feature_losses(F, batch, None, FeatureConfig())
    # uniform 1/|B| instead of the area weights: (-0 + 0.6 - 0.8) / 3
    uniform = feature_losses(F, batch, None, FeatureConfig(reweight=False))
    assert uniform["contrast"].item() == pytest.approx((-0.0 + 0.6 - 0.8) / 3)
    assert full["contrast"].item() == pytest.approx(0.8 * -0.0 + 0.1 * 0.6 + 0.1 * -0.8)
    assert feature_losses(F, batch, None, FeatureConfig(pos_loss=False))["pos"].item() == 0.0
    plain = feature_losses(F, batch, torch.ones(2, 1, 2), FeatureConfig(normalise=False))
    assert plain["norm2d"].item() == 0.0 and plain["norm3d"].item() == 0.0
    assert full["norm2d"].item() == pytest.approx(1.0 / 3)


def test_pair_order_and_grouping_do_not_change_the_losses():
    F = _rendered([1.0, 0.0], [0.0, 2.0], [0.6, 0.8], [-0.8, 0.6])
    pairs, same, weight = [(0, 1), (0, 2), (1, 2), (2, 3)], [[True, False, True, False]], [[0.4, 0.1, 0.3, 0.2]]
    reference = _batch(4, [1], pairs, same, weight)
    # the same pairs shuffled, two with their ends swapped: of_pairs puts them back in (i, j) order
    order = [3, 1, 0, 2]
    shuffled = _batch(4, [1], [pairs[k][::-1] if k % 2 else pairs[k] for k in order],
                      [[same[0][k] for k in order]], [[weight[0][k] for k in order]])
    assert torch.equal(shuffled.i, reference.i) and torch.equal(shuffled.j, reference.j)
    # pairs 0 and 2 share a group (same I_k and w_k): supervision stored once per group
    grouped = PairBatch(torch.arange(4), torch.tensor([1]), reference.i, reference.j, torch.tensor([0, 1, 0, 2]),
                        torch.tensor([[True, False, False]]), torch.tensor([[0.35, 0.1, 0.2]]))
    assert torch.equal(grouped.same, torch.tensor([[True, False, True, False]]))
    per_pair = _batch(4, [1], pairs, grouped.same.tolist(), grouped.weight.tolist())
    for a, b in ((reference, shuffled), (grouped, per_pair)):
        Fa, Fb = F.clone().requires_grad_(True), F.clone().requires_grad_(True)
        la, lb = feature_losses(Fa, a, None, FeatureConfig()), feature_losses(Fb, b, None, FeatureConfig())
        la["total"].backward()
        lb["total"].backward()
        assert la["total"].item() == pytest.approx(lb["total"].item())
        torch.testing.assert_close(Fa.grad, Fb.grad)


def test_runs_of_known_sign_do_not_change_the_losses():
    # the same pairs as one mixed run, or as runs mixed / all-positive / all-negative (PairBatch.sets):
    # positive runs and levels take no cosines, negative levels no L_pos product; same values, gradients
    F = torch.randn(5, 2, 3, generator=torch.Generator().manual_seed(0))
    i, j = torch.tensor([0, 3, 0, 1, 2, 0, 1]), torch.tensor([4, 4, 1, 2, 3, 2, 4])  # each run sorted by i
    group = torch.tensor([0, 1, 2, 2, 3, 4, 4])
    weight = torch.tensor([[0.1, 0.2, 0.15, 0.1, 0.05], [0.3, 0.1, 0.1, 0.05, 0.1]])
    by_i = torch.argsort(i, stable=True)
    # groups 0 and 1 form the mixed run: mixed / negative levels, then positive / negative levels
    for first in ([[True, False], [False, False]], [[True, True], [False, False]]):
        same = torch.tensor([first[0] + [True, True, False], first[1] + [True, True, False]])  # [S, G]
        split = PairBatch(torch.arange(5), torch.tensor([1, 2]), i, j, group, same, weight, sets=(2, 3, 2))
        mixed = PairBatch(torch.arange(5), torch.tensor([1, 2]), i[by_i], j[by_i], group[by_i], same, weight)
        for config in (FeatureConfig(), FeatureConfig(reweight=False), FeatureConfig(pos_loss=False)):
            Fa, Fb = F.clone().requires_grad_(True), F.clone().requires_grad_(True)
            la, lb = feature_losses(Fa, split, None, config), feature_losses(Fb, mixed, None, config)
            la["total"].backward()
            lb["total"].backward()
            for term in ("contrast", "pos", "total"):
                assert la[term].item() == pytest.approx(lb[term].item(), abs=1e-6)
            torch.testing.assert_close(Fa.grad, Fb.grad)
    wrong = PairBatch(torch.arange(5), torch.tensor([1, 2]), i, j, group, same, weight, sets=(1, 4, 2))
    with pytest.raises(ConfigError, match="positive run"):
        feature_losses(F, wrong, None, FeatureConfig())
    swap = torch.tensor([0, 1, 4, 3, 2, 5, 6])  # the positive run out of order
    unsorted = PairBatch(torch.arange(5), torch.tensor([1, 2]), i[swap], j[swap], group[swap], same, weight,
                         sets=(2, 3, 2))
    with pytest.raises(ConfigError, match="sorted"):
        feature_losses(F, unsorted, None, FeatureConfig())


@pytest.mark.parametrize("change, message", [
    ({"lr": float("nan")}, "lr must be a finite number"),
    ({"w_pos": float("inf")}, "w_pos must be a finite number"),
    ({"w_3d": -1.0}, "w_3d must be >= 0"),
    ({"seed": -1}, "seed must be in"),
])
def test_config_refuses_values_that_would_fail_later(change, message):
    with pytest.raises(ConfigError, match=message):
        FeatureConfig(**change).validate()


def test_levels_are_averaged_and_each_level_uses_its_own_indicator():
    # two levels over the same pixels: level 1 says same, level 2 says different
    F = torch.tensor([[[1.0, 0.0], [1.0, 0.0]], [[0.6, 0.8], [0.0, 1.0]]])  # [P=2, S=2, d=2]
    batch = _batch(2, [1, 2], [(0, 1)], [[True], [False]], [[1.0], [1.0]])
    out = feature_losses(F, batch, None, FeatureConfig(normalise=False))
    assert out["contrast"].item() == pytest.approx((-0.6 + 0.0) / 2)
    assert out["pos"].item() == pytest.approx((0.16 + 0.64) / 2)


def test_malformed_batch_is_rejected():
    F = _rendered([1.0, 0.0], [0.0, 1.0])
    bad = _batch(2, [1], [(0, 5)], [[True]], [[1.0]])
    with pytest.raises(ConfigError, match="index"):
        feature_losses(F, bad, None, FeatureConfig())
    with pytest.raises(ConfigError, match="levels"):
        feature_losses(F, _batch(2, [1, 2], [(0, 1)], [[True]], [[1.0]]), None, FeatureConfig())
    stray = PairBatch(torch.arange(2), torch.tensor([1]), torch.tensor([0]), torch.tensor([1]), torch.tensor([3]),
                      torch.tensor([[True]]), torch.tensor([[1.0]]))
    with pytest.raises(ConfigError, match="groups"):
        feature_losses(F, stray, None, FeatureConfig())


def test_config_validation():
    with pytest.raises(ConfigError, match="lr"):
        FeatureConfig(lr=0.0).validate()
    with pytest.raises(ConfigError, match="levels in use"):
        init_state(10, 9, FeatureConfig())
    with pytest.raises(ConfigError, match="w_pos"):
        FeatureConfig(w_pos=-1.0).validate()
    with pytest.raises(ConfigError, match="inherit"):
        FeatureConfig(inherit="coarsest").validate()
    with pytest.raises(ConfigError, match="level_sampling"):
        FeatureConfig(level_sampling="some").validate()


# -- gathering, gradient routing, Adam -------------------------------------------------------------


def _contrib(ids, weights, H, W):
    ids = torch.tensor(ids, dtype=torch.int32).reshape(H, W, -1)
    weights = torch.tensor(weights, dtype=torch.float32).reshape(H, W, -1)
    return Contributions(ids, weights, torch.ones(H, W), weights.sum(-1))


def test_render_sampled_gathers_only_sampled_levels_and_contributors():
    # 1 x 3 image, K = 2; Gaussian 3 contributes nowhere, pixel 2 has no contributor
    c = _contrib([[0, 1], [2, -1], [-1, -1]], [[0.7, 0.3], [1.0, 0.0], [0.0, 0.0]], 1, 3)
    f = torch.arange(4 * 3 * 2, dtype=torch.float32).reshape(4, 3, 2)  # [N=4, L=3, d=2]
    rendered, leaf, rows, kept = render_sampled(f, c, torch.tensor([0, 1, 2]), torch.tensor([1, 3]))
    assert rows.tolist() == [0, 1, 2]
    assert kept.tolist() == pytest.approx([1.0, 1.0, 0.0])
    assert torch.allclose(rendered[0, 1], 0.7 * f[0, 2] + 0.3 * f[1, 2])
    assert torch.allclose(rendered[1, 0], f[2, 0])
    assert rendered[2].abs().max() == 0
    rendered.square().sum().backward()
    assert leaf.grad.shape == (3, 2, 2) and leaf.grad.abs().sum() > 0


def test_a_step_moves_only_the_sampled_levels_of_the_gathered_gaussians():
    H, W = 4, 4
    ids = [[p % 3, 3 + p % 2] for p in range(H * W)]  # Gaussians 0..4 contribute, 5 never
    c = _contrib(ids, [[0.6, 0.4]] * (H * W), H, W)
    config = FeatureConfig(n_levels=4, dim=3, levels_per_iter=2, pixels_per_iter=16)
    sup = label_supervision(np.stack([np.arange(16).reshape(4, 4) % 2] * 4))
    state = init_state(6, 4, config)
    before = state.features.clone()
    _, levels, _ = training_step(state, config, [c], [sup])
    moved = (state.features != before).any(dim=-1)  # [N, L]
    sampled = torch.zeros(4, dtype=torch.bool)
    sampled[levels - 1] = True
    assert moved[:5, sampled].all()
    assert not moved[:, ~sampled].any()
    assert not moved[5].any()
    assert (state.steps[:5][:, sampled] == 1).all() and state.steps[:, ~sampled].sum() == 0


def test_a_view_trains_only_the_levels_of_its_masks():
    # a 4 x 4 view with masks at levels 1 and 3 of 4: "own" draws those two, "all" any of the four
    H, W = 4, 4
    c = _contrib([[p % 3, 3] for p in range(H * W)], [[0.6, 0.4]] * (H * W), H, W)
    halves = np.arange(16).reshape(4, 4) % 2
    sup = label_supervision(np.stack([halves, np.full((4, 4), -1), np.arange(16).reshape(4, 4) // 8, np.full((4, 4), -1)]))
    assert sup.own_levels.tolist() == [1, 3]
    drawn = {}
    for sampling in ("own", "all"):
        config = FeatureConfig(n_levels=4, dim=3, levels_per_iter=2, pixels_per_iter=16, level_sampling=sampling)
        state = init_state(4, 4, config)
        drawn[sampling] = {int(k) for _ in range(20) for k in training_step(state, config, [c], [sup])[1]}
        assert (state.steps.sum(0) > 0).tolist() == [k in drawn[sampling] for k in (1, 2, 3, 4)]
    assert drawn == {"own": {1, 3}, "all": {1, 2, 3, 4}}
    # a view without masks draws from every level
    empty = ViewSupervision.build(MaskSet.empty(H, W), np.zeros(0, np.int64), 4)
    assert view_levels(empty, 4, FeatureConfig()).tolist() == [1, 2, 3, 4]


def test_adam_matches_torch_adam_when_every_entry_is_touched():
    # 1 x 2 image, both pixels see both Gaussians: with all levels sampled every entry is touched, so
    # the lazy and the dense update both equal torch.optim.Adam.
    c = _contrib([[0, 1], [1, 0]], [[0.7, 0.3], [0.6, 0.4]], 1, 2)
    sup = label_supervision(np.array([[[0, 1]], [[0, 1]]]))
    for sparse in (True, False):
        config = FeatureConfig(n_levels=2, dim=2, levels_per_iter=2, pixels_per_iter=2, lr=0.05,
                               sparse_adam=sparse, uniform_fraction=1.0)
        state = init_state(2, 2, config)
        ref = state.features.clone().requires_grad_(True)
        opt = torch.optim.Adam([ref], lr=0.05, betas=(0.9, 0.999), eps=1e-8)
        for _ in range(5):
            g = state.generator.get_state()
            _, levels, pixels = training_step(state, config, [c], [sup])
            replay = torch.Generator()
            replay.set_state(g)
            torch.randint(1, (1,), generator=replay)
            sample_levels(view_levels(sup, 2, config), 2, replay)
            px = sup.sample_pixels(2, replay, 1.0)
            batch = sup.batch(px, levels, replay)
            opt.zero_grad()
            rendered, leaf, rows, kept = render_sampled(ref, c, batch.pixels, batch.levels)
            feature_losses(rendered, batch, leaf, config, kept >= config.l2d_min_weight)["total"].backward()
            full = torch.zeros_like(ref)
            full[rows[:, None], (levels - 1)[None, :]] = leaf.grad
            ref.grad = full
            opt.step()
        assert torch.allclose(state.features, ref.detach(), atol=1e-5), f"sparse_adam={sparse}"


# -- checkpoints and resumption --------------------------------------------------------------------


def test_checkpoint_round_trip(tmp_path):
    state = init_state(5, 3, FeatureConfig(n_levels=3, dim=2))
    state.iteration = 7
    save_checkpoint(tmp_path / "c.pt", state)
    back = load_checkpoint(tmp_path / "c.pt")
    assert back.iteration == 7 and back.n_levels == 3
    assert torch.equal(back.features, state.features) and torch.equal(back.steps, state.steps)
    assert torch.equal(back.generator.get_state(), state.generator.get_state())
    (tmp_path / "bad.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(RunDirError, match="cannot read"):
        load_checkpoint(tmp_path / "bad.pt")


def test_resumed_training_equals_uninterrupted(tmp_path, tiny_scene):
    contribs, sups, N = tiny_scene["contributions"], tiny_scene["supervision"], tiny_scene["n"]
    config = FeatureConfig(iterations=12, pixels_per_iter=64, checkpoint_every=5)
    straight = train_features(contribs, sups, N, 2, config, quiet=True)
    train_features(contribs, sups, N, 2, FeatureConfig(iterations=5, pixels_per_iter=64, checkpoint_every=5),
                   run_dir=tmp_path, quiet=True)
    assert load_checkpoint(tmp_path / CHECKPOINT_FILE).iteration == 5
    resumed = train_features(contribs, sups, N, 2, config, run_dir=tmp_path, quiet=True)
    assert resumed.iteration == 12
    assert torch.equal(resumed.features, straight.features)
    with pytest.raises(RunDirError, match="lr"):
        train_features(contribs, sups, N, 2, FeatureConfig(iterations=20, lr=0.5), run_dir=tmp_path, quiet=True)


def test_prefetched_draws_give_the_sequential_result(tiny_scene):
    contribs, sups, N = tiny_scene["contributions"], tiny_scene["supervision"], tiny_scene["n"]
    config = FeatureConfig(iterations=9, pixels_per_iter=64)
    ahead = train_features(contribs, sups, N, 2, config, quiet=True, prefetch=True)
    inline = train_features(contribs, sups, N, 2, config, quiet=True, prefetch=False)
    assert torch.equal(ahead.features, inline.features)
    assert torch.equal(ahead.generator.get_state(), inline.generator.get_state())


def test_train_rejects_mismatched_inputs(tiny_scene):
    with pytest.raises(ConfigError, match="one supervision per view"):
        train_features(tiny_scene["contributions"], tiny_scene["supervision"][:1], tiny_scene["n"], 2, quiet=True)
    with pytest.raises(ConfigError, match="verify_every"):
        train_features(tiny_scene["contributions"], tiny_scene["supervision"], tiny_scene["n"], 2,
                       FeatureConfig(verify_every=1), quiet=True)


# -- a tiny scene: two objects of two parts each ---------------------------------------------------


def label_supervision(labels: np.ndarray) -> ViewSupervision:
    """The real dense-indicator supervision of a view whose masks are given as label maps
    ``[n_levels, H, W]`` (-1 = no mask): one mask per label of each level, graded at that level."""
    labels = np.asarray(labels)
    masks, levels = [], []
    for k, lab in enumerate(labels, start=1):
        for u in np.unique(lab[lab >= 0]):
            masks.append(lab == u)
            levels.append(k)
    ms = MaskSet(np.stack(masks), np.zeros(len(masks), np.int8), np.ones(len(masks), np.float32))
    return ViewSupervision.build(ms, np.array(levels), labels.shape[0])


def _box_gaussians(center, size, n, rng):
    """n Gaussians on the surface of an axis-aligned box."""
    pts = rng.uniform(-0.5, 0.5, size=(n, 3))
    face = rng.integers(0, 3, n)
    pts[np.arange(n), face] = np.sign(pts[np.arange(n), face] + 1e-9) * 0.5
    return np.asarray(center) + pts * np.asarray(size)


def make_tiny_scene(n_per_part: int = 60, size: int = 64, views: int = 4, seed: int = 0, scale: float = 0.12):
    """Two objects side by side (x = -/+0.6), each a lower and an upper box (its two parts)."""
    from lego.render.rasterize import render_contributions

    rng = np.random.default_rng(seed)
    parts = [((-0.6, 0, 0.2), (0.5, 0.5, 0.4)), ((-0.6, 0, 0.6), (0.3, 0.3, 0.4)),
             ((0.6, 0, 0.2), (0.5, 0.5, 0.4)), ((0.6, 0, 0.6), (0.3, 0.3, 0.4))]
    means = np.concatenate([_box_gaussians(c, s, n_per_part, rng) for c, s in parts]).astype(np.float32)
    part = np.repeat(np.arange(4), n_per_part)
    N = means.shape[0]
    colors = torch.tensor([[0.8, 0.2, 0.2], [0.9, 0.7, 0.1], [0.2, 0.3, 0.9], [0.1, 0.8, 0.4]])[part]
    g = Gaussians(torch.from_numpy(means), torch.tensor([[1.0, 0, 0, 0]]).repeat(N, 1),
                  torch.full((N, 3), scale), torch.full((N,), 0.9), rgb_to_sh_dc(colors)[:, None, :])
    eyes = [(3.0 * math.cos(a), 3.0 * math.sin(a), 1.5) for a in np.linspace(-1.2, 1.2, views) - math.pi / 2]
    viewmats = torch.stack([look_at(torch.tensor(e), torch.tensor([0.0, 0.0, 0.4])) for e in eyes])
    f = 1.2 * size
    Ks = torch.tensor([[f, 0, size / 2], [0, f, size / 2], [0, 0, 1]]).repeat(views, 1, 1)
    cams = Cameras(viewmats, Ks, torch.full((views,), size), torch.full((views,), size))
    contribs = render_contributions(g, cams, top_k=8, quiet=True)
    obj = part // 2
    sups = []
    for c in contribs:
        top = c.ids[..., 0].long()
        seen = top >= 0
        lab = [torch.where(seen, torch.from_numpy(o)[top.clamp_min(0)], -1) for o in (obj, part)]
        sups.append(label_supervision(torch.stack(lab).numpy()))
    return {"gaussians": g, "cameras": cams, "contributions": contribs, "supervision": sups, "n": N,
            "object": obj, "part": part}


@pytest.fixture(scope="module")
def tiny_scene():
    return make_tiny_scene()


def _majority_purity(labels: np.ndarray, truth: np.ndarray, mask: np.ndarray) -> tuple[int, float]:
    """Number of distinct predicted nodes covering the truth classes 1:1, and the mean purity."""
    best = {}
    for t in np.unique(truth[mask]):
        vals, counts = np.unique(labels[mask & (truth == t)], return_counts=True)
        best[t] = (vals[np.argmax(counts)], counts.max() / counts.sum())
    return len({b[0] for b in best.values()}), float(np.mean([b[1] for b in best.values()]))


def test_training_separates_objects_at_level_1_and_parts_at_level_2(tiny_scene):
    config = FeatureConfig(iterations=500, pixels_per_iter=150)
    state = train_features(tiny_scene["contributions"], tiny_scene["supervision"], tiny_scene["n"], 2, config,
                           quiet=True)
    assert state.last["contrast"] < 0
    include = segmentable_gaussians(tiny_scene["gaussians"].opacities.numpy(), tiny_scene["contributions"])
    # a few dozen Gaussians per part: HDBSCAN's density smoothing sized for them
    tree = build_tree(state.features, max_level=2, include=include, config=TreeConfig(min_samples=5), quiet=True)
    assert len(tree.at_level(1)) == 2 and len(tree.at_level(2)) == 4
    for level in (1, 2):  # each level partitions the clustered Gaussians
        members = np.concatenate([n.gaussians for n in tree.at_level(level)])
        assert np.array_equal(np.sort(members), np.flatnonzero(include))
    distinct, purity = _majority_purity(tree.labels(1), tiny_scene["object"], include)
    assert distinct == 2 and purity > 0.95
    distinct, purity = _majority_purity(tree.labels(2), tiny_scene["part"], include)
    assert distinct == 4 and purity > 0.9


def test_gathered_features_equal_full_rasterisation(tiny_scene):
    g, cams, contribs = tiny_scene["gaussians"], tiny_scene["cameras"], tiny_scene["contributions"]
    values = torch.randn(tiny_scene["n"], 5, generator=torch.Generator().manual_seed(1))
    H, W = contribs[0].shape
    pixels = torch.arange(H * W)
    check = check_against_rasterizer(values, g, cams, 0, contribs[0], pixels)
    # the error is bounded by the dropped weight (1 - coverage) times the largest feature magnitude
    covered = contribs[0].coverage.reshape(-1)
    bound = float(((contribs[0].alpha.reshape(-1) * (1 - covered)).max()) * values.abs().max()) + 1e-5
    assert check["max_abs_error"] <= bound
    # with K large enough to hold every contributor, the two agree to float precision
    from lego.render.rasterize import render_contributions

    full = render_contributions(g, cams, top_k=64, views=[0], quiet=True)[0]
    assert float(full.coverage.min()) > 0.9999
    assert check_against_rasterizer(values, g, cams, 0, full, pixels)["max_abs_error"] < 1e-4


def test_verify_option_records_checks(tiny_scene):
    state = train_features(tiny_scene["contributions"], tiny_scene["supervision"], tiny_scene["n"], 2,
                           FeatureConfig(iterations=4, pixels_per_iter=32, verify_every=2),
                           gaussians=tiny_scene["gaussians"], cameras=tiny_scene["cameras"], quiet=True)
    assert [c["iteration"] for c in state.checks] == [2, 4]
    assert all(c["mean_coverage"] > 0.5 for c in state.checks)


@pytest.mark.slow
def test_training_on_the_smallest_synthetic_scene(tmp_path):
    """The synthetic world's `tiny` preset end to end (levels, indicator, features, tree): its objects
    are found at level 1 and most of their parts at level 2 (3D mIoU against the ground truth)."""
    from lego.eval.segments import load_segment_inputs, match_clusters, run_segmentation, score_tree
    from lego.synthetic import synthesize

    synthesize(tmp_path / "scene", "tiny", 0, quiet=True, sam_profile="mild", encoder_profile="mild")  # figures measured at mild
    inputs = load_segment_inputs(tmp_path / "scene")
    run = run_segmentation(inputs, FeatureConfig(iterations=2000))
    metrics = score_tree(run.tree, inputs.truth, run.include, inputs.contributions)
    # measured 0.894: table 0.91, pitcher 0.98, mug 0.94, and the flowerpot 0.74, whose
    # bouquet splits from its pot at level 1 (the level stage grades 6 of the bouquet's 8 masks at 1);
    # an object merged into another or left in the root would score under 0.5
    assert metrics.levels[0].miou3d_clustered > 0.85
    _, per_object = match_clusters(run.tree.labels(1)[run.include], inputs.truth.gaussians_at(1)[run.include])
    assert len(per_object) == 4 and min(per_object.values()) > 0.6
    # measured 0.82 over the depth-2 cells at 48 px; the objects left unsplit would score 0.24
    assert metrics.levels[1].miou3d_clustered > 0.5
