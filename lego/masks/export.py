"""Export SAM (segment_anything + a checkpoint) to the ONNX model directory `lego.masks.sam_onnx` reads.

For users who have the `segment_anything` package and SAM weights (e.g. ``sam_vit_h_4b8939.pth``):
``export_sam_onnx("sam_vit_h_4b8939.pth", "vit_h", "models/sam_vit_h")`` (or ``lego export-sam``)
writes exactly the layout documented in `lego.masks.sam_onnx`:

- ``encoder.onnx``: ``sam.image_encoder`` traced on a ``[1, 3, S, S]`` input named ``x``, output
  ``image_embeddings``; when the graph exceeds protobuf's 2 GB limit (ViT-H, ViT-L) its weights go to
  one external-data file ``encoder.onnx.data`` beside it, which onnxruntime loads automatically;
- ``decoder.onnx``: segment_anything's `SamOnnxModel` (prompt encoder + mask decoder + mask
  postprocessing, multimask, no stability-score swap), inputs and outputs as in SAM's
  ``scripts/export_onnx_model.py``, except that the prompt batch axis is dynamic too, so the
  generator decodes `points_per_batch` prompts per run. One fix: the released segment-anything 1.0
  (PyPI) crops the padding with ``int(prepadded_size[0])``, which the tracer freezes to the dummy
  input's size, so masks of any other aspect ratio come out shifted (a known issue, fixed later in
  SAM's repository); `mask_postprocessing` is overridden with the repository's tensor slicing, which
  stays dynamic. Checked on a tiny random-weight Sam: ONNX logits match `SamPredictor`'s within 2e-7
  on images of other aspect ratios than the dummy's;
- ``config.json``: image size, the model's pixel mean/std, embedding shape and mask threshold.

segment_anything is imported lazily (`DependencyError` when it is missing). The TorchScript-based
exporter (``dynamo=False``) is used, as SAM's own script does. Everything is written to a temporary
folder beside `out_dir` and moved into place at the end, so a failed export leaves nothing behind.
"""

from __future__ import annotations

import os
import shutil
import tempfile
import warnings
from pathlib import Path

from lego.errors import ConfigError, DependencyError, ModelError
from lego.masks.sam_onnx import SamOnnxConfig, SamOnnxMaskGenerator

__all__ = ["MODEL_TYPES", "export_sam_onnx", "write_sam_onnx_dir"]

MODEL_TYPES = ("vit_h", "vit_l", "vit_b")
_PROTOBUF_LIMIT = 2**31 - 1


def _segment_anything():
    try:
        import segment_anything
        from segment_anything.utils.onnx import SamOnnxModel
    except ImportError as exc:
        raise DependencyError(
            f"exporting SAM needs the segment_anything package and torchvision ({exc}); install them with "
            f"`pip install segment-anything torchvision`, then rerun") from None
    return segment_anything.sam_model_registry, SamOnnxModel


def _dynamic_crop(SamOnnxModel):
    """`SamOnnxModel` whose padding crop stays a graph computation (see the module docstring)."""
    import torch
    from torch.nn import functional as F

    class _SamOnnxModel(SamOnnxModel):
        def mask_postprocessing(self, masks, orig_im_size):  # masks [B, K, h, w] -> [B, K, H, W]
            masks = F.interpolate(masks, size=(self.img_size, self.img_size), mode="bilinear", align_corners=False)
            prepadded = self.resize_longest_image_size(orig_im_size, self.img_size)
            masks = masks[..., : prepadded[0], : prepadded[1]]
            size = orig_im_size.to(torch.int64)
            return F.interpolate(masks, size=(size[0], size[1]), mode="bilinear", align_corners=False)

    return _SamOnnxModel


def _check_out_dir(out_dir: Path, force: bool) -> None:
    if out_dir.exists() and not out_dir.is_dir():
        raise ConfigError(f"{out_dir} exists and is not a directory")
    if out_dir.is_dir() and any(out_dir.iterdir()) and not force:
        raise ConfigError(f"{out_dir} is not empty; choose a new directory or pass force (--force)")


