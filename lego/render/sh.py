"""Real spherical harmonics up to degree 3, evaluated the way 3D Gaussian Splatting does.

Assumptions (Kerbl et al. 2023, the reference 3DGS renderer): a Gaussian's colour seen from camera
centre ``c`` is ``max(0, sum_k Y_k(d) * sh[k] + 0.5)`` with ``d = (mean - c) / |mean - c|`` in world
coordinates, the real SH basis in the order and sign convention of the reference implementation
(DC first, then degree 1: ``-y, z, -x``, ...). ``SH_C0`` is shared with `lego.scene.gaussians`.
"""

from __future__ import annotations

import torch
from torch import Tensor

from lego.errors import ConfigError
from lego.scene.gaussians import SH_C0

__all__ = ["sh_basis", "eval_sh", "sh_colors"]

_C1 = 0.4886025119029199
_C2 = (1.0925484305920792, -1.0925484305920792, 0.31539156525252005, -1.0925484305920792, 0.5462742152960396)
_C3 = (
    -0.5900435899266435, 2.890611442640554, -0.4570457994644658, 0.3731763325901154,
    -0.4570457994644658, 1.445305721320277, -0.5900435899266435,
)


def sh_basis(degree: int, dirs: Tensor) -> Tensor:
    """The real SH basis ``[..., (degree + 1)^2]`` at unit directions ``dirs [..., 3]``."""
    if not 0 <= degree <= 3:
        raise ConfigError(f"SH degree must be 0..3, got {degree}")
    x, y, z = dirs.unbind(-1)
    cols = [torch.full_like(x, SH_C0)]
    if degree >= 1:
        cols += [-_C1 * y, _C1 * z, -_C1 * x]
    if degree >= 2:
        xx, yy, zz = x * x, y * y, z * z
        cols += [
            _C2[0] * x * y, _C2[1] * y * z, _C2[2] * (2.0 * zz - xx - yy), _C2[3] * x * z, _C2[4] * (xx - yy),
        ]
    if degree >= 3:
        cols += [
            _C3[0] * y * (3.0 * xx - yy), _C3[1] * x * y * z, _C3[2] * y * (4.0 * zz - xx - yy),
            _C3[3] * z * (2.0 * zz - 3.0 * xx - 3.0 * yy), _C3[4] * x * (4.0 * zz - xx - yy),
            _C3[5] * z * (xx - yy), _C3[6] * x * (xx - 3.0 * yy),
        ]
    return torch.stack(cols, dim=-1)


def eval_sh(degree: int, sh: Tensor, dirs: Tensor) -> Tensor:
    """``sum_k Y_k(dirs) * sh[:, k]``: sh ``[N, K, C]`` with K >= (degree+1)^2, dirs ``[N, 3]`` unit -> ``[N, C]``."""
    n_coef = (degree + 1) ** 2
    if sh.shape[1] < n_coef:
        raise ConfigError(f"SH degree {degree} needs {n_coef} coefficients, the field has {sh.shape[1]}")
    return torch.einsum("nk,nkc->nc", sh_basis(degree, dirs), sh[:, :n_coef])


def sh_colors(means: Tensor, sh: Tensor, camera_center: Tensor, degree: int) -> Tensor:
    """View-dependent RGB ``[N, 3]`` of Gaussians at ``means [N, 3]`` seen from ``camera_center [3]``.

    ``max(0, SH(d) + 0.5)`` with ``d`` the unit direction from the camera centre to each mean.
    """
    dirs = means - camera_center
    dirs = dirs / dirs.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    return (eval_sh(degree, sh, dirs) + 0.5).clamp_min(0.0)
