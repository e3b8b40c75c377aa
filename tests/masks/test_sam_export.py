"""SAM -> ONNX export (lego.masks.export). The export itself needs segment_anything (skipped without it)."""

from __future__ import annotations

import importlib.util
from functools import partial

import numpy as np
import pytest
from typer.testing import CliRunner

from lego.errors import ConfigError, DependencyError
from lego.masks.export import export_sam_onnx

HAVE_SAM = importlib.util.find_spec("segment_anything") is not None and importlib.util.find_spec("torchvision") is not None
needs_sam = pytest.mark.skipif(not HAVE_SAM, reason="segment_anything and torchvision are not installed "
                                                    "(pip install 'lego-toolkit[export]')")


def test_inputs_are_checked_before_anything_is_written(tmp_path):
    ckpt = tmp_path / "sam.pth"
    ckpt.write_bytes(b"not really weights")
    with pytest.raises(ConfigError, match="unknown SAM model type"):
        export_sam_onnx(ckpt, "vit_x", tmp_path / "out")
    with pytest.raises(ConfigError, match="not found"):
        export_sam_onnx(tmp_path / "missing.pth", "vit_b", tmp_path / "out")
    busy = tmp_path / "busy"
    busy.mkdir()
    (busy / "keep.txt").write_text("x")
    with pytest.raises(ConfigError, match="not empty"):
        export_sam_onnx(ckpt, "vit_b", busy)
    assert not (tmp_path / "out").exists() and sorted(p.name for p in busy.iterdir()) == ["keep.txt"]


@pytest.mark.skipif(HAVE_SAM, reason="segment_anything is installed")
def test_missing_segment_anything_is_a_dependency_error(tmp_path):
    ckpt = tmp_path / "sam.pth"
    ckpt.write_bytes(b"x")
    with pytest.raises(DependencyError, match="pip install segment-anything"):
        export_sam_onnx(ckpt, "vit_b", tmp_path / "out")
    from lego_cli.lego import app

    result = CliRunner().invoke(app, ["export-sam", "--checkpoint", str(ckpt), "--out", str(tmp_path / "o"), "--quiet"])
    assert result.exit_code == 2 and "Error: exporting SAM needs the segment_anything package" in result.output
    assert not (tmp_path / "out").exists() and not (tmp_path / "o").exists()


@needs_sam
def test_tiny_random_sam_exports_and_matches_torch(tmp_path):
    import torch
    from segment_anything.modeling import ImageEncoderViT, MaskDecoder, PromptEncoder, Sam, TwoWayTransformer

    from lego.masks.export import write_sam_onnx_dir
    from lego.masks.sam_onnx import SamAmgSettings, SamOnnxMaskGenerator, preprocess_image

    torch.manual_seed(0)
    S, D = 64, 32
    sam = Sam(
        image_encoder=ImageEncoderViT(img_size=S, patch_size=16, embed_dim=32, depth=1, num_heads=2, out_chans=D,
                                      norm_layer=partial(torch.nn.LayerNorm, eps=1e-6), window_size=0),
        prompt_encoder=PromptEncoder(embed_dim=D, image_embedding_size=(S // 16, S // 16), input_image_size=(S, S),
                                     mask_in_chans=4),
        mask_decoder=MaskDecoder(num_multimask_outputs=3, transformer_dim=D, iou_head_depth=2, iou_head_hidden_dim=32,
                                 transformer=TwoWayTransformer(depth=1, embedding_dim=D, mlp_dim=64, num_heads=2)),
    ).eval()
    info = write_sam_onnx_dir(sam, tmp_path / "sam", model_type="tiny")
    assert info["files"] == ["config.json", "decoder.onnx", "encoder.onnx"]
    gen = SamOnnxMaskGenerator(tmp_path / "sam", SamAmgSettings(points_per_side=4))
    img = np.random.default_rng(0).integers(0, 255, (48, 80, 3), dtype=np.uint8)  # not the dummy's aspect
    x, (nh, nw) = preprocess_image(img, gen.config)
    emb = gen.embed(img)
    pts = np.array([[10.0, 20.0], [50.0, 5.0], [30.0, 30.0]]) * [nw / 80, nh / 48]
    logits, iou = gen.decode(emb, pts.astype(np.float32), (48, 80))
    with torch.no_grad():
        emb_t = sam.image_encoder(torch.from_numpy(x))
        sparse, dense = sam.prompt_encoder(points=(torch.tensor(pts, dtype=torch.float32)[:, None], torch.ones(3, 1)),
                                           boxes=None, masks=None)
        low, iou_t = sam.mask_decoder(image_embeddings=emb_t, image_pe=sam.prompt_encoder.get_dense_pe(),
                                      sparse_prompt_embeddings=sparse, dense_prompt_embeddings=dense,
                                      multimask_output=True)
        up = sam.postprocess_masks(low, (nh, nw), (48, 80))
    np.testing.assert_allclose(emb, emb_t.numpy(), atol=1e-4)
    np.testing.assert_allclose(logits[:, 1:], up.numpy(), atol=1e-4)
    np.testing.assert_allclose(iou[:, 1:], iou_t.numpy(), atol=1e-4)
    gen.generate(img)
