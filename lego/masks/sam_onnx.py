"""SAM automatic mask generation through onnxruntime: image -> `MaskSet` with whole/part/subpart tags.

The paper builds its 2D mask pool with SAM ViT-H (Supp B, "Implementation details") and re-grades
SAM's three view-dependent granularities into 3D levels (Sec 3.1). This module runs SAM's automatic
mask generator (AMG, ``segment_anything.SamAutomaticMaskGenerator``) on two ONNX graphs, with the
same preprocessing, point grid, filters and defaults, so no PyTorch or SAM code is needed at run time.

Model directory layout (what ``lego export-sam`` writes, `lego.masks.export`)::

    DIR/
      encoder.onnx   SAM's image encoder, input  [1, 3, S, S] float32 (normalised, padded image),
                     output `image_embeddings` [1, C, h, w]  (ViT-H: S = 1024, C = 256, h = w = 64);
                     may have an external-data file beside it (ViT-H weights exceed 2 GB)
      decoder.onnx   SAM's prompt encoder + mask decoder as exported by segment_anything's
                     `SamOnnxModel` (scripts/export_onnx_model.py), multimask (not --return-single-mask):
                       inputs  image_embeddings [1, C, h, w], point_coords [B, N, 2],
                               point_labels [B, N], mask_input [1, 1, 4h, 4w], has_mask_input [1],
                               orig_im_size [2] (H, W as float32)
                       outputs masks [B, 4, H, W] (logits at orig_im_size), iou_predictions [B, 4],
                               low_res_masks [B, 4, 4h, 4w]
                     B may be fixed to 1 (segment_anything's own script); then points are decoded one
                     by one, otherwise `points_per_batch` at a time.
      config.json    {"format": "lego-sam-onnx/1", "model_type", "image_size": S,
                      "pixel_mean": [3], "pixel_std": [3] (0..255 scale), "embedding_shape": [C, h, w],
                      "mask_threshold": 0.0}

Preprocessing is SAM's (`ResizeLongestSide` + `Sam.preprocess`): the RGB uint8 image is resized with
a bilinear filter (PIL, as torchvision does for PIL images) so its longest side is S, the short side
``int(side * S / longest + 0.5)``; normalised by the pixel mean/std; zero-padded at the bottom/right to
S x S (padding after normalisation, so padded pixels are 0, not black). Grid points, given in the
image's continuous pixel coordinates, are scaled by ``(new_w / W, new_h / H)`` and sent with SAM's
padding point ``(0, 0)`` label -1, exactly as `SamPredictor` does for a point prompt without a box.

Granularity tags (`MULTIMASK_GRANULARITY`). SAM's decoder has four mask tokens: output 0 is the
single-mask output meant for multi-point prompts; outputs 1, 2, 3 are the multimask outputs that
`SamPredictor(multimask_output=True)` returns for one point, SAM's "whole, part, subpart" (Kirillov et
al. 2023, Sec 3). The three are trained with a min-over-outputs loss, so their order is a learned
convention, and in the released weights it runs from small to large: LangSplat splits AMG output by
exactly this index into its `s` / `m` / `l` levels (multimask index 0 = small). Hence output 1 ->
subpart (2), output 2 -> part (1), output 3 -> whole (0). A decoder with only three outputs (some
third-party exports drop token 0) maps 0/1/2 the same way. These tags are SAM's view-dependent
granularity, which is exactly what Sec 3.1 re-grades; nothing downstream trusts them as 3D levels.

Filters, in SAM's order: predicted IoU > `pred_iou_thresh`; stability score (IoU of the masks
thresholded at ``mask_threshold +- offset``) >= `stability_score_thresh`; masks touching an inner crop
edge dropped; greedy box NMS per crop by predicted IoU; box NMS across crops preferring smaller
crops; optional removal of small islands and holes (`min_mask_region_area`, scipy instead of OpenCV)
followed by another NMS. One deviation: masks with no pixel are always dropped (SAM keeps them when
both thresholds are off; an empty mask carries no information).
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from lego.errors import ConfigError, DependencyError, ImageError, ModelError
from lego.masks.maskset import MaskSet

__all__ = [
    "SamOnnxConfig",
    "SamAmgSettings",
    "SamOnnxMaskGenerator",
    "check_model_dir",
    "MULTIMASK_GRANULARITY",
    "CONFIG_FORMAT",
    "preprocess_shape",
    "preprocess_image",
    "build_point_grid",
    "generate_crop_boxes",
    "stability_score",
    "masks_to_boxes",
    "box_nms",
    "remove_small_regions",
]

CONFIG_FORMAT = "lego-sam-onnx/1"
# multimask decoder output index -> granularity tag (0 whole, 1 part, 2 subpart), see module docstring
MULTIMASK_GRANULARITY = {1: 2, 2: 1, 3: 0}
_DECODER_INPUTS = ("image_embeddings", "point_coords", "point_labels", "mask_input", "has_mask_input",
                   "orig_im_size")
_DECODER_OUTPUTS = ("masks", "iou_predictions")


@dataclass(frozen=True)
class SamOnnxConfig:
    """What `config.json` of a SAM ONNX directory holds (defaults: SAM ViT-H)."""

    image_size: int = 1024  # S, the encoder's square input side
    pixel_mean: tuple[float, float, float] = (123.675, 116.28, 103.53)  # RGB, 0..255 scale
    pixel_std: tuple[float, float, float] = (58.395, 57.12, 57.375)
    embedding_shape: tuple[int, int, int] = (256, 64, 64)  # [C, h, w] of `image_embeddings`
    mask_threshold: float = 0.0  # logit threshold of a mask pixel
    model_type: str = "vit_h"

    @property
    def mask_input_shape(self) -> tuple[int, int, int, int]:
        """[1, 1, 4h, 4w]: SAM's low-resolution mask prompt size."""
        return 1, 1, 4 * self.embedding_shape[1], 4 * self.embedding_shape[2]

    def to_json(self) -> dict:
        return {"format": CONFIG_FORMAT, **{k: list(v) if isinstance(v, tuple) else v
                                            for k, v in asdict(self).items()}}

    def save(self, model_dir: str | Path) -> Path:
        path = Path(model_dir) / "config.json"
        path.write_text(json.dumps(self.to_json(), indent=2) + "\n")
        return path

    @classmethod
    def load(cls, model_dir: str | Path) -> "SamOnnxConfig":
        path = Path(model_dir) / "config.json"
        if not path.is_file():
            raise ModelError(f"SAM model directory {model_dir} has no config.json; create the directory "
                             f"with `lego export-sam --checkpoint sam_vit_h.pth --model-type vit_h --out DIR`")
        try:
            raw = json.loads(path.read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise ModelError(f"cannot read {path}: {exc}") from None
        if not isinstance(raw, dict) or raw.get("format") != CONFIG_FORMAT:
            raise ModelError(f"{path} is not a SAM ONNX config (expected \"format\": \"{CONFIG_FORMAT}\")")
        try:
            cfg = cls(
                image_size=int(raw["image_size"]),
                pixel_mean=tuple(float(x) for x in raw["pixel_mean"]),
                pixel_std=tuple(float(x) for x in raw["pixel_std"]),
                embedding_shape=tuple(int(x) for x in raw["embedding_shape"]),
                mask_threshold=float(raw.get("mask_threshold", 0.0)),
                model_type=str(raw.get("model_type", "unknown")),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise ModelError(f"{path} lacks or has a malformed field ({exc!r}); it needs image_size, "
                             f"pixel_mean [3], pixel_std [3] and embedding_shape [C, h, w]") from None
        if (cfg.image_size < 1 or len(cfg.pixel_mean) != 3 or len(cfg.pixel_std) != 3
                or min(cfg.pixel_std) <= 0 or len(cfg.embedding_shape) != 3 or min(cfg.embedding_shape) < 1):
            raise ModelError(f"{path}: invalid values {raw}")
        return cfg


@dataclass
class SamAmgSettings:
    """Every knob of SAM's automatic mask generator, with `SamAutomaticMaskGenerator`'s defaults."""

    points_per_side: int = 32  # grid of points_per_side**2 single-point prompts
    points_per_batch: int = 64  # prompts decoded per decoder run (when its batch axis is dynamic)
    pred_iou_thresh: float = 0.88  # keep masks with predicted IoU > this (0 disables)
    stability_score_thresh: float = 0.95  # keep masks with stability >= this (0 disables)
    stability_score_offset: float = 1.0  # logit offset of the stability score
    box_nms_thresh: float = 0.7  # box IoU above which a lower-scored mask of the same crop is dropped
    crop_n_layers: int = 0  # extra layers of image crops (layer i has (2**i)**2 crops); 0 = whole image only
    crop_nms_thresh: float = 0.7  # box IoU for duplicates across crops
    crop_overlap_ratio: float = 512 / 1500  # overlap of neighbouring crops, as a fraction of the short side
    crop_n_points_downscale_factor: int = 1  # points per side in crop layer i: points_per_side / factor**i
    min_mask_region_area: int = 0  # remove islands and holes smaller than this many pixels (0 disables)

    def __post_init__(self) -> None:
        ints = {"points_per_side": 1, "points_per_batch": 1, "crop_n_layers": 0,
                "crop_n_points_downscale_factor": 1, "min_mask_region_area": 0}
        for name, lowest in ints.items():
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < lowest:
                raise ConfigError(f"SAM setting {name} must be an integer >= {lowest}, got {value!r}")
        for name in ("pred_iou_thresh", "stability_score_thresh", "box_nms_thresh", "crop_nms_thresh"):
            value = getattr(self, name)
            if not 0.0 <= float(value) <= 1.0:
                raise ConfigError(f"SAM setting {name} must lie in [0, 1], got {value!r}")
        if not 0.0 <= float(self.crop_overlap_ratio) < 1.0:
            raise ConfigError(f"SAM setting crop_overlap_ratio must lie in [0, 1), got {self.crop_overlap_ratio!r}")
        if float(self.stability_score_offset) < 0.0:
            raise ConfigError(f"SAM setting stability_score_offset must be >= 0, got {self.stability_score_offset!r}")


# -- geometry and filters (SAM's `utils/amg.py` and `utils/transforms.py`, reimplemented in numpy) --

def preprocess_shape(height: int, width: int, long_side: int) -> tuple[int, int]:
    """(new_h, new_w) with the longest side resized to `long_side` (SAM's `get_preprocess_shape`)."""
    scale = long_side / max(height, width)
    return int(height * scale + 0.5), int(width * scale + 0.5)


def preprocess_image(image: np.ndarray, config: SamOnnxConfig) -> tuple[np.ndarray, tuple[int, int]]:
    """uint8 RGB ``[H, W, 3]`` -> encoder input ``[1, 3, S, S]`` float32 and the resized (new_h, new_w)."""
    from PIL import Image

    S = config.image_size
    new_h, new_w = preprocess_shape(image.shape[0], image.shape[1], S)
    resized = np.asarray(Image.fromarray(image).resize((new_w, new_h), Image.Resampling.BILINEAR), np.float32)
    normalised = (resized - np.asarray(config.pixel_mean, np.float32)) / np.asarray(config.pixel_std, np.float32)
    x = np.zeros((1, 3, S, S), np.float32)
    x[0, :, :new_h, :new_w] = normalised.transpose(2, 0, 1)
    return x, (new_h, new_w)


def build_point_grid(n_per_side: int) -> np.ndarray:
    """[n*n, 2] (x, y) in [0, 1]: cell centres of an n x n grid, x varying fastest."""
    offset = 1.0 / (2 * n_per_side)
    side = np.linspace(offset, 1 - offset, n_per_side)
    xs, ys = np.meshgrid(side, side)
    return np.stack([xs, ys], axis=-1).reshape(-1, 2)


def generate_crop_boxes(height: int, width: int, n_layers: int,
                        overlap_ratio: float) -> tuple[list[list[int]], list[int]]:
    """Crop boxes ``[x0, y0, x1, y1]`` (the whole image first) and their layer indices (SAM's layout)."""
    boxes, layers = [[0, 0, width, height]], [0]
    short = min(height, width)
    for layer in range(n_layers):
        n = 2 ** (layer + 1)
        overlap = int(overlap_ratio * short * (2 / n))
        crop_w = int(math.ceil((overlap * (n - 1) + width) / n))
        crop_h = int(math.ceil((overlap * (n - 1) + height) / n))
        for x0 in (int((crop_w - overlap) * i) for i in range(n)):
            for y0 in (int((crop_h - overlap) * i) for i in range(n)):
                boxes.append([x0, y0, min(x0 + crop_w, width), min(y0 + crop_h, height)])
                layers.append(layer + 1)
    return boxes, layers


def stability_score(logits: np.ndarray, mask_threshold: float, offset: float) -> np.ndarray:
    """IoU of ``logits > thr + offset`` and ``logits > thr - offset`` over the last two axes (0 if both empty)."""
    rows = np.asarray(logits).reshape(-1, logits.shape[-2] * logits.shape[-1])  # count_nonzero per row is fast
    inner = np.array([np.count_nonzero(r > mask_threshold + offset) for r in rows], np.float64)
    outer = np.array([np.count_nonzero(r > mask_threshold - offset) for r in rows], np.float64)
    score = np.where(outer > 0, inner / np.maximum(outer, 1), 0.0).astype(np.float32)
    return score.reshape(logits.shape[:-2])


def masks_to_boxes(masks: np.ndarray) -> np.ndarray:
    """bool ``[M, H, W]`` -> int64 ``[M, 4]`` boxes ``x0, y0, x1, y1`` (inclusive max pixel; 0s if empty)."""
    M = masks.shape[0]
    boxes = np.zeros((M, 4), np.int64)
    rows, cols = masks.any(axis=2), masks.any(axis=1)  # [M, H], [M, W]
    present = rows.any(axis=1)
    if present.any():
        H, W = masks.shape[1:]
        boxes[present, 0] = cols[present].argmax(axis=1)
        boxes[present, 1] = rows[present].argmax(axis=1)
        boxes[present, 2] = W - 1 - cols[present][:, ::-1].argmax(axis=1)
        boxes[present, 3] = H - 1 - rows[present][:, ::-1].argmax(axis=1)
    return boxes


def _box_iou(box: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """IoU of one box [4] with boxes [M, 4], areas ``(x1 - x0) * (y1 - y0)`` as torchvision computes them."""
    box, boxes = box.astype(np.float64), boxes.astype(np.float64)
    iw = np.clip(np.minimum(box[2], boxes[:, 2]) - np.maximum(box[0], boxes[:, 0]), 0, None)
    ih = np.clip(np.minimum(box[3], boxes[:, 3]) - np.maximum(box[1], boxes[:, 1]), 0, None)
    inter = iw * ih
    union = (box[2] - box[0]) * (box[3] - box[1]) + (boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1]) - inter
    return np.where(union > 0, inter / np.where(union > 0, union, 1.0), 0.0)


def box_nms(boxes: np.ndarray, scores: np.ndarray, iou_thresh: float) -> np.ndarray:
    """Greedy NMS: indices kept, highest score first; a box is dropped when its IoU with a kept one > thresh.

    Degenerate pairs (zero union, e.g. two one-pixel masks) count as IoU 0, as torchvision's NaN does.
    """
    order = np.argsort(-np.asarray(scores, np.float64), kind="stable")
    keep: list[int] = []
    suppressed = np.zeros(len(order), bool)
    for rank, i in enumerate(order):
        if suppressed[rank]:
            continue
        keep.append(int(i))
        rest = order[rank + 1:]
        suppressed[rank + 1:] |= _box_iou(boxes[i], boxes[rest]) > iou_thresh
    return np.asarray(keep, np.int64)


def remove_small_regions(mask: np.ndarray, area_thresh: int, mode: str) -> tuple[np.ndarray, bool]:
    """Fill holes (`mode="holes"`) or drop islands (`"islands"`) smaller than `area_thresh` pixels.

    SAM's `remove_small_regions` with 8-connected components from scipy instead of OpenCV. When every
    island is small, the largest is kept. Returns the mask and whether it changed.
    """
    from scipy import ndimage

    if mode not in ("holes", "islands"):
        raise ConfigError(f"mode must be 'holes' or 'islands', got {mode!r}")
    holes = mode == "holes"
    working = holes ^ mask
    labels, n = ndimage.label(working, structure=np.ones((3, 3), bool))
    sizes = np.bincount(labels.reshape(-1), minlength=n + 1)[1:]  # [n] pixels per component
    small = [i + 1 for i, s in enumerate(sizes) if s < area_thresh]
    if not small:
        return mask, False
    fill = [0] + small
    if not holes:
        fill = [i for i in range(n + 1) if i not in fill] or [int(np.argmax(sizes)) + 1]
    return np.isin(labels, fill), True


# -- the generator -----------------------------------------------------------------------------------

@dataclass
class _Candidates:
    """Masks that passed the per-batch filters, with everything the later NMS steps need."""

    packed: list[np.ndarray] = field(default_factory=list)  # bit-packed masks in their crop's frame
    crop_index: list[int] = field(default_factory=list)  # [M] into the crop list
    boxes: list[np.ndarray] = field(default_factory=list)  # [M, 4] in the full image frame
    ious: list[np.ndarray] = field(default_factory=list)  # [M]
    granularity: list[np.ndarray] = field(default_factory=list)  # [M] int8

    def cat(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        if not self.crop_index:
            return np.zeros((0, 4), np.int64), np.zeros(0, np.float32), np.zeros(0, np.int8), np.zeros(0, np.int64)
        return (np.concatenate(self.boxes), np.concatenate(self.ious), np.concatenate(self.granularity),
                np.asarray(self.crop_index, np.int64))


class SamOnnxMaskGenerator:
    """SAM's automatic mask generator over an encoder/decoder ONNX pair (layout in the module docstring).

    ``SamOnnxMaskGenerator(model_dir, settings=None, device="cpu").generate(image) -> MaskSet``, where
    `image` is RGB ``[H, W, 3]``, uint8 or float in 0..1 (what `SceneRecord.image` returns).
    `device` is "cpu" or "cuda" (onnxruntime's CUDA execution provider).
    """

    def __init__(self, model_dir: str | Path, settings: SamAmgSettings | None = None, *, device: str = "cpu"):
        self.model_dir = Path(model_dir)
        self.config = check_model_dir(self.model_dir)
        self.settings = settings if settings is not None else SamAmgSettings()
        if not isinstance(self.settings, SamAmgSettings):
            raise ConfigError(f"settings must be SamAmgSettings, got {type(self.settings).__name__}")
        providers = _providers(device)
        self._encoder = _session(self.model_dir / "encoder.onnx", providers)
        self._decoder = _session(self.model_dir / "decoder.onnx", providers)
        self._check_io()
        grids = []
        for layer in range(self.settings.crop_n_layers + 1):
            n = int(self.settings.points_per_side / (self.settings.crop_n_points_downscale_factor ** layer))
            grids.append(build_point_grid(max(n, 1)))
        self._grids = grids

    # -- model I/O ----------------------------------------------------------------------------------
    def _check_io(self) -> None:
        enc_in = self._encoder.get_inputs()
        if len(enc_in) != 1 or len(enc_in[0].shape) != 4 or enc_in[0].shape[1] not in (3, "3"):
            shapes = [(i.name, i.shape) for i in enc_in]
            raise ModelError(f"{self.model_dir / 'encoder.onnx'} must take one [1, 3, S, S] image; it takes {shapes}")
        self._encoder_input = enc_in[0].name
        enc_out = [o.name for o in self._encoder.get_outputs()]
        self._encoder_output = "image_embeddings" if "image_embeddings" in enc_out else enc_out[0]
        dec_in = {i.name: i for i in self._decoder.get_inputs()}
        missing = [n for n in _DECODER_INPUTS if n not in dec_in]
        dec_out = [o.name for o in self._decoder.get_outputs()]
        missing_out = [n for n in _DECODER_OUTPUTS if n not in dec_out]
        if missing or missing_out:
            raise ModelError(
                f"{self.model_dir / 'decoder.onnx'} is not a SAM prompt-encoder/mask-decoder export: missing "
                f"inputs {missing} / outputs {missing_out} (it has inputs {sorted(dec_in)}, outputs {dec_out}); "
                f"export it with `lego export-sam` or segment_anything's scripts/export_onnx_model.py")
        batch_dim = dec_in["point_coords"].shape[0] if dec_in["point_coords"].shape else None
        self._batched = not (isinstance(batch_dim, int) and batch_dim == 1)
        out_shape = {o.name: o.shape for o in self._decoder.get_outputs()}["masks"]
        if out_shape and len(out_shape) == 4 and isinstance(out_shape[1], int):
            self._check_mask_count(out_shape[1])

    def _check_mask_count(self, k: int) -> None:
        if k not in (3, 4):
            raise ModelError(
                f"{self.model_dir / 'decoder.onnx'} returns {k} mask(s) per prompt; automatic mask generation "
                f"needs SAM's multimask outputs (4, or 3 without the single-mask token): re-export without "
                f"--return-single-mask")

    def embed(self, image: np.ndarray) -> np.ndarray:
        """uint8 RGB ``[H, W, 3]`` -> image embeddings ``[1, C, h, w]`` float32."""
        x, _ = preprocess_image(image, self.config)
        emb = self._encoder.run([self._encoder_output], {self._encoder_input: x})[0]
        expected = (1, *self.config.embedding_shape)
        if tuple(emb.shape) != expected:
            raise ModelError(f"{self.model_dir / 'encoder.onnx'} returned embeddings of shape {tuple(emb.shape)}, "
                             f"config.json says {list(expected)}")
        return emb.astype(np.float32, copy=False)

    def decode(self, embeddings: np.ndarray, points: np.ndarray,
               image_hw: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
        """Single-point prompts ``[B, 2]`` (x, y in the resized S-frame) -> logits ``[B, K, H, W]``, IoU ``[B, K]``."""
        B = points.shape[0]
        coords = np.concatenate([points[:, None, :], np.zeros((B, 1, 2))], axis=1).astype(np.float32)
        labels = np.tile(np.array([[1.0, -1.0]], np.float32), (B, 1))
        common = {
            "image_embeddings": embeddings,
            "mask_input": np.zeros(self.config.mask_input_shape, np.float32),
            "has_mask_input": np.zeros(1, np.float32),
            "orig_im_size": np.asarray(image_hw, np.float32),
        }
        runs = [(coords, labels)] if self._batched else [(coords[i:i + 1], labels[i:i + 1]) for i in range(B)]
        masks, ious = [], []
        for c, lab in runs:
            m, iou = self._decoder.run(["masks", "iou_predictions"], {**common, "point_coords": c, "point_labels": lab})
            masks.append(m)
            ious.append(iou)
        logits, iou = (masks[0], ious[0]) if len(runs) == 1 else (np.concatenate(masks), np.concatenate(ious))
        if logits.ndim != 4 or logits.shape[0] != B or tuple(logits.shape[2:]) != tuple(image_hw) \
                or iou.shape != logits.shape[:2]:
            raise ModelError(f"{self.model_dir / 'decoder.onnx'} returned masks {logits.shape} and IoU {iou.shape} "
                             f"for {B} prompts on a {image_hw[0]}x{image_hw[1]} image; expected [B, 4, H, W] and [B, 4]")
        self._check_mask_count(logits.shape[1])
        return logits, iou

    # -- automatic mask generation ------------------------------------------------------------------
    def generate(self, image: np.ndarray) -> MaskSet:
        """All masks of one image, SAM AMG style; granularity from the multimask output index."""
        image = _as_uint8_rgb(image)
        H, W = image.shape[:2]
        s = self.settings
        crops, layers = generate_crop_boxes(H, W, s.crop_n_layers, s.crop_overlap_ratio)
        cand = _Candidates()
        for ci, (crop, layer) in enumerate(zip(crops, layers)):
            self._process_crop(image, ci, crop, self._grids[layer], (H, W), cand)
        boxes, ious, gran, crop_idx = cand.cat()
        order = np.arange(len(ious))
        if len(crops) > 1 and len(order):
            crop_arr = np.asarray(crops, np.float64)[crop_idx]
            prefer_small = 1.0 / ((crop_arr[:, 2] - crop_arr[:, 0]) * (crop_arr[:, 3] - crop_arr[:, 1]))
            order = box_nms(boxes, prefer_small, s.crop_nms_thresh)
        masks = np.zeros((len(order), H, W), bool)
        for row, i in enumerate(order):
            x0, y0, x1, y1 = crops[crop_idx[i]]
            flat = np.unpackbits(cand.packed[i], count=(y1 - y0) * (x1 - x0)).astype(bool)
            masks[row, y0:y1, x0:x1] = flat.reshape(y1 - y0, x1 - x0)
        result = MaskSet(masks, gran[order], ious[order])
        if s.min_mask_region_area > 0 and len(result):
            result = self._postprocess_small_regions(result)
        return result

    def _process_crop(self, image: np.ndarray, ci: int, crop: list[int], grid: np.ndarray,
                      image_hw: tuple[int, int], cand: _Candidates) -> None:
        s, thr = self.settings, self.config.mask_threshold
        x0, y0, x1, y1 = crop
        sub = np.ascontiguousarray(image[y0:y1, x0:x1])
        ch, cw = sub.shape[:2]
        emb = self.embed(sub)
        new_h, new_w = preprocess_shape(ch, cw, self.config.image_size)
        points = grid * np.array([cw, ch], np.float64)  # [P, 2] in the crop's pixel coordinates
        scaled = points * np.array([new_w / cw, new_h / ch])
        boxes_c, ious_c, gran_c, packed_c = [], [], [], []
        tags3 = np.array([MULTIMASK_GRANULARITY[i] for i in (1, 2, 3)], np.int8)  # [3]: 2, 1, 0
        for start in range(0, len(points), s.points_per_batch):
            logits, iou = self.decode(emb, scaled[start:start + s.points_per_batch], (ch, cw))
            first = 1 if logits.shape[1] == 4 else 0  # skip the single-mask token when present
            # one prompt at a time: its [3, h, w] logits are contiguous and stay in cache
            for block, block_iou in zip(logits[:, first:first + 3], iou[:, first:first + 3]):
                ok = block_iou > s.pred_iou_thresh if s.pred_iou_thresh > 0 else np.ones(3, bool)
                if s.stability_score_thresh > 0 and ok.any():
                    ok &= stability_score(block, thr, s.stability_score_offset) >= s.stability_score_thresh
                if not ok.any():
                    continue
                binary = block[ok] > thr  # [n <= 3, h, w]
                boxes = masks_to_boxes(binary) + np.array([x0, y0, x0, y0])
                good = binary.reshape(len(binary), -1).any(axis=1) & ~_near_crop_edge(boxes, crop, image_hw)
                packed_c.extend(np.packbits(m.reshape(-1)) for m in binary[good])
                boxes_c.append(boxes[good])
                ious_c.append(block_iou[ok][good].astype(np.float32))
                gran_c.append(tags3[ok][good])
        if not boxes_c:
            return
        boxes, ious, gran = np.concatenate(boxes_c), np.concatenate(ious_c), np.concatenate(gran_c)
        keep = box_nms(boxes, ious, s.box_nms_thresh)
        cand.packed.extend(packed_c[i] for i in keep)
        cand.crop_index.extend([ci] * len(keep))
        cand.boxes.append(boxes[keep])
        cand.ious.append(ious[keep])
        cand.granularity.append(gran[keep])

    def _postprocess_small_regions(self, result: MaskSet) -> MaskSet:
        """Fill small holes, drop small islands (never a whole mask), then NMS preferring unchanged masks."""
        area = self.settings.min_mask_region_area
        masks, unchanged = [], []
        for m in result.masks:
            m, changed_holes = remove_small_regions(m, area, "holes")
            m, changed_islands = remove_small_regions(m, area, "islands")
            masks.append(m)
            unchanged.append(float(not (changed_holes or changed_islands)))
        stacked = np.stack(masks)
        keep = box_nms(masks_to_boxes(stacked), np.asarray(unchanged),
                       max(self.settings.box_nms_thresh, self.settings.crop_nms_thresh))
        return MaskSet(stacked[keep], result.granularity[keep], result.scores[keep])


def _near_crop_edge(boxes: np.ndarray, crop: list[int], image_hw: tuple[int, int], atol: float = 20.0) -> np.ndarray:
    """[M] True where a box (full-image frame) touches an inner edge of its crop (SAM's 20 px tolerance)."""
    crop_arr = np.asarray(crop, np.float64)
    full = np.array([0, 0, image_hw[1], image_hw[0]], np.float64)
    near_crop = np.abs(boxes - crop_arr) <= atol
    near_image = np.abs(boxes - full) <= atol
    return (near_crop & ~near_image).any(axis=1)


def _as_uint8_rgb(image: np.ndarray) -> np.ndarray:
    image = np.asarray(image)
    if image.ndim != 3 or image.shape[2] != 3 or image.shape[0] < 1 or image.shape[1] < 1:
        raise ImageError(f"SAM needs an RGB image [H, W, 3], got shape {image.shape}")
    if image.dtype == np.uint8:
        return np.ascontiguousarray(image)
    if not np.issubdtype(image.dtype, np.floating):
        raise ImageError(f"SAM needs a uint8 image or floats in 0..1, got dtype {image.dtype}")
    if not np.isfinite(image).all():
        raise ImageError("image contains NaN or infinity")
    return np.round(np.clip(image, 0.0, 1.0) * 255.0).astype(np.uint8)


def _providers(device: str) -> list[str]:
    import onnxruntime as ort

    if device == "cpu":
        return ["CPUExecutionProvider"]
    if device == "cuda":
        if "CUDAExecutionProvider" not in ort.get_available_providers():
            raise DependencyError("device 'cuda' needs onnxruntime-gpu with the CUDA execution provider; "
                                  f"this onnxruntime offers {ort.get_available_providers()}")
        return ["CUDAExecutionProvider", "CPUExecutionProvider"]
    raise ConfigError(f"device must be 'cpu' or 'cuda', got {device!r}")


def check_model_dir(model_dir: Path) -> SamOnnxConfig:
    """The config of a SAM model directory whose files are all there, readable and non-empty (what can
    be checked before any work; onnxruntime checks the models' inputs and outputs when it loads them)."""
    if not model_dir.is_dir():
        raise ModelError(f"SAM model directory {model_dir} does not exist; create it with "
                         f"`lego export-sam --checkpoint sam_vit_h.pth --model-type vit_h --out DIR`")
    config = SamOnnxConfig.load(model_dir)
    for name in ("encoder.onnx", "decoder.onnx"):
        path = model_dir / name
        if not path.is_file():
            raise ModelError(f"{path} is missing; a SAM model directory holds encoder.onnx, decoder.onnx and "
                             f"config.json (write one with `lego export-sam`)")
        if path.stat().st_size == 0:
            raise ModelError(f"{path} is empty; export the model again with `lego export-sam`")
        with open(path, "rb") as fh:  # unreadable -> OSError, which names the file
            fh.read(1)
    return config


def _session(path: Path, providers: list[str]):
    import onnxruntime as ort

    try:
        return ort.InferenceSession(str(path), providers=providers)
    except Exception as exc:  # onnxruntime raises its own untyped errors for unreadable models
        raise ModelError(f"onnxruntime cannot load {path}: {exc}") from None
