"""The torch rasterizer against hand-computed cases and a naive per-Gaussian loop."""

from __future__ import annotations

import math

import pytest
import torch

from lego.errors import ConfigError, DependencyError
from lego.render import torch_rasterizer as tr
from lego.render.rasterize import RenderOutput, rasterize, render_contributions, resolve_backend
from lego.scene.cameras import Cameras, look_at
from lego.scene.gaussians import Gaussians, quat_to_rotmat, rgb_to_sh_dc
from render_oracle import dense_composite

F = 100.0  # focal length of the test camera (pixels)


def make(means, scales, opacities, rgb, quats=None, dtype=torch.float32) -> Gaussians:
    means = torch.tensor(means, dtype=dtype)
    n = len(means)
    scales = torch.tensor(scales, dtype=dtype)
    if scales.ndim == 1:
        scales = scales[:, None].expand(n, 3).clone()
    q = torch.tensor(quats, dtype=dtype) if quats is not None else torch.tensor([[1.0, 0, 0, 0]] * n, dtype=dtype)
    sh = rgb_to_sh_dc(torch.tensor(rgb, dtype=dtype))[:, None, :]
    return Gaussians(means, q, scales, torch.tensor(opacities, dtype=dtype), sh)


def camera(width=32, height=32, cx=None, cy=None):
    K = torch.tensor([[F, 0, width / 2 if cx is None else cx], [0, F, height / 2 if cy is None else cy], [0, 0, 1]])
    return torch.eye(4), K


def test_one_gaussian_matches_hand_computation():
    # On the optical axis at z=2 with isotropic scale 0.1: the 2D covariance is (F*0.1/2)^2 + 0.3.
    g = make([[0.0, 0.0, 2.0]], [0.1], [0.8], [[1.0, 0.5, 0.25]])
    vm, K = camera()
    out = rasterize(g, vm, K, 32, 32, top_k=3)
    var = (F * 0.1 / 2) ** 2 + 0.3
    for (i, j) in [(16, 16), (16, 20), (10, 13), (0, 0)]:
        dx, dy = j + 0.5 - 16.0, i + 0.5 - 16.0
        alpha = 0.8 * math.exp(-0.5 * (dx * dx + dy * dy) / var)
        if alpha < 1 / 255:  # (0, 0): too faint, skipped
            assert out.alpha[i, j].item() == 0.0 and out.ids[i, j, 0].item() == -1
            continue
        assert out.alpha[i, j].item() == pytest.approx(alpha, rel=1e-4)
        assert out.image[i, j].tolist() == pytest.approx([alpha, 0.5 * alpha, 0.25 * alpha], rel=1e-4)
        assert out.depth[i, j].item() == pytest.approx(2.0, rel=1e-5)
        assert out.ids[i, j].tolist() == [0, -1, -1]
        assert out.weights[i, j].tolist() == pytest.approx([alpha, 0.0, 0.0], rel=1e-4)
    assert out.ids.dtype == torch.int32 and out.weights.dtype == torch.float32


def test_pixel_centres_are_at_half_integers():
    # A Gaussian projecting exactly onto the centre of pixel (10, 12) renders a symmetric blob there.
    vm, K = camera(cx=12.5, cy=10.5)
    g = make([[0.0, 0.0, 3.0]], [0.05], [0.9], [[1.0, 1.0, 1.0]])
    a = rasterize(g, vm, K, 32, 32).alpha
    assert torch.argmax(a).item() == 10 * 32 + 12
    assert a[10, 11].item() == pytest.approx(a[10, 13].item(), rel=1e-5)
    assert a[9, 12].item() == pytest.approx(a[11, 12].item(), rel=1e-5)


def test_two_overlapping_gaussians_composite_front_to_back():
    g = make([[0.0, 0.0, 2.0], [0.0, 0.0, 4.0]], [0.1, 0.2], [0.6, 0.7], [[1.0, 0, 0], [0, 0, 1.0]])
    vm, K = camera()
    bg = torch.tensor([0.0, 1.0, 0.0])
    out = rasterize(g, vm, K, 32, 32, background=bg, top_k=2)
    d2 = 0.5**2 + 0.5**2  # pixel (16, 16) is half a pixel from the projected centre in x and y
    a1 = 0.6 * math.exp(-0.5 * d2 / ((F * 0.1 / 2) ** 2 + 0.3))
    a2 = 0.7 * math.exp(-0.5 * d2 / ((F * 0.2 / 4) ** 2 + 0.3))
    w1, w2 = a1, (1 - a1) * a2
    T = (1 - a1) * (1 - a2)
    assert out.image[16, 16].tolist() == pytest.approx([w1, T, w2], rel=1e-4)
    assert out.alpha[16, 16].item() == pytest.approx(1 - T, rel=1e-5)
    assert out.depth[16, 16].item() == pytest.approx((2 * w1 + 4 * w2) / (w1 + w2), rel=1e-5)
    heavy = [0, 1] if w1 >= w2 else [1, 0]
    assert out.ids[16, 16].tolist() == heavy
    assert out.weights[16, 16].tolist() == pytest.approx(sorted([w1, w2], reverse=True), rel=1e-4)


