"""`ClipEncoder`: real CLIP image and text towers on onnxruntime, the trainer's `Encoder` (Sec 3.3).

The model directory is the one `lego_graph.clip_onnx` documents (``image.onnx``, ``text.onnx``,
``tokenizer.json``, ``config.json``); the text side *is* `lego_graph.clip_onnx.ClipTextEncoder`, so
node embeddings and query embeddings come from one code path and share one ``model_id``.

Image preprocessing is CLIP's (open_clip / torchvision ``Resize(S, bicubic)`` + ``CenterCrop(S)`` +
``Normalize(mean, std)``): 8-bit RGB, bicubic resize of the short side to S (long side
``int(S * long / short)``), centre crop (offsets rounded as torchvision does), scale to 0..1,
per-channel mean/std from config.json. `clip_preprocess` is that, exactly.

Deviation for crops (the paper is silent): a segment crop is first padded to a square with its own
background colour (`square_pad`), as LangSplat does, because CLIP's centre crop would otherwise cut
the ends off an elongated object (a rolling pin, a bicycle). Whole images (`encode_images`) are not
padded. Execution on CUDA when onnxruntime has it, else CPU (``providers`` to choose).
"""

from __future__ import annotations

import os
from typing import Sequence

import numpy as np

from lego.errors import ModelError
from lego.language.encoders import Crop
from lego_graph.clip_onnx import ClipTextEncoder, check_static_dim, onnx_session, unit_rows
from lego_graph.errors import LegoGraphError

__all__ = ["ClipEncoder", "clip_preprocess", "square_pad"]


def clip_preprocess(image: np.ndarray, size: int, mean: Sequence[float], std: Sequence[float]) -> np.ndarray:
    """CLIP's image transform. image: ``[h, w, 3]`` float 0..1 (or uint8). Returns ``[3, size, size]`` float32."""
    from PIL import Image

    arr = np.asarray(image)
    if arr.ndim != 3 or arr.shape[2] != 3 or 0 in arr.shape:
        raise ModelError(f"an image to encode must be [h, w, 3] with h, w > 0, got shape {list(arr.shape)}")
    if arr.dtype != np.uint8:
        arr = np.clip(np.rint(arr.astype(np.float64) * 255.0), 0, 255).astype(np.uint8)
    h, w = arr.shape[:2]
    if h <= w:
        new_h, new_w = size, int(size * w / h)
    else:
        new_h, new_w = int(size * h / w), size
    im = Image.fromarray(arr, "RGB")
    if (new_w, new_h) != (w, h):
        im = im.resize((new_w, new_h), Image.Resampling.BICUBIC)
    top, left = int(round((new_h - size) / 2.0)), int(round((new_w - size) / 2.0))
    out = np.asarray(im, dtype=np.float32)[top:top + size, left:left + size] / 255.0
    out = (out - np.asarray(mean, np.float32)) / np.asarray(std, np.float32)
    return np.ascontiguousarray(out.transpose(2, 0, 1))


def square_pad(crop: Crop, fallback: Sequence[float]) -> np.ndarray:
    """``crop.image`` centred on a square canvas of side ``max(h, w)``, filled with the crop's
    background (its pixels outside ``crop.mask``, already background by the `Crop` contract), or with
    `fallback` (0..1 RGB) when the mask covers the whole crop. Returns ``[s, s, 3]`` float32."""
    image = np.asarray(crop.image, dtype=np.float32)
    h, w = image.shape[:2]
    if h == w:
        return image
    outside = ~np.asarray(crop.mask, dtype=bool)
    fill = image[outside].mean(0) if outside.any() else np.asarray(fallback, np.float32)
    side = max(h, w)
    canvas = np.empty((side, side, 3), np.float32)
    canvas[:] = fill
    top, left = (side - h) // 2, (side - w) // 2
    canvas[top:top + h, left:left + w] = image
    return canvas


class ClipEncoder:
    """CLIP through onnxruntime: `encode_crops` / `encode_images` / `encode_texts` -> float32 unit rows.

    model_dir: a CLIP model directory or a model name (see `lego_graph.clip_onnx.resolve_model_dir`);
    providers: onnxruntime execution providers (default CUDA if available, else CPU); batch_size:
    images per session run (results do not depend on it); pad_crops: square-pad crops (see module).
    """

    def __init__(self, model_dir: str | os.PathLike, *, providers: Sequence[str] | None = None,
                 batch_size: int = 32, pad_crops: bool = True):
        try:
            self.text = ClipTextEncoder(model_dir, providers=providers)
            path = self.text.model_dir / "image.onnx"
            self._session = onnx_session(path, providers, "pixel_values", "tensor(float)", 4, "image_embeds")
            cfg = self.text.config
            info = self._session.get_inputs()[0]
            check_static_dim(path, info, 1, 3, "channel count")
            check_static_dim(path, info, 2, cfg.image_size, "image height")
            check_static_dim(path, info, 3, cfg.image_size, "image width")
            output = next(o for o in self._session.get_outputs() if o.name == "image_embeds")
            check_static_dim(path, output, -1, cfg.embed_dim, "embedding size")
        except LegoGraphError as exc:
            raise ModelError(str(exc)) from None
        self.config = cfg
        self.model_dir = self.text.model_dir
        self.model_id = self.text.model_id
        self.dim = self.text.dim
        self.batch_size = max(1, int(batch_size))
        self.pad_crops = bool(pad_crops)

    def preprocess(self, image: np.ndarray) -> np.ndarray:  # [3, S, S]
        return clip_preprocess(image, self.config.image_size, self.config.mean, self.config.std)

    def _run(self, pixels: list[np.ndarray]) -> np.ndarray:  # [n, 3, S, S] -> [n, dim]
        out = np.zeros((len(pixels), self.dim), np.float32)
        for start in range(0, len(pixels), self.batch_size):
            batch = np.stack(pixels[start:start + self.batch_size]).astype(np.float32)
            (emb,) = self._session.run(["image_embeds"], {"pixel_values": batch})
            if emb.shape != (len(batch), self.dim):
                raise ModelError(f"{self.model_dir / 'image.onnx'} returned shape {list(emb.shape)}, "
                                 f"expected [{len(batch)}, {self.dim}]")
            out[start:start + len(batch)] = unit_rows(emb)
        return out

    def encode_images(self, images: Sequence[np.ndarray]) -> np.ndarray:  # [n, dim] float32, unit rows
        """Whole images (``[h, w, 3]`` float 0..1 or uint8), CLIP preprocessing exactly."""
        return self._run([self.preprocess(im) for im in images])

    def encode_crops(self, crops: Sequence[Crop]) -> np.ndarray:  # [n, dim] float32, unit rows
        fallback = self.config.mean
        return self._run([self.preprocess(square_pad(c, fallback) if self.pad_crops else c.image) for c in crops])

    def encode_texts(self, texts: Sequence[str]) -> np.ndarray:  # [n, dim] float32, unit rows
        return self.text.encode(texts)
