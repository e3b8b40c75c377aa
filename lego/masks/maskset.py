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

import zipfile
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lego.errors import MaskError

__all__ = ["MaskSet", "GRANULARITY_NAMES", "MAX_PIXELS", "check_mask_size"]

GRANULARITY_NAMES = {0: "whole", 1: "part", 2: "subpart", -1: "unknown"}
_FORMAT = "lego-maskset/1"
MAX_PIXELS = 1 << 28  # the largest H * W a mask file may claim when no image size bounds it (16k x 16k)


def check_mask_size(height: int, width: int, image_size: tuple[int, int] | None, what: str) -> None:
    """`MaskError` unless a mask of ``height x width`` is plausible for an image of `image_size` ``(H, W)``
    (no side over 4 times the image's longer side; the aspect ratio is checked later, by the caller) and
    holds at most `MAX_PIXELS`; checked before anything of that size is allocated."""
    if height < 1 or width < 1:
        raise MaskError(f"{what} claims a mask size of {width}x{height} (WxH): sides must be at least 1 pixel")
    if image_size is not None and max(height, width) > 4 * max(image_size):
        raise MaskError(f"{what} claims masks of {width}x{height} (WxH), over 4 times the image's "
                        f"{image_size[1]}x{image_size[0]}: the file is damaged or belongs to another image")
    if height * width > MAX_PIXELS:
        raise MaskError(f"{what} claims masks of {width}x{height} (WxH), over {MAX_PIXELS:,} pixels: the file is "
                        "damaged")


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
        return self.masks.sum(axis=(1, 2), dtype=np.int64)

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
    def load(cls, path: str | Path, image_size: tuple[int, int] | None = None) -> "MaskSet":
        """Read a `save`d file. The stored shape is checked against the size of the stored bits and
        against `image_size` ``(H, W)`` (the image the masks belong to) before anything is unpacked."""
        try:
            with np.load(path, allow_pickle=False) as z:
                if not isinstance(z, np.lib.npyio.NpzFile) or "format" not in z or str(z["format"]) != _FORMAT:
                    raise MaskError(f"{path} is not a lego MaskSet file (expected format {_FORMAT})")
                shape = np.asarray(z["shape"])
                if shape.shape != (3,) or not np.issubdtype(shape.dtype, np.integer) or (shape < 0).any():
                    raise MaskError(f"{path}: the stored shape must be three integers >= 0 [M, H, W], got {shape}")
                M, H, W = (int(x) for x in shape)
                check_mask_size(H, W, image_size, str(path))
                packed = z.zip.getinfo("bits.npy").file_size  # the uncompressed size, known before reading
                if -(-M * H * W // 8) > packed:
                    raise MaskError(f"{path}: the stored shape [{M}, {H}, {W}] needs {-(-M * H * W // 8):,} bytes "
                                    f"of mask bits, the file holds {packed:,}: it is damaged")
                bits = np.asarray(z["bits"])
                if bits.dtype != np.uint8 or bits.ndim != 1 or bits.size != -(-M * H * W // 8):
                    raise MaskError(f"{path}: the mask bits do not match the stored shape [{M}, {H}, {W}]")
                masks = np.unpackbits(bits, count=M * H * W).astype(bool)
                return cls(masks.reshape(M, H, W), z["granularity"], z["scores"])
        except MaskError:
            raise
        except (OSError, ValueError, KeyError, TypeError, EOFError, NotImplementedError, zipfile.BadZipFile,
                zlib.error) as exc:  # a damaged archive or deflate stream, an unknown compression method
            raise MaskError(f"cannot read mask file {path}: {exc or type(exc).__name__}") from None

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
    def decode_rle(rle: dict, image_size: tuple[int, int] | None = None) -> np.ndarray:
        """One COCO uncompressed RLE dict -> bool ``[H, W]`` (its size checked by `check_mask_size`)."""
        try:
            H, W = (int(x) for x in rle["size"])
            check_mask_size(H, W, image_size, "an RLE mask")
            counts = np.asarray(rle["counts"], dtype=np.int64)
        except (KeyError, TypeError, ValueError, OverflowError) as exc:
            raise MaskError(f"malformed RLE mask ({exc}); expected {{'size': [H, W], 'counts': [...]}}") from None
        if counts.ndim != 1 or (counts < 0).any() or counts.sum() != H * W:
            raise MaskError(f"RLE counts sum to {int(counts.sum())}, expected H*W = {H * W}")
        values = np.zeros(counts.size, dtype=bool)
        values[1::2] = True
        return np.repeat(values, counts).reshape(W, H).T
