"""The gsplat backend against the torch reference (skipped without gsplat / CUDA).

gsplat is never imported at module level: on a machine without CUDA its import may start a JIT
compile of its kernels. Its pure-torch projection (`gsplat.cuda._torch_impl`) is probed in a
subprocess first, and only used when it imports there without CUDA.
"""

from __future__ import annotations

import importlib
import importlib.util
import os
import subprocess
import sys

import pytest
import torch

from lego.render import torch_rasterizer as tr
from lego.render.gsplat_backend import gsplat_available
from lego.render.rasterize import rasterize
from lego.scene.cameras import look_at
from lego.scene.gaussians import Gaussians


def _scene(n=200, device="cpu"):
    gen = torch.Generator().manual_seed(0)
    means = torch.rand(n, 3, generator=gen) * 2 - 1
    q = torch.randn(n, 4, generator=gen)
    g = Gaussians(means, q / q.norm(dim=-1, keepdim=True), torch.exp(torch.randn(n, 3, generator=gen) * 0.3) * 0.05,
                  torch.rand(n, generator=gen) * 0.8 + 0.1, torch.randn(n, 4, 3, generator=gen) * 0.3)
    vm = look_at(torch.tensor([0.3, -3.0, 1.0]), torch.zeros(3))
    K = torch.tensor([[120.0, 0, 64], [0, 120.0, 48], [0, 0, 1]])
    return g.to(device), vm.to(device), K.to(device)


def _gsplat_torch_impl():
    if importlib.util.find_spec("gsplat") is None:
        pytest.skip("gsplat is not installed")
    env = {**os.environ, "CUDA_VISIBLE_DEVICES": ""}
    try:
        probe = subprocess.run([sys.executable, "-c", "import gsplat.cuda._torch_impl"], env=env,
                               capture_output=True, text=True, timeout=120)
    except subprocess.TimeoutExpired:
        pytest.skip("importing gsplat.cuda._torch_impl did not finish in 120 s (it tried to compile CUDA)")
    if probe.returncode != 0:
        pytest.skip(f"gsplat.cuda._torch_impl does not import without CUDA: {probe.stderr.strip()[-300:]}")
    return importlib.import_module("gsplat.cuda._torch_impl")


def test_projection_matches_gsplat_torch_reference():
    impl = _gsplat_torch_impl()
    project = getattr(impl, "_fully_fused_projection", None)
    covar = getattr(impl, "_quat_scale_to_covar_preci", None)
    if project is None or covar is None:
        pytest.skip("this gsplat version has no _fully_fused_projection / _quat_scale_to_covar_preci")
    g, vm, K = _scene()
    covars, _ = covar(g.quats, g.scales, compute_covar=True, compute_preci=False, triu=False)
    radii, means2d, depths, conics, _ = project(g.means, covars, vm[None], K[None], 128, 96, eps2d=0.3,
                                               near_plane=0.01)
    ours = tr.project_gaussians(g.means, g.quats, g.scales, vm, K, 128, 96)
    ids = ours.ids
    assert torch.allclose(means2d[0, ids], ours.means2d, atol=1e-3)
    assert torch.allclose(depths[0, ids], ours.depths, atol=1e-5)
    assert torch.allclose(conics[0, ids], ours.conics, rtol=1e-3, atol=1e-5)


@pytest.mark.gpu
@pytest.mark.skipif(not gsplat_available(), reason="needs CUDA and gsplat")
def test_gsplat_backend_matches_torch_backend_on_cuda():
    g, vm, K = _scene(device="cuda")
    bg = torch.tensor([0.1, 0.2, 0.3], device="cuda")
    a = rasterize(g, vm, K, 128, 96, background=bg, top_k=8, backend="torch")
    b = rasterize(g, vm, K, 128, 96, background=bg, top_k=8, backend="gsplat")
    assert torch.allclose(a.image, b.image, atol=2e-3)
    assert torch.allclose(a.alpha, b.alpha, atol=2e-3)
    assert torch.allclose(a.depth, b.depth, atol=1e-2)
    assert torch.equal(a.ids, b.ids) and torch.allclose(a.weights, b.weights)
    feats = torch.randn(len(g), 5, device="cuda")
    fa = rasterize(g, vm, K, 128, 96, colors=feats, backend="torch").image
    fb = rasterize(g, vm, K, 128, 96, colors=feats, backend="gsplat").image
    assert torch.allclose(fa, fb, atol=2e-3)
