"""Real spherical harmonics: orthonormality on the sphere and the colour convention."""

from __future__ import annotations

import math

import pytest
import torch

from lego.errors import ConfigError
from lego.render.sh import eval_sh, sh_basis, sh_colors


def test_basis_is_orthonormal_on_the_sphere():
    gen = torch.Generator().manual_seed(0)
    d = torch.randn(400_000, 3, generator=gen, dtype=torch.float64)
    d = d / d.norm(dim=-1, keepdim=True)
    Y = sh_basis(3, d)  # [P, 16]
    gram = 4 * math.pi * (Y.T @ Y) / len(d)  # Monte Carlo integral of Y_i Y_j over the sphere
    assert torch.allclose(gram, torch.eye(16, dtype=torch.float64), atol=0.02)


def test_degree_truncation_and_colour_clamp():
    sh = torch.zeros(2, 16, 3)
    sh[:, 0] = torch.tensor([1.0, -3.0, 0.0])
    sh[:, 9] = 5.0  # a degree-3 coefficient
    dirs = torch.tensor([[0.0, 1.0, 0.0], [0.0, 1.0, 0.0]])
    assert torch.equal(eval_sh(0, sh, dirs), eval_sh(0, sh[:, :1], dirs))
    assert not torch.equal(eval_sh(3, sh, dirs), eval_sh(2, sh, dirs))
    rgb = sh_colors(torch.zeros(2, 3), sh[:, :1], torch.tensor([0.0, -2.0, 0.0]), 0)
    assert rgb[0].tolist() == pytest.approx([0.5 + 0.28209479, 0.0, 0.5])  # G clamped at 0 after +0.5
    with pytest.raises(ConfigError, match="needs 16 coefficients"):
        eval_sh(3, sh[:, :4], dirs)
    with pytest.raises(ConfigError, match="0..3"):
        sh_basis(4, dirs)