def test_occlusion_follows_depth_not_input_order():
    red_front = make([[0.0, 0.0, 2.0], [0.0, 0.0, 3.0]], [0.2, 0.3], [0.99, 0.99], [[1.0, 0, 0], [0, 0, 1.0]])
    swapped = make([[0.0, 0.0, 3.0], [0.0, 0.0, 2.0]], [0.3, 0.2], [0.99, 0.99], [[0, 0, 1.0], [1.0, 0, 0]])
    vm, K = camera()
    a = rasterize(red_front, vm, K, 32, 32, top_k=2)
    b = rasterize(swapped, vm, K, 32, 32, top_k=2)
    assert torch.allclose(a.image, b.image, atol=1e-6)
    assert a.image[16, 16, 0] > 0.95 and a.image[16, 16, 2] < 0.05  # the near red one hides the blue one
    assert a.ids[16, 16, 0].item() == 0 and b.ids[16, 16, 0].item() == 1
    # Move the blue one in front: it now wins.
    blue_front = make([[0.0, 0.0, 2.0], [0.0, 0.0, 1.5]], [0.2, 0.15], [0.99, 0.99], [[1.0, 0, 0], [0, 0, 1.0]])
    c = rasterize(blue_front, vm, K, 32, 32)
    assert c.image[16, 16, 2] > 0.95 and c.image[16, 16, 0] < 0.05


@pytest.mark.parametrize("z", [-2.0, 0.005])
def test_gaussian_behind_the_camera_or_the_near_plane_is_culled(z):
    g = make([[0.0, 0.0, z], [0.3, 0.0, 2.0]], [0.1, 0.01], [0.9, 0.9], [[1.0, 1, 1], [1.0, 1, 1]])
    vm, K = camera()
    out = rasterize(g, vm, K, 32, 32, top_k=2)
    assert out.alpha[16, 16].item() == 0.0 and out.depth[16, 16].item() == 0.0
    assert out.ids[16, 16].tolist() == [-1, -1]
    assert not (out.ids == 0).any()
    assert (out.ids == 1).any()  # the visible one still renders


def test_alpha_clamp_skip_threshold_and_transmittance_stop():
    vm, K = camera()
    # Five identical opaque Gaussians stacked on the axis: alpha is clamped to 0.99 -> T 0.01, 1e-4 ...
    # with opacity 0.95 at a pixel centre alpha a < 0.95; T after k is (1-a)^k; the first Gaussian that
    # would take T below 1e-4 and all behind it add nothing.
    zs = [2.0, 2.1, 2.2, 2.3, 2.4]
    g = make([[0.0, 0.0, z] for z in zs], [0.3] * 5, [0.95] * 5, [[1.0, 1, 1]] * 5)
    out = rasterize(g, vm, K, 32, 32, top_k=5)
    alphas = [0.95 * math.exp(-0.5 * 0.5 / ((F * 0.3 / z) ** 2 + 0.3)) for z in zs]
    T, expected = 1.0, []
    for a in alphas:
        if T * (1 - a) < 1e-4:
            break
        expected.append(a * T)
        T *= 1 - a
    assert len(expected) == 3
    assert (out.ids[16, 16] >= 0).sum().item() == 3
    assert out.weights[16, 16, :3].tolist() == pytest.approx(sorted(expected, reverse=True), rel=1e-4)
    assert out.alpha[16, 16].item() == pytest.approx(1 - T, abs=1e-6)
    # Clamp: a fully opaque Gaussian gives alpha 0.99 at its centre pixel.
    one = make([[0.0, 0.0, 2.0]], [1.0], [1.0], [[1.0, 1, 1]])
    assert rasterize(one, vm, K, 32, 32).alpha[16, 16].item() == pytest.approx(0.99, abs=1e-4)
    # Skip: alpha below 1/255 adds nothing.
    faint = make([[0.0, 0.0, 2.0]], [0.3], [0.003], [[1.0, 1, 1]])
    assert rasterize(faint, vm, K, 32, 32).alpha.max().item() == 0.0


