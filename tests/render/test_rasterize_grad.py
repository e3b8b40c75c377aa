"""Autograd through the torch rasterizer (checkpointed chunks) against finite differences."""

from __future__ import annotations

import torch

from lego.render.rasterize import rasterize
from lego.scene.gaussians import Gaussians

W = H = 16  # one tile: the tile binning cannot change under the finite-difference perturbations


def _scene():
    gen = torch.Generator().manual_seed(3)
    d = torch.float64
    means = torch.tensor([[0.02, -0.03, 2.0], [-0.04, 0.03, 2.3], [0.05, 0.05, 2.6]], dtype=d)
    quats = torch.randn(3, 4, generator=gen, dtype=d)
    scales = torch.tensor([[0.03, 0.05, 0.04], [0.06, 0.03, 0.05], [0.05, 0.05, 0.07]], dtype=d)
    opac = torch.tensor([0.6, 0.5, 0.7], dtype=d)
    sh = torch.randn(3, 4, 3, generator=gen, dtype=d) * 0.3
    vm = torch.eye(4, dtype=d)
    K = torch.tensor([[60.0, 0, 8.2], [0, 62.0, 7.9], [0, 0, 1]], dtype=d)
    return means, quats, scales, opac, sh, vm, K


def test_rgb_alpha_depth_gradients_match_finite_differences():
    means, quats, scales, opac, sh, vm, K = _scene()
    gen = torch.Generator().manual_seed(4)
    r_img = torch.rand(H, W, 3, generator=gen, dtype=torch.float64)
    r_a = torch.rand(H, W, generator=gen, dtype=torch.float64)
    r_d = torch.rand(H, W, generator=gen, dtype=torch.float64)
    bg = torch.tensor([0.2, 0.3, 0.4], dtype=torch.float64)

    def f(means, quats, scales, opac, sh):
        out = rasterize(Gaussians(means, quats, scales, opac, sh), vm, K, W, H, background=bg, chunk_elements=1024)
        return (out.image * r_img).sum(), (out.alpha * r_a).sum(), (out.depth * r_d).sum()

    inputs = tuple(t.clone().requires_grad_(True) for t in (means, quats, scales, opac, sh))
    alpha = rasterize(Gaussians(*(t.detach() for t in inputs)), vm, K, W, H).alpha
    assert alpha.max() > 0.5  # the Gaussians overlap and cover the tile
    assert torch.autograd.gradcheck(f, inputs, eps=1e-6, atol=1e-5, rtol=1e-4)


def test_feature_gradients_match_finite_differences():
    means, quats, scales, opac, sh, vm, K = _scene()
    g = Gaussians(means, quats, scales, opac, sh)
    feats = torch.randn(3, 5, dtype=torch.float64, requires_grad=True)
    r = torch.rand(H, W, 5, dtype=torch.float64)
    assert torch.autograd.gradcheck(
        lambda f: (rasterize(g, vm, K, W, H, colors=f).image * r).sum(), (feats,), eps=1e-6, atol=1e-6
    )


def test_gradients_reach_every_parameter_in_float32():
    means, quats, scales, opac, sh, vm, K = (t.float() for t in _scene())
    params = [t.clone().requires_grad_(True) for t in (means, quats, scales, opac, sh)]
    out = rasterize(Gaussians(*params), vm, K, W, H)
    out.image.sum().backward()
    for p in params:
        assert p.grad is not None and torch.isfinite(p.grad).all() and p.grad.abs().sum() > 0


def test_step_backward_in_closed_form_matches_autograd_through_the_step():
    # The compositing step's written-out backward against autograd through the very same forward, on
    # a segment with pixels that stop (transmittance below T_MIN), clamped alphas, cut alphas and
    # pixels that start stopped (T_in = 0, outside the image).
    from lego.render import torch_rasterizer as tr

    gen = torch.Generator().manual_seed(7)
    d, G, S = torch.float64, 3, 40
    lx, ly = 16 * torch.rand(G, S, generator=gen, dtype=d), 16 * torch.rand(G, S, generator=gen, dtype=d)
    a, c = 0.05 + 0.2 * torch.rand(G, S, generator=gen, dtype=d), 0.05 + 0.2 * torch.rand(G, S, generator=gen, dtype=d)
    b = 0.02 * torch.randn(G, S, generator=gen, dtype=d)
    log_o = torch.log(0.05 + 0.95 * torch.rand(G, S, generator=gen, dtype=d))
    log_o[:, :3] = 0.0  # opacity 1: alpha clamped at ALPHA_MAX near their centres
    psi = torch.stack([-0.5 * a, -0.5 * c, -b, a * lx + b * ly, c * ly + b * lx,
                       log_o - 0.5 * a * lx * lx - 0.5 * c * ly * ly - b * lx * ly], -1).requires_grad_(True)
    feats = torch.rand(G, S, 4, generator=gen, dtype=d).requires_grad_(True)
    T_in = 0.5 + 0.5 * torch.rand(G, 256, generator=gen, dtype=d)
    T_in[0, :10] = 0.0
    T_in = T_in.requires_grad_(True)
    phi = tr._pixel_features(d, torch.device("cpu"))
    r_T, r_S = torch.randn(G, 256, generator=gen, dtype=d), torch.randn(G, 256, 5, generator=gen, dtype=d)

    def loss(out):
        return (out[0] * r_T).sum() + (out[1] * r_S).sum()

    with torch.no_grad():
        T_out, _ = tr._step(phi, psi, feats, T_in, 0)
    assert (T_out[1:] < tr.T_MIN).any() and (T_out[1:] > tr.T_MIN).any()  # some pixels stop, some go on
    expected = torch.autograd.grad(loss(tr._step(phi, psi, feats, T_in, 0)), (psi, feats, T_in))
    got = torch.autograd.grad(loss(tr._StepFunction.apply(phi, psi, feats, T_in)), (psi, feats, T_in))
    for e, g in zip(expected, got):
        assert e.abs().max() > 0
        assert torch.allclose(g, e, rtol=1e-9, atol=1e-9 * float(e.abs().max()))
