"""`lego_graph.clip_onnx`: CLIP tokenisation and the ONNX text tower, on the tiny CLIP fixture."""

from __future__ import annotations

import json
import re
import shutil
from importlib.metadata import entry_points

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper

from fixtures.tiny_clip import reference_token_ids, tiny_clip_dir  # noqa: F401 (fixture)
from lego_graph.clip_onnx import ClipTextEncoder, resolve_model_dir, text_encoder
from lego_graph.errors import EncoderUnavailable, ModelError

TEXTS = ["a photo of a mug", "the handle of the pitcher beside the rolling pin", "Bicycle", "wheel", "x"]


@pytest.fixture(scope="module")
def enc(tiny_clip_dir):
    return ClipTextEncoder(tiny_clip_dir)


def test_tokens_match_open_clip_algorithm(enc, tiny_clip_dir):
    texts = TEXTS + ["  The   MUG's handle, 2 cups!  ", "zebra quokka"]
    ids = enc.tokenizer(texts)
    assert ids.dtype == np.int64 and ids.shape == (len(texts), 77)
    for row, text in zip(ids, texts):
        assert row.tolist() == reference_token_ids(tiny_clip_dir, text)


def test_truncation_keeps_the_end_token(enc):
    ids = enc.tokenizer(["mug " * 200])[0]
    assert ids[0] == enc.tokenizer.sot_id and ids[-1] == enc.tokenizer.eot_id
    assert (ids[1:-1] != 0).all() and ids.max() == enc.tokenizer.eot_id


def test_shapes_norms_and_model_id(enc):
    x = enc.encode(TEXTS)
    assert x.dtype == np.float32 and x.shape == (len(TEXTS), enc.dim) == (5, 16)
    np.testing.assert_allclose(np.linalg.norm(x, axis=1), 1.0, atol=1e-5)
    assert enc.model_id == "clip-onnx:tiny-clip"
    assert enc.encode([]).shape == (0, 16)
    assert not np.allclose(x[0], x[1])  # different texts, different embeddings


def test_batching_and_determinism(tiny_clip_dir, enc):
    whole = enc.encode(TEXTS)
    singles = np.concatenate([enc.encode([t]) for t in TEXTS])
    small_batches = ClipTextEncoder(tiny_clip_dir, batch_size=2).encode(TEXTS)
    np.testing.assert_allclose(whole, singles, atol=1e-6)
    np.testing.assert_allclose(whole, small_batches, atol=1e-6)
    np.testing.assert_array_equal(whole, enc.encode(TEXTS))
    np.testing.assert_allclose(enc.encode("a photo of a mug")[0], whole[0], atol=1e-6)


def test_resolve_by_name_through_lego_models(tiny_clip_dir, monkeypatch, tmp_path):
    monkeypatch.setenv("LEGO_MODELS", str(tmp_path) + ":" + str(tiny_clip_dir.parent))
    assert resolve_model_dir("tiny-clip") == tiny_clip_dir
    assert text_encoder("tiny-clip").model_id == "clip-onnx:tiny-clip"
    with pytest.raises(EncoderUnavailable, match="LEGO_MODELS"):
        resolve_model_dir("no-such-model")
    with pytest.raises(EncoderUnavailable, match="needs a model"):
        text_encoder(None)


def test_name_must_match_the_config(tiny_clip_dir, monkeypatch, tmp_path):
    shutil.copytree(tiny_clip_dir, tmp_path / "other-name")
    monkeypatch.setenv("LEGO_MODELS", str(tmp_path))
    with pytest.raises(ModelError, match="'tiny-clip', not 'other-name'"):
        resolve_model_dir("other-name")


def test_entry_point_is_registered_and_resolves_names_only(tiny_clip_dir, monkeypatch):
    (ep,) = [e for e in entry_points(group="lego_graph.encoders") if e.name == "clip-onnx"]
    monkeypatch.setenv("LEGO_MODELS", str(tiny_clip_dir.parent))
    assert ep.load()("tiny-clip").model_id == "clip-onnx:tiny-clip"
    with pytest.raises(EncoderUnavailable, match="resolves only by name"):  # a model id from data is no path
        ep.load()(str(tiny_clip_dir))


@pytest.mark.parametrize("missing", ["text.onnx", "tokenizer.json", "config.json"])
def test_missing_file_is_named(tiny_clip_dir, tmp_path, missing):
    bad = shutil.copytree(tiny_clip_dir, tmp_path / "m")
    (bad / missing).unlink()
    with pytest.raises(ModelError, match=re.escape(missing)):
        ClipTextEncoder(bad)