def test_features_use_the_same_weights_as_colours():
    torch.manual_seed(0)
    g = make([[0.0, 0.0, 2.0], [0.05, 0.02, 2.5]], [0.1, 0.15], [0.7, 0.8], [[0.2, 0.4, 0.6], [0.9, 0.1, 0.3]])
    vm, K = camera()
    feats = torch.randn(2, 5)
    rgb = rasterize(g, vm, K, 32, 32, top_k=2)
    f = rasterize(g, vm, K, 32, 32, colors=feats, top_k=2)
    assert f.image.shape == (32, 32, 5)
    full = torch.zeros(32, 32, 5)
    for k in range(2):
        ids = rgb.ids[..., k].long()
        full += torch.where(ids[..., None] >= 0, rgb.weights[..., k : k + 1] * feats[ids.clamp_min(0)], 0.0)
    assert torch.allclose(f.image, full, atol=1e-5)
    assert torch.equal(f.alpha, rgb.alpha)


def test_sh_view_dependence_is_evaluated_from_the_camera_centre():
    # A degree-1 field whose colour depends on the viewing direction's z component (coefficient 2).
    sh = torch.zeros(1, 4, 3)
    sh[0, 2, :] = 1.0
    g = Gaussians(torch.tensor([[0.0, 0.0, 0.0]]), torch.tensor([[1.0, 0, 0, 0]]), torch.full((1, 3), 0.2),
                  torch.tensor([0.99]), sh)
    K = torch.tensor([[F, 0, 16], [0, F, 16], [0, 0, 1]])
    from_below = rasterize(g, look_at(torch.tensor([0.0, -0.1, -3.0]), torch.zeros(3)), K, 32, 32, background=torch.zeros(3))
    from_above = rasterize(g, look_at(torch.tensor([0.0, -0.1, 3.0]), torch.zeros(3)), K, 32, 32)
    c1 = 0.4886025119029199
    # Looking up from below the direction camera->mean has z ~ +1: colour 0.5 + c1; from above 0.5 - c1.
    a = from_below.alpha[16, 16].item()
    assert from_below.image[16, 16, 0].item() == pytest.approx(a * (0.5 + c1 * 3.0 / math.hypot(3.0, 0.1)), rel=1e-3)
    assert from_above.image[16, 16, 0].item() == pytest.approx(a * (0.5 - c1 * 3.0 / math.hypot(3.0, 0.1)), rel=1e-3)
    d0 = rasterize(g, look_at(torch.tensor([0.0, -0.1, 3.0]), torch.zeros(3)), K, 32, 32, sh_degree=0)
    assert d0.image[16, 16, 0].item() == pytest.approx(a * 0.5, rel=1e-3)


def _random_scene(n=60, seed=0, dtype=torch.float64):
    gen = torch.Generator().manual_seed(seed)
    means = torch.rand(n, 3, generator=gen, dtype=dtype) * torch.tensor([2.0, 1.6, 2.0], dtype=dtype) - torch.tensor([1.0, 0.8, -2.0], dtype=dtype)
    scales = torch.exp(torch.randn(n, 3, generator=gen, dtype=dtype) * 0.5) * 0.08
    quats = torch.randn(n, 4, generator=gen, dtype=dtype)
    opac = torch.rand(n, generator=gen, dtype=dtype) * 0.9 + 0.05
    sh = torch.randn(n, 4, 3, generator=gen, dtype=dtype) * 0.5
    return Gaussians(means, quats / quats.norm(dim=-1, keepdim=True), scales, opac, sh)


