"""Small Gaussian fields of known capture kind for the camera-rig tests (importable as `field_shapes`).

- `room`: splats on the walls, floor and ceiling of a 4 x 3 x 2.4 box, each wall its own colour
  (a capture from the middle: inside-out).
- `tabletop`: three solid coloured balls standing on a ground plane (a capture around it: orbit).
"""

from __future__ import annotations

import torch

from lego.scene.gaussians import Gaussians, rgb_to_sh_dc

__all__ = ["room", "tabletop"]

_WALL_COLOURS = torch.tensor([[0.9, 0.2, 0.2], [0.2, 0.9, 0.2], [0.2, 0.2, 0.9], [0.9, 0.9, 0.2],
                              [0.7, 0.7, 0.7], [0.9, 0.5, 0.1]])


def _field(means: torch.Tensor, rgb: torch.Tensor, scale: float) -> Gaussians:
    n = len(means)
    return Gaussians(means.float(), torch.tensor([[1.0, 0, 0, 0]]).expand(n, 4).clone(), torch.full((n, 3), scale),
                     torch.full((n,), 0.95), rgb_to_sh_dc(rgb[:, None, :].float()))


def room(n: int = 3000, seed: int = 0) -> Gaussians:
    g = torch.Generator().manual_seed(seed)
    pts = torch.rand(n, 3, generator=g) * 2 - 1
    face = torch.randint(0, 6, (n,), generator=g)
    pts[torch.arange(n), face // 2] = (face % 2 * 2 - 1).float()
    return _field(pts * torch.tensor([2.0, 1.5, 1.2]), _WALL_COLOURS[face], 0.1)


def tabletop(n: int = 3000, seed: int = 0) -> Gaussians:
    g = torch.Generator().manual_seed(seed)
    centres = torch.tensor([[-0.8, 0.0, 0.4], [0.0, 0.5, 0.3], [0.8, -0.2, 0.5]])
    radii = torch.tensor([0.4, 0.3, 0.5])
    per_ball = n // 6
    balls, colours = [], []
    for i in range(3):
        d = torch.randn(per_ball, 3, generator=g)
        d = d / d.norm(dim=1, keepdim=True) * torch.rand(per_ball, 1, generator=g) ** (1 / 3)
        balls.append(centres[i] + radii[i] * d)
        colours.append(_WALL_COLOURS[i].expand(per_ball, 3))
    ground = torch.rand(n - 3 * per_ball, 3, generator=g) * 4 - 2
    ground[:, 2] = 0.0
    return _field(torch.cat(balls + [ground]), torch.cat(colours + [torch.full((len(ground), 3), 0.6)]), 0.06)