def test_bad_config_field_is_named(tiny_clip_dir, tmp_path):
    bad = shutil.copytree(tiny_clip_dir, tmp_path / "m")
    cfg = json.loads((bad / "config.json").read_text())
    cfg["embed_dim"] = "sixteen"
    (bad / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(ModelError, match="embed_dim"):
        ClipTextEncoder(bad)
    cfg["embed_dim"] = 32  # disagrees with the graph's output size
    (bad / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(ModelError, match="embedding size 16 but config.json says 32"):
        ClipTextEncoder(bad)


def test_wrong_input_name_is_named(tiny_clip_dir, tmp_path):
    bad = shutil.copytree(tiny_clip_dir, tmp_path / "m")
    graph = helper.make_graph(
        [helper.make_node("Cast", ["ids"], ["text_embeds"], to=TensorProto.FLOAT)], "g",
        [helper.make_tensor_value_info("ids", TensorProto.INT64, ["n", 77])],
        [helper.make_tensor_value_info("text_embeds", TensorProto.FLOAT, ["n", 77])],
    )
    onnx.save(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)], ir_version=8), bad / "text.onnx")
    with pytest.raises(ModelError, match="no input 'input_ids'.*'ids'"):
        ClipTextEncoder(bad)


def test_unavailable_provider_is_refused(tiny_clip_dir):
    with pytest.raises(ModelError, match="TensorrtExecutionProvider"):
        ClipTextEncoder(tiny_clip_dir, providers=["TensorrtExecutionProvider"])


def test_query_side_resolves_the_recorded_model_id(tiny_clip_dir, monkeypatch, enc):
    from lego_graph.encoders import encode_texts, resolve_text_encoder

    monkeypatch.setenv("LEGO_MODELS", str(tiny_clip_dir.parent))
    query = resolve_text_encoder(enc.model_id, dim=16)
    np.testing.assert_allclose(encode_texts(query, TEXTS), enc.encode(TEXTS), atol=1e-6)


def _hugging_face_layout(tiny_clip_dir, tmp_path, *, drop_config_names: bool):
    """The tiny model with its tokenizer.json in Hugging Face's CLIP layout (openai/clip-vit-base-patch32):
    special tokens ``<|startoftext|>``/``<|endoftext|>`` (same ids), a Split pattern that names them, a
    RobertaProcessing post-processor and ``<|endoftext|>`` as the unknown token."""
    out = tmp_path / "hf-clip"
    shutil.copytree(tiny_clip_dir, out)
    names = {"<start_of_text>": "<|startoftext|>", "<end_of_text>": "<|endoftext|>"}
    tok = json.loads((out / "tokenizer.json").read_text())
    tok["model"]["vocab"] = {names.get(k, k): v for k, v in tok["model"]["vocab"].items()}
    tok["model"]["unk_token"] = "<|endoftext|>"
    for added in tok["added_tokens"]:
        added["content"] = names[added["content"]]
    split = tok["pre_tokenizer"]["pretokenizers"][0]
    split["pattern"]["Regex"] = r"<\|startoftext\|>|<\|endoftext\|>|" + split["pattern"]["Regex"]
    ids = {t["content"]: t["id"] for t in tok["added_tokens"]}
    tok["post_processor"] = {"type": "RobertaProcessing", "sep": ["<|endoftext|>", ids["<|endoftext|>"]],
                             "cls": ["<|startoftext|>", ids["<|startoftext|>"]], "trim_offsets": False,
                             "add_prefix_space": False}
    (out / "tokenizer.json").write_text(json.dumps(tok))
    if drop_config_names:
        config = json.loads((out / "config.json").read_text())
        del config["sot_token"], config["eot_token"]
        (out / "config.json").write_text(json.dumps(config))
    return out


@pytest.mark.parametrize("drop_config_names", [False, True])
def test_a_hugging_face_tokenizer_gives_the_same_ids_and_embeddings(enc, tiny_clip_dir, tmp_path, drop_config_names):
    hf = ClipTextEncoder(_hugging_face_layout(tiny_clip_dir, tmp_path, drop_config_names=drop_config_names))
    texts = ["the handle of the pitcher beside the rolling pin", "a photo of a mug", "Wheel!"]
    assert (hf.tokenizer(texts) == enc.tokenizer(texts)).all()
    assert hf.tokenizer(["a mug"])[0].tolist() == reference_token_ids(tiny_clip_dir, "a mug")
    assert np.allclose(hf.encode(texts), enc.encode(texts), atol=1e-6)


def test_a_tokenizer_without_start_and_end_tokens_is_named(tiny_clip_dir, tmp_path):
    out = _hugging_face_layout(tiny_clip_dir, tmp_path, drop_config_names=True)
    tok = json.loads((out / "tokenizer.json").read_text())
    tok["added_tokens"] = [t for t in tok["added_tokens"] if t["content"] != "<|startoftext|>"]
    (out / "tokenizer.json").write_text(json.dumps(tok))
    with pytest.raises(ModelError, match=r"no special startoftext token .*'<\|endoftext\|>'"):
        ClipTextEncoder(out)