@pytest.mark.parametrize("chunk_elements,segment", [(tr.DEFAULT_CHUNK_ELEMENTS, tr.DEFAULT_SEGMENT), (2048, 3)])
def test_tiled_compositing_equals_a_naive_loop(chunk_elements, segment):
    """Random anisotropic scene, image size not a multiple of 16, off-centre principal point; the small
    chunk/segment case forces many groups, many depth segments and tiles leaving their group early."""
    g = _random_scene()
    W, H = 45, 37
    K = torch.tensor([[40.0, 0, 20.0], [0, 42.0, 19.0], [0, 0, 1]], dtype=torch.float64)
    vm = torch.eye(4, dtype=torch.float64)
    proj = tr.project_gaussians(g.means, g.quats, g.scales, vm, K, W, H)
    colors = torch.randn(len(proj.ids), 4, dtype=torch.float64)
    opac = g.opacities[proj.ids]
    top_k = 6
    comp = tr.composite(proj, tr.bin_tiles(proj, W, H), opac, colors, W, H, top_k=top_k,
                        chunk_elements=chunk_elements, segment=segment)
    color, weight, depth, per_pixel = dense_composite(proj, opac, colors, W, H)
    assert len(proj.ids) > 30 and weight.max() > 0.99  # the scene is dense enough to saturate pixels
    assert torch.allclose(comp.color, color, atol=1e-9)
    assert torch.allclose(comp.weight, weight, atol=1e-9)
    assert torch.allclose(comp.depth_sum, depth, atol=1e-9)
    for i in range(H):
        for j in range(W):
            best = sorted(per_pixel[i][j].items(), key=lambda kv: -kv[1])[:top_k]
            got = [(int(k), float(w)) for k, w in zip(comp.top_ids[i, j], comp.top_weights[i, j]) if k >= 0]
            assert [k for k, _ in got] == [k for k, _ in best]
            assert [w for _, w in got] == pytest.approx([w for _, w in best], abs=1e-12)


def test_projection_matches_monte_carlo_covariance():
    """EWA's linearised 2D covariance agrees with the covariance of projected samples (+ the low-pass)."""
    gen = torch.Generator().manual_seed(1)
    means = torch.tensor([[0.3, -0.2, 5.0]], dtype=torch.float64)
    quats = torch.tensor([[0.8, 0.3, -0.4, 0.33]], dtype=torch.float64)
    scales = torch.tensor([[0.05, 0.02, 0.08]], dtype=torch.float64)
    K = torch.tensor([[300.0, 0, 64], [0, 320.0, 60], [0, 0, 1]], dtype=torch.float64)
    vm = look_at(torch.tensor([0.5, -4.0, 2.0]), torch.tensor([0.3, -0.2, 5.0])).double()
    proj = tr.project_gaussians(means, quats, scales, vm, K, 128, 120)
    Rq = quat_to_rotmat(quats)[0]
    pts = means + (torch.randn(400_000, 3, generator=gen, dtype=torch.float64) * scales) @ Rq.T
    cam = pts @ vm[:3, :3].T + vm[:3, 3]
    uv = torch.stack([300.0 * cam[:, 0] / cam[:, 2] + 64, 320.0 * cam[:, 1] / cam[:, 2] + 60], -1)
    cov = torch.cov(uv.T) + 0.3 * torch.eye(2, dtype=torch.float64)
    a, b, c = proj.conics[0].tolist()
    conic_inv = torch.linalg.inv(torch.tensor([[a, b], [b, c]], dtype=torch.float64))
    assert torch.allclose(conic_inv, cov, rtol=0.02, atol=0.02)
    assert torch.allclose(proj.means2d[0], uv.mean(0), atol=0.02)
    lam = torch.linalg.eigvalsh(conic_inv).max()
    assert proj.radii[0].item() == math.ceil(3 * math.sqrt(lam.item()))


def test_render_contributions_all_views_and_validation():
    g = make([[0.0, 0.0, 0.0], [0.2, 0.1, 0.1]], [0.1, 0.1], [0.7, 0.8], [[1.0, 0, 0], [0, 1.0, 0]])
    eyes = [torch.tensor([0.0, -3.0, 0.5]), torch.tensor([3.0, 0.0, 0.5]), torch.tensor([0.0, 0.0, 3.0])]
    vms = torch.stack([look_at(e, torch.zeros(3)) for e in eyes])
    Ks = torch.tensor([[F, 0, 20], [0, F, 12], [0, 0, 1]]).expand(3, 3, 3).clone()
    cams = Cameras(vms, Ks, torch.tensor([40, 40, 40]), torch.tensor([24, 24, 24]))
    contribs = render_contributions(g, cams, top_k=4, quiet=True)
    assert len(contribs) == 3
    for v, c in enumerate(contribs):
        assert c.ids.shape == (24, 40, 4) and c.ids.dtype == torch.int32 and c.weights.dtype == torch.float32
        ref = rasterize(g, vms[v], Ks[v], 40, 24, top_k=4)
        assert torch.equal(c.ids, ref.ids) and torch.allclose(c.weights, ref.weights)
        assert torch.allclose(c.alpha, ref.alpha) and torch.allclose(c.depth, ref.depth)
        assert torch.allclose(c.coverage, torch.ones(24, 40), atol=1e-5)  # K=4 covers both Gaussians
        assert set(c.visible_gaussians().tolist()) == {0, 1}
    assert len(render_contributions(g, cams, top_k=2, views=[2], quiet=True)) == 1
    with pytest.raises(ConfigError, match="out of range"):
        render_contributions(g, cams, views=[3], quiet=True)
    with pytest.raises(ConfigError, match="no contributions"):
        rasterize(g, vms[0], Ks[0], 40, 24).contributions()