def export_sam_onnx(checkpoint: str | Path, model_type: str, out_dir: str | Path, *, opset: int = 17,
                    force: bool = False) -> dict:
    """Build SAM `model_type` from `checkpoint` and write the ONNX directory; returns a summary dict."""
    checkpoint, out_dir = Path(checkpoint), Path(out_dir)
    if model_type not in MODEL_TYPES:
        raise ConfigError(f"unknown SAM model type {model_type!r}; choose from {', '.join(MODEL_TYPES)}")
    if not checkpoint.is_file():
        raise ConfigError(f"SAM checkpoint {checkpoint} not found (e.g. sam_vit_h_4b8939.pth from the SAM release)")
    if opset < 11:
        raise ConfigError(f"opset must be >= 11 (SAM's export needs it), got {opset}")
    _check_out_dir(out_dir, force)
    registry, _ = _segment_anything()
    try:
        sam = registry[model_type](checkpoint=str(checkpoint))
    except (RuntimeError, KeyError, ValueError, OSError) as exc:
        raise ModelError(f"cannot load SAM {model_type} from {checkpoint} (is it a {model_type} checkpoint?): "
                         f"{exc}") from None
    return write_sam_onnx_dir(sam, out_dir, model_type=model_type, opset=opset, force=force)


def write_sam_onnx_dir(sam, out_dir: str | Path, *, model_type: str, opset: int = 17,
                       force: bool = False) -> dict:
    """Export a built segment_anything `Sam` (any size, also random weights) to `out_dir`."""
    import onnx
    import torch

    _, SamOnnxModel = _segment_anything()
    out_dir = Path(out_dir)
    _check_out_dir(out_dir, force)
    sam = sam.eval()
    S = int(sam.image_encoder.img_size)
    C = int(sam.prompt_encoder.embed_dim)
    eh, ew = (int(x) for x in sam.prompt_encoder.image_embedding_size)
    config = SamOnnxConfig(
        image_size=S,
        pixel_mean=tuple(float(x) for x in sam.pixel_mean.reshape(-1)),
        pixel_std=tuple(float(x) for x in sam.pixel_std.reshape(-1)),
        embedding_shape=(C, eh, ew),
        mask_threshold=float(sam.mask_threshold),
        model_type=model_type,
    )
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.", dir=out_dir.parent))
    try:
        with warnings.catch_warnings(), torch.no_grad():
            warnings.simplefilter("ignore")
            raw = tmp / "raw"
            raw.mkdir()
            torch.onnx.export(
                sam.image_encoder, (torch.randn(1, 3, S, S),), str(raw / "encoder.onnx"),
                input_names=["x"], output_names=["image_embeddings"], opset_version=opset,
                do_constant_folding=True, dynamo=False,
            )
            decoder = _dynamic_crop(SamOnnxModel)(sam, return_single_mask=False)
            dummy = {
                "image_embeddings": torch.randn(1, C, eh, ew),
                "point_coords": torch.randint(0, S, (2, 2, 2), dtype=torch.float),
                "point_labels": torch.tensor([[1.0, -1.0], [1.0, -1.0]]),
                "mask_input": torch.zeros(1, 1, 4 * eh, 4 * ew),
                "has_mask_input": torch.tensor([0.0]),
                "orig_im_size": torch.tensor([S * 0.75, float(S)]),
            }
            torch.onnx.export(
                decoder, tuple(dummy.values()), str(tmp / "decoder.onnx"),
                input_names=list(dummy), output_names=["masks", "iou_predictions", "low_res_masks"],
                dynamic_axes={
                    "point_coords": {0: "batch", 1: "num_points"},
                    "point_labels": {0: "batch", 1: "num_points"},
                    "masks": {0: "batch", 2: "height", 3: "width"},
                    "iou_predictions": {0: "batch"},
                    "low_res_masks": {0: "batch"},
                },
                opset_version=opset, do_constant_folding=True, dynamo=False,
            )
        encoder = onnx.load(str(raw / "encoder.onnx"))  # pulls in any external data the exporter wrote
        external = sum(t.ByteSize() for t in encoder.graph.initializer) > _PROTOBUF_LIMIT - 2**27
        onnx.save_model(encoder, str(tmp / "encoder.onnx"), save_as_external_data=external,
                        all_tensors_to_one_file=True, location="encoder.onnx.data")
        del encoder
        shutil.rmtree(raw)
        config.save(tmp)
        SamOnnxMaskGenerator(tmp)  # the directory loads and has the right inputs/outputs
        out_dir.mkdir(exist_ok=True)
        names = sorted(p.name for p in tmp.iterdir())
        for name in names:
            os.replace(tmp / name, out_dir / name)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return {"out": str(out_dir), "model_type": model_type, "files": names, "config": config.to_json(),
            "external_data": external}
