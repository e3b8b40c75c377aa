"""CLIP export (torch -> ONNX model directory) on a tiny real torch model, `lego export-clip`, and the
encoder-spec registry."""

from __future__ import annotations

import importlib.util
import json

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from fixtures.tiny_clip import MEAN, STD, bpe_of, reference_token_ids, tiny_clip_dir  # noqa: F401 (fixture)
from lego.errors import ConfigError, DependencyError, ModelError
from lego.language.clip_onnx import ClipEncoder
from lego.language.export import default_model_name, export_clip, export_clip_model
from lego.language.registry import resolve_encoder
from lego_graph.clip_onnx import MODEL_FILES

HAS_OPEN_CLIP = importlib.util.find_spec("open_clip") is not None


class TorchTinyClip(torch.nn.Module):
    """A CLIP-shaped torch model: causal running mean over tokens, end-of-text pooling at argmax."""

    def __init__(self, vocab_size: int, width: int = 8, dim: int = 6, size: int = 16, patch: int = 8, ctx: int = 77):
        super().__init__()
        g = torch.Generator().manual_seed(0)
        self.tok = torch.nn.Parameter(torch.randn(vocab_size, width, generator=g))
        self.pos = torch.nn.Parameter(0.1 * torch.randn(ctx, width, generator=g))
        self.proj_t = torch.nn.Parameter(torch.randn(width, dim, generator=g))
        self.conv = torch.nn.Conv2d(3, width, patch, patch)
        self.proj_i = torch.nn.Linear(width * (size // patch) ** 2, dim)

    def encode_text(self, ids):
        x = self.tok[ids] + self.pos
        x = torch.tanh(torch.cumsum(x, 1) / torch.arange(1, x.shape[1] + 1)[:, None])
        return x[torch.arange(x.shape[0]), ids.argmax(-1)] @ self.proj_t

    def encode_image(self, pixels):
        return self.proj_i(torch.tanh(self.conv(pixels).flatten(1)))


def _export(tiny_clip_dir, out, **kw):
    vocab, merges = bpe_of(tiny_clip_dir)
    model = TorchTinyClip(len(vocab))
    ref = kw.pop("reference", lambda texts: np.array([reference_token_ids(tiny_clip_dir, t) for t in texts]))
    path = export_clip_model(model, vocab, merges, out, name="torch-tiny", image_size=16, mean=MEAN, std=STD,
                             reference_tokenizer=ref, **kw)
    return model, path


def test_export_writes_a_model_directory_that_matches_torch(tiny_clip_dir, tmp_path):
    model, path = _export(tiny_clip_dir, tmp_path / "torch-tiny", source={"kind": "test"})
    assert sorted(p.name for p in path.iterdir()) == sorted(MODEL_FILES)  # no temporary files left
    cfg = json.loads((path / "config.json").read_text())
    assert (cfg["name"], cfg["embed_dim"], cfg["image_size"], cfg["source"]) == ("torch-tiny", 6, 16, {"kind": "test"})
    enc = ClipEncoder(path)
    assert enc.model_id == "clip-onnx:torch-tiny"
    texts = ["a red apple", "the mug on a cardboard box", "wheel"]
    ids = torch.from_numpy(enc.text.tokenizer(texts))
    with torch.no_grad():
        want = torch.nn.functional.normalize(model.encode_text(ids), dim=-1).numpy()
    np.testing.assert_allclose(enc.encode_texts(texts), want, atol=1e-5)
    image = np.random.default_rng(3).random((20, 40, 3)).astype(np.float32)
    with torch.no_grad():
        want = torch.nn.functional.normalize(model.encode_image(torch.from_numpy(enc.preprocess(image)[None])), dim=-1)
    np.testing.assert_allclose(enc.encode_images([image]), want.numpy(), atol=1e-5)


def test_export_refuses_a_tokenizer_mismatch_and_writes_nothing(tiny_clip_dir, tmp_path):
    out = tmp_path / "m"
    with pytest.raises(ModelError, match="tokenizer.json disagrees"):
        _export(tiny_clip_dir, out, reference=lambda texts: np.zeros((len(texts), 77), np.int64))
    assert not out.exists() and list(tmp_path.iterdir()) == []


def test_export_does_not_overwrite_without_force(tiny_clip_dir, tmp_path):
    _export(tiny_clip_dir, tmp_path / "m")
    with pytest.raises(ConfigError, match="already holds"):
        _export(tiny_clip_dir, tmp_path / "m")
    _export(tiny_clip_dir, tmp_path / "m", force=True)


def test_default_model_name():
    assert default_model_name("ViT-B-16", "laion2b_s34b_b88k") == "ViT-B-16-laion2b_s34b_b88k"
    assert default_model_name("hf-hub:org/model", None) == "hf-hub-org-model-random"


@pytest.mark.skipif(HAS_OPEN_CLIP, reason="open_clip is installed: the missing-dependency path cannot be shown")
def test_export_without_open_clip_is_a_clear_error(tmp_path):
    with pytest.raises(DependencyError, match="open_clip"):
        export_clip("ViT-B-16", None, tmp_path / "m")
    from lego_cli.lego import app

    result = CliRunner().invoke(app, ["export-clip", "--out", str(tmp_path / "m")])
    assert result.exit_code == 2 and "Error: exporting CLIP needs open_clip" in result.output
    assert not (tmp_path / "m").exists()


@pytest.mark.skipif(not HAS_OPEN_CLIP, reason="open_clip is not installed (pip install 'lego-toolkit[export]')")
def test_export_random_weight_tiny_open_clip_model(tmp_path):
    import open_clip

    cfg = {"embed_dim": 16, "vision_cfg": {"image_size": 32, "layers": 1, "width": 32, "patch_size": 16, "head_width": 16},
           "text_cfg": {"context_length": 77, "vocab_size": 49408, "width": 32, "heads": 2, "layers": 1}}
    (tmp_path / "configs").mkdir()
    (tmp_path / "configs" / "lego-tiny-test.json").write_text(json.dumps(cfg))
    open_clip.add_model_config(tmp_path / "configs")
    path = export_clip("lego-tiny-test", None, tmp_path / "m")
    enc = ClipEncoder(path)
    assert enc.model_id == "clip-onnx:lego-tiny-test-random" and enc.dim == 16
    assert enc.encode_texts(["a mug"]).shape == (1, 16)


def test_registry(tiny_clip_dir):
    enc = resolve_encoder(f"clip-onnx:{tiny_clip_dir}")
    assert isinstance(enc, ClipEncoder) and enc.model_id == "clip-onnx:tiny-clip"
    assert resolve_encoder(enc) is enc
    with pytest.raises(ConfigError, match="unknown encoder 'clip'"):
        resolve_encoder("clip")
    with pytest.raises(ConfigError, match="needs a model directory"):
        resolve_encoder("clip-onnx:")
    with pytest.raises(ConfigError, match="scene directory"):
        resolve_encoder("synthetic")
    with pytest.raises(ModelError, match="does not exist"):
        resolve_encoder("clip-onnx:/no/such/dir")
