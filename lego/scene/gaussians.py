"""The Gaussian field: a plain dataclass of activated parameters.

Convention: ``means [N, 3]``; ``quats [N, 4]`` (w, x, y, z), unit norm; ``scales [N, 3]`` linear
(the PLY stores log); ``opacities [N]`` in 0..1 (the PLY stores logits); ``sh [N, K, 3]`` with
K = (degree + 1)^2 spherical-harmonic coefficients, DC first. ``extras`` keeps any other per-Gaussian
property of a loaded file (name -> ``[N]`` float32) so a round trip loses nothing.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
from torch import Tensor

from lego.errors import PlyError

__all__ = ["Gaussians", "SH_C0", "rgb_to_sh_dc", "quat_to_rotmat"]

SH_C0 = 0.28209479177387814  # Y_0^0: colour = SH_C0 * dc + 0.5


def quat_to_rotmat(quats: Tensor) -> Tensor:
    """Rotation matrices ``[N, 3, 3]`` of quaternions ``[N, 4]`` (w, x, y, z; normalised here)."""
    q = quats / quats.norm(dim=-1, keepdim=True)
    w, x, y, z = q.unbind(-1)
    return torch.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
        ],
        dim=-1,
    ).reshape(-1, 3, 3)


def rgb_to_sh_dc(rgb: Tensor) -> Tensor:
    """Colour in 0..1 ``[..., 3]`` -> degree-0 SH coefficient ``[..., 3]``."""
    return (rgb - 0.5) / SH_C0


@dataclass
class Gaussians:
    means: Tensor  # [N, 3]
    quats: Tensor  # [N, 4] wxyz, unit norm
    scales: Tensor  # [N, 3] linear
    opacities: Tensor  # [N] in 0..1
    sh: Tensor  # [N, K, 3], K = (degree + 1)^2
    extras: dict[str, Tensor] = field(default_factory=dict)  # name -> [N]

    def __post_init__(self) -> None:
        N = self.means.shape[0]
        expect = {"means": (N, 3), "quats": (N, 4), "scales": (N, 3), "opacities": (N,)}
        for name, shape in expect.items():
            got = tuple(getattr(self, name).shape)
            if got != shape:
                raise PlyError(f"Gaussians.{name} must be {list(shape)}, got {list(got)}")
        if self.sh.ndim != 3 or self.sh.shape[0] != N or self.sh.shape[2] != 3:
            raise PlyError(f"Gaussians.sh must be [{N}, K, 3], got {list(self.sh.shape)}")
        degree = math.isqrt(self.sh.shape[1]) - 1
        if (degree + 1) ** 2 != self.sh.shape[1] or degree > 3:
            raise PlyError(f"Gaussians.sh has K={self.sh.shape[1]} coefficients; K must be 1, 4, 9 or 16")
        for name, value in self.extras.items():
            if value.shape[:1] != (N,):
                raise PlyError(f"extra property {name!r} has {value.shape[0]} values for {N} Gaussians")

    def __len__(self) -> int:
        return self.means.shape[0]

    @property
    def sh_degree(self) -> int:
        return math.isqrt(self.sh.shape[1]) - 1

    def subset(self, idx: Tensor) -> "Gaussians":
        """The Gaussians at `idx` (an index or boolean mask tensor), extras included."""
        return Gaussians(
            self.means[idx], self.quats[idx], self.scales[idx], self.opacities[idx], self.sh[idx],
            {k: v[idx] for k, v in self.extras.items()},
        )

    def to(self, device: torch.device | str) -> "Gaussians":
        return Gaussians(
            self.means.to(device), self.quats.to(device), self.scales.to(device),
            self.opacities.to(device), self.sh.to(device), {k: v.to(device) for k, v in self.extras.items()},
        )
