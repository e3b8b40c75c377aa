"""Features gathered from top-K contributions (DESIGN.md decision 1) against a full rasterisation."""

from __future__ import annotations

import torch

from lego.render.contributions import Contributions, _gather_torch, gather_features
from lego.render.rasterize import rasterize
from lego.scene.cameras import look_at
from lego.scene.gaussians import Gaussians

W, H = 48, 40


def _scene(n=300, seed=0):
    gen = torch.Generator().manual_seed(seed)
    means = torch.rand(n, 3, generator=gen) * 1.6 - 0.8
    scales = torch.exp(torch.randn(n, 3, generator=gen) * 0.3) * 0.06
    quats = torch.randn(n, 4, generator=gen)
    opac = torch.rand(n, generator=gen) * 0.5 + 0.2
    g = Gaussians(means, quats / quats.norm(dim=-1, keepdim=True), scales, opac, torch.zeros(n, 1, 3))
    vm = look_at(torch.tensor([0.3, -3.0, 0.8]), torch.zeros(3))
    K = torch.tensor([[50.0, 0, W / 2], [0, 50.0, H / 2], [0, 0, 1]])
    return g, vm, K, torch.randn(n, 8, generator=gen)


def test_gathered_features_equal_full_rasterisation_when_k_covers_all():
    g, vm, K, feats = _scene()
    full = rasterize(g, vm, K, W, H, colors=feats).image  # [H, W, 8]
    c = rasterize(g, vm, K, W, H, top_k=256).contributions()
    assert torch.allclose(c.coverage, torch.ones(H, W), atol=1e-5)  # K covers every contributor
    got = gather_features(feats, c.ids.reshape(-1, 256), c.weights.reshape(-1, 256)).reshape(H, W, 8)
    assert torch.allclose(got, full, atol=1e-5)


def test_truncated_k_error_is_bounded_by_the_dropped_weight(capsys):
    g, vm, K, feats = _scene()
    full = rasterize(g, vm, K, W, H, colors=feats).image
    for k in (1, 4, 16):
        c: Contributions = rasterize(g, vm, K, W, H, top_k=k).contributions()
        got = gather_features(feats, c.ids.reshape(-1, k), c.weights.reshape(-1, k)).reshape(H, W, 8)
        err = (got - full).abs().amax(-1)  # [H, W]
        dropped = c.alpha - c.weights.sum(-1)  # weight of the contributors beyond the top K
        assert (err <= dropped * feats.abs().max() + 1e-5).all()
        with capsys.disabled():
            print(f"\n  K={k:2d}: coverage mean {c.coverage.mean():.4f}  min {c.coverage.min():.4f}; "
                  f"feature error mean {err.mean():.4f}  max {err.max():.4f}")
        if k == 1:
            assert err.max() > 1e-2 and c.coverage.min() < 0.9  # truncation is real and visible


def test_gather_is_differentiable_and_matches_the_rasteriser_gradient():
    g, vm, K, feats = _scene(n=120, seed=1)
    r = torch.randn(H, W, 8)
    f1 = feats.clone().requires_grad_(True)
    (rasterize(g, vm, K, W, H, colors=f1).image * r).sum().backward()
    c = rasterize(g, vm, K, W, H, top_k=128).contributions()
    f2 = feats.clone().requires_grad_(True)
    (gather_features(f2, c.ids.reshape(-1, 128), c.weights.reshape(-1, 128)).reshape(H, W, 8) * r).sum().backward()
    assert torch.allclose(f1.grad, f2.grad, atol=1e-4)


def test_compiled_gather_equals_the_torch_gather():
    # the CPU kernels (lego.kernels.gather_rows / scatter_rows) against the gather + einsum other
    # devices use, with absent contributors (-1), int32 and int64 ids, forward and gradient
    gen = torch.Generator().manual_seed(0)
    ids = torch.randint(-1, 30, (50, 6), generator=gen)
    weights = torch.rand(50, 6, generator=gen)
    grad = torch.randn(50, 5, generator=gen)
    for index in (ids, ids.int()):
        a = torch.randn(30, 5, generator=gen, requires_grad=True)
        b = a.detach().clone().requires_grad_(True)
        fa, fb = gather_features(a, index, weights), _gather_torch(b, index, weights)
        torch.testing.assert_close(fa, fb)
        fa.backward(grad)
        fb.backward(grad)
        torch.testing.assert_close(a.grad, b.grad)
