"""Per-view 2D masks: the `MaskSet` type and every source of masks (SAM ONNX, files, classical).

`masks_for_scene(record, source)` is the one entry point the pipeline uses; see `lego.masks.sources`.
"""

from lego.masks.classical import ClassicalSettings, classical_masks
from lego.masks.files import MASK_FORMATS, decode_coco_rle, read_view_masks
from lego.masks.maskset import GRANULARITY_NAMES, MaskSet
from lego.masks.overlay import draw_overlay, save_overlay
from lego.masks.sam_onnx import SamAmgSettings, SamOnnxConfig, SamOnnxMaskGenerator
from lego.masks.sources import SOURCE_HELP, MaskSource, masks_for_scene, parse_mask_source, save_scene_masks

__all__ = [
    "MaskSet",
    "GRANULARITY_NAMES",
    "masks_for_scene",
    "save_scene_masks",
    "parse_mask_source",
    "MaskSource",
    "SOURCE_HELP",
    "SamOnnxMaskGenerator",
    "SamAmgSettings",
    "SamOnnxConfig",
    "ClassicalSettings",
    "classical_masks",
    "MASK_FORMATS",
    "read_view_masks",
    "decode_coco_rle",
    "draw_overlay",
    "save_overlay",
]
