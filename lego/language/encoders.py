"""The image-and-text encoder protocol of the trainer (Sec 3.3 grounding).

An `Encoder` embeds image crops and texts into one space of `dim` dimensions, unit-norm rows,
float32. A `Crop` carries the cropped pixels plus where they came from (view index, box, mask), so a
simulated encoder can look up what is really in the crop while a real one (CLIP) uses the pixels.
`model_id` is what the database records with the embeddings; the query side resolves it to a text
encoder through `lego_graph`'s encoder registry, so queries use the space the nodes live in.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, Sequence, runtime_checkable

import numpy as np

__all__ = ["Crop", "Encoder"]


@dataclass
class Crop:
    image: np.ndarray  # [h, w, 3] float32 0..1, pixels outside `mask` already filled with background
    view: int  # index of the source view
    box: tuple[int, int, int, int]  # (x0, y0, x1, y1) in the source view, exclusive end
    mask: np.ndarray  # [h, w] bool, the mask the crop was cut by, inside `box`


@runtime_checkable
class Encoder(Protocol):
    model_id: str
    dim: int

    def encode_crops(self, crops: Sequence[Crop]) -> np.ndarray:  # [n, dim] float32, unit rows
        ...

    def encode_texts(self, texts: Sequence[str]) -> np.ndarray:  # [n, dim] float32, unit rows
        ...