def test_rasterize_rejects_bad_input_and_backends():
    g = make([[0.0, 0.0, 2.0]], [0.1], [0.8], [[1.0, 0.5, 0.25]])
    vm, K = camera()
    with pytest.raises(ConfigError, match="viewmat"):
        rasterize(g, vm[:3], K, 32, 32)
    with pytest.raises(ConfigError, match="width"):
        rasterize(g, vm, K, 0, 32)
    with pytest.raises(ConfigError, match="colors"):
        rasterize(g, vm, K, 32, 32, colors=torch.zeros(2, 3))
    with pytest.raises(ConfigError, match="background"):
        rasterize(g, vm, K, 32, 32, background=torch.zeros(4))
    with pytest.raises(ConfigError, match="sh_degree"):
        rasterize(g, vm, K, 32, 32, sh_degree=2)
    with pytest.raises(ConfigError, match="backend"):
        rasterize(g, vm, K, 32, 32, backend="vulkan")
    assert resolve_backend("auto", torch.device("cpu")) == "torch"
    with pytest.raises(DependencyError, match="CUDA"):
        rasterize(g, vm, K, 32, 32, backend="gsplat")
    assert isinstance(rasterize(g, vm, K, 32, 32), RenderOutput)


def test_empty_view_renders_background():
    g = make([[0.0, 0.0, -5.0]], [0.1], [0.8], [[1.0, 0.5, 0.25]])
    vm, K = camera()
    out = rasterize(g, vm, K, 20, 10, background=torch.tensor([0.1, 0.2, 0.3]), top_k=2)
    assert torch.allclose(out.image, torch.tensor([0.1, 0.2, 0.3]).expand(10, 20, 3))
    assert (out.ids == -1).all() and out.alpha.abs().max() == 0


def test_opacity_bounded_extent_drops_pairs_and_changes_nothing():
    """Given the opacities, the projection's radius stops where alpha falls to 1/255 and Gaussians below
    1/255 go: fewer (Gaussian, tile) pairs, the same image, alpha, depth, top-K and gradients."""
    g = _random_scene()
    gen = torch.Generator().manual_seed(5)
    opac = torch.cat([torch.tensor([0.002, 0.003], dtype=torch.float64),
                      0.004 + 0.3 * torch.rand(len(g) - 2, generator=gen, dtype=torch.float64)])
    W, H = 45, 37
    K = torch.tensor([[40.0, 0, 20.0], [0, 42.0, 19.0], [0, 0, 1]], dtype=torch.float64)
    vm = torch.eye(4, dtype=torch.float64)
    colors = torch.randn(len(g), 4, dtype=torch.float64)

    def render(tight: bool):
        means, o, c = (t.clone().requires_grad_(True) for t in (g.means, opac, colors))
        proj = tr.project_gaussians(means, g.quats, g.scales, vm, K, W, H, opacities=o if tight else None)
        binning = tr.bin_tiles(proj, W, H)
        comp = tr.composite(proj, binning, o[proj.ids], c[proj.ids], W, H, top_k=4, chunk_elements=2048, segment=3)
        (comp.color.sum() + comp.weight.sum() + comp.depth_sum.sum()).backward()
        top = torch.where(comp.top_ids >= 0, proj.ids[comp.top_ids.clamp_min(0)], -1)
        return len(binning.gauss), comp, top, (means.grad, o.grad, c.grad), proj

    pairs, comp, top, grads, proj = render(False)
    pairs_t, comp_t, top_t, grads_t, proj_t = render(True)
    assert pairs_t < 0.9 * pairs and not {0, 1} & set(proj_t.ids.tolist()) and {0, 1} <= set(proj.ids.tolist())
    for a, b in ((comp.color, comp_t.color), (comp.weight, comp_t.weight), (comp.depth_sum, comp_t.depth_sum),
                 (comp.top_weights, comp_t.top_weights), *zip(grads, grads_t)):
        assert torch.allclose(a, b, atol=1e-12)
    assert torch.equal(top, top_t)
