"""Per-pixel top-K contributions and feature rendering from them (DESIGN.md, decision 1).

With frozen geometry a rendered per-Gaussian quantity is linear in that quantity:
``F_v(p) = sum_k w[p, k] * f[ids[p, k]]`` where ``ids``/``weights`` are the K Gaussians with the
largest compositing weights ``w = alpha * T`` at pixel p (heaviest first). They are computed once per
view by the rasterizer; every later stage (mask lifting, feature learning, visibility) reads them.
Truncation to K drops the lightest contributors; `Contributions.coverage` says how much weight was
kept.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from lego.errors import RunDirError
from lego.kernels import gather_rows, scatter_rows

__all__ = ["Contributions", "gather_features"]

_FORMAT = "lego-contributions/1"


@dataclass
class Contributions:
    """The top-K contributors of every pixel of one view."""

    ids: Tensor  # [H, W, K] int32 Gaussian ids, -1 where fewer than K Gaussians contribute
    weights: Tensor  # [H, W, K] float32 w = alpha * T, heaviest first, 0 where ids == -1
    depth: Tensor  # [H, W] float32 expected depth along camera z (0 where alpha == 0)
    alpha: Tensor  # [H, W] float32 accumulated opacity 1 - T_final (over all contributors, not only K)

    @property
    def shape(self) -> tuple[int, int]:
        return int(self.ids.shape[0]), int(self.ids.shape[1])

    @property
    def top_k(self) -> int:
        return int(self.ids.shape[2])

    @property
    def coverage(self) -> Tensor:  # [H, W] share of the pixel's total weight kept by the top K
        kept = self.weights.sum(-1)
        return torch.where(self.alpha > 0, kept / self.alpha.clamp_min(1e-12), torch.ones_like(kept))

    def visible_gaussians(self) -> Tensor:  # [G] int64 sorted ids of Gaussians that are a top-K contributor
        ids = self.ids.reshape(-1)
        return torch.unique(ids[ids >= 0].long())

    def save(self, path: str | Path) -> None:
        """Write a compressed ``.npz`` (unused top-K slots and empty pixels compress: 2.2 MB -> 0.23 MB
        for a 128 px view of the default scene, for ~30 ms a view)."""
        np.savez_compressed(
            path, format=np.array(_FORMAT), ids=self.ids.numpy().astype(np.int32),
            weights=self.weights.numpy().astype(np.float32), depth=self.depth.numpy().astype(np.float32),
            alpha=self.alpha.numpy().astype(np.float32),
        )

    @classmethod
    def load(cls, path: str | Path) -> "Contributions":
        try:
            with np.load(path, allow_pickle=False) as z:
                if "format" not in z or str(z["format"]) != _FORMAT:
                    raise RunDirError(f"{path} is not a contributions file (expected format {_FORMAT})")
                return cls(*(torch.from_numpy(z[k]) for k in ("ids", "weights", "depth", "alpha")))
        except (OSError, ValueError, KeyError) as exc:
            raise RunDirError(f"cannot read contributions file {path}: {exc}") from None


def gather_features(features: Tensor, ids: Tensor, weights: Tensor) -> Tensor:
    """Render per-Gaussian features at P pixels from their contributions, in one gather.

    features: ``[N, D]`` (differentiable); ids: ``[P, K]`` int (-1 = none); weights: ``[P, K]``.
    Returns ``[P, D]`` = ``sum_k weights[p, k] * features[ids[p, k]]``. On the CPU the sum and its
    gradient (a scatter-add into the rows) are compiled loops (`lego.kernels.gather_rows`; 1,500
    pixels x 16 contributors x 32 values: 0.3 ms forward and backward against 2.7 ms for the
    gather and einsum that other devices use).
    """
    if features.device.type != "cpu":
        return _gather_torch(features, ids, weights)
    return _Gather.apply(features, ids, weights)


def _gather_torch(features: Tensor, ids: Tensor, weights: Tensor) -> Tensor:
    safe = ids.clamp_min(0).long()
    w = torch.where(ids >= 0, weights, torch.zeros_like(weights)).to(features.dtype)
    rows = features.index_select(0, safe.reshape(-1)).reshape(*safe.shape, -1)  # backward: index_add, no sort
    return torch.einsum("pk,pkd->pd", w, rows)


class _Gather(torch.autograd.Function):
    @staticmethod
    def forward(ctx, features: Tensor, ids: Tensor, weights: Tensor) -> Tensor:
        ids, weights = ids.contiguous(), weights.to(features.dtype).contiguous()
        ctx.save_for_backward(ids, weights)
        ctx.rows = features.shape[0]
        return torch.from_numpy(gather_rows(features.detach().contiguous().numpy(), ids.numpy(), weights.numpy()))

    @staticmethod
    def backward(ctx, grad: Tensor):
        ids, weights = ctx.saved_tensors
        return torch.from_numpy(scatter_rows(grad.contiguous().numpy(), ids.numpy(), weights.numpy(), ctx.rows)), None, None
