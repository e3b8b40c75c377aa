"""`MaskSet`: the 2D masks of one view, whatever produced them.

Every mask source (the SAM ONNX adapter, imported files, the classical fallback, the synthetic
world's simulated SAM) returns exactly this type, so the level stage cannot tell them apart.

- ``masks`` ``[M, H, W]`` bool, one binary mask per row;
- ``granularity`` ``[M]`` int8: SAM's tag, 0 = whole, 1 = part, 2 = subpart, -1 = unknown
  (e.g. imported masks without tags);
- ``scores`` ``[M]`` float32: the producer's confidence (SAM's predicted IoU), 1.0 when unknown.

On disk a MaskSet is an ``.npz`` (bit-packed masks, no pickle); `load` refuses files whose arrays do
not agree. `to_rle` / `from_rle` speak COCO uncompressed RLE (column-major), as SAM's automatic mask
generator JSON does.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lego.errors import MaskError

__all__ = ["MaskSet", "GRANULARITY_NAMES"]

GRANULARITY_NAMES = {0: "whole", 1: "part", 2: "subpart", -1: "unknown"}
_FORMAT = "lego-maskset/1"


@dataclass
class MaskSet:
    masks: np.ndarray  # [M, H, W] bool
    granularity: np.ndarray  # [M] int8 in {-1, 0, 1, 2}
    scores: np.ndarray  # [M] float32

    def __post_init__(self) -> None:
        self.masks = np.asarray(self.masks)
        if self.masks.ndim != 3:
            raise MaskError(f"masks must be [M, H, W], got shape {self.masks.shape}")
        self.masks = self.masks.astype(bool, copy=False)
        M = self.masks.shape[0]
        self.granularity = np.asarray(self.granularity, dtype=np.int8).reshape(-1)
        self.scores = np.asarray(self.scores, dtype=np.float32).reshape(-1)
        if self.granularity.shape != (M,) or self.scores.shape != (M,):
            raise MaskError(
                f"{M} masks but {self.granularity.shape[0]} granularity tags and {self.scores.shape[0]} scores"
            )
        bad = set(np.unique(self.granularity).tolist()) - {-1, 0, 1, 2}
        if bad:
            raise MaskError(f"granularity tags must be -1, 0, 1 or 2; found {sorted(bad)}")

    @classmethod
    def empty(cls, height: int, width: int) -> "MaskSet":
        return cls(np.zeros((0, height, width), bool), np.zeros(0, np.int8), np.zeros(0, np.float32))

    def __len__(self) -> int:
        return self.masks.shape[0]

    @property
    def shape(self) -> tuple[int, int]:
        """(H, W) of the view."""
        return self.masks.shape[1], self.masks.shape[2]

    @property
    def areas(self) -> np.ndarray:  # [M] int64 pixel counts
        return self.masks.reshape(len(self), -1).sum(1)

    def select(self, keep: np.ndarray) -> "MaskSet":
        """The masks where `keep` (bool [M] or indices) is set."""
        return MaskSet(self.masks[keep], self.granularity[keep], self.scores[keep])

    # -- files -------------------------------------------------------------------------------------
    def save(self, path: str | Path) -> None:
        M, H, W = self.masks.shape
        np.savez_compressed(
            path, format=np.array(_FORMAT), shape=np.array([M, H, W], np.int64),
            bits=np.packbits(self.masks.reshape(-1)), granularity=self.granularity, scores=self.scores,
        )

    @classmethod
    def load(cls, path: str | Path) -> "MaskSet":
        try:
            with np.load(path, allow_pickle=False) as z:
                if "format" not in z or str(z["format"]) != _FORMAT:
                    raise MaskError(f"{path} is not a lego MaskSet file (expected format {_FORMAT})")
                M, H, W = (int(x) for x in z["shape"])
                bits = np.unpackbits(z["bits"], count=M * H * W).astype(bool)
                return cls(bits.reshape(M, H, W), z["granularity"], z["scores"])
        except (OSError, ValueError, KeyError) as exc:
            raise MaskError(f"cannot read mask file {path}: {exc}") from None

    # -- COCO RLE (uncompressed counts, column-major) ----------------------------------------------
    def to_rle(self) -> list[dict]:
        out = []
        for m in self.masks:
            flat = m.reshape(-1, order="F")
            bounds = np.concatenate([[0], np.flatnonzero(flat[1:] != flat[:-1]) + 1, [flat.size]])
            counts = np.diff(bounds).tolist()
            if flat.size and flat[0]:
                counts = [0] + counts  # COCO runs start with background
            out.append({"size": [m.shape[0], m.shape[1]], "counts": counts})
        return out

    @staticmethod
    def decode_rle(rle: dict) -> np.ndarray:
        """One COCO uncompressed RLE dict -> bool ``[H, W]``."""
        try:
            H, W = (int(x) for x in rle["size"])
            counts = np.asarray(rle["counts"], dtype=np.int64)
        except (KeyError, TypeError, ValueError) as exc:
            raise MaskError(f"malformed RLE mask ({exc}); expected {{'size': [H, W], 'counts': [...]}}") from None
        if counts.sum() != H * W or (counts < 0).any():
            raise MaskError(f"RLE counts sum to {int(counts.sum())}, expected H*W = {H * W}")
        values = np.zeros(counts.size, dtype=bool)
        values[1::2] = True
        return np.repeat(values, counts).reshape(W, H).T
