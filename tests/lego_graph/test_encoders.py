"""lego_graph.encoders: the text-encoder registry (runtime registrations, entry points, caching,
refusals) and the checked `encode_texts` boundary."""

from __future__ import annotations

import sys
import textwrap

import numpy as np
import pytest
from query_world import WordEncoder

from lego_graph import encoders
from lego_graph.encoders import (
    TextEncoder,
    encode_texts,
    known_text_encoders,
    register_text_encoder,
    resolve_text_encoder,
    split_model_id,
    unregister_text_encoder,
)
from lego_graph.errors import DimensionMismatch, EncoderUnavailable


@pytest.fixture
def name():
    yield "test-words"
    unregister_text_encoder("test-words")


def test_split_model_id():
    assert split_model_id("clip-onnx:ViT-B-16") == ("clip-onnx", "ViT-B-16")
    assert split_model_id("synthetic-minilm") == ("synthetic-minilm", None)
    assert split_model_id(r"clip-onnx:C:\models\clip") == ("clip-onnx", r"C:\models\clip")
    assert split_model_id("name:") == ("name", "")
    for bad in ("", "  ", ":arg", None):
        with pytest.raises(EncoderUnavailable):
            split_model_id(bad)


def test_runtime_registration_resolves_and_passes_the_argument(name):
    seen = []

    def factory(arg):
        seen.append(arg)
        return WordEncoder(int(arg or 32), model_id=f"{name}:{arg}")

    register_text_encoder(name, factory)
    enc = resolve_text_encoder(f"{name}:8")
    assert isinstance(enc, TextEncoder) and enc.dim == 8 and seen == ["8"]
    assert resolve_text_encoder(name).dim == 32 and seen == ["8", None]
    assert name in known_text_encoders()


def test_resolved_encoders_are_cached_until_registered_again(name):
    calls = []
    register_text_encoder(name, lambda arg: calls.append(arg) or WordEncoder())
    a = resolve_text_encoder(name)
    assert resolve_text_encoder(name) is a and len(calls) == 1
    register_text_encoder(name, lambda arg: calls.append(arg) or WordEncoder())
    assert resolve_text_encoder(name) is not a and len(calls) == 2


def test_unknown_names_list_the_known_encoders_and_how_to_add_one(name):
    register_text_encoder(name, lambda arg: WordEncoder())
    with pytest.raises(EncoderUnavailable) as info:
        resolve_text_encoder("no-such-model:x")
    message = str(info.value)
    assert "'no-such-model:x'" in message and name in message
    assert "register_text_encoder" in message and "lego_graph.encoders" in message


def test_a_failing_factory_is_reported_with_its_cause(name):
    def factory(arg):
        raise OSError(f"model directory {arg} not found")

    register_text_encoder(name, factory)
    with pytest.raises(EncoderUnavailable, match="OSError: model directory /nowhere not found"):
        resolve_text_encoder(f"{name}:/nowhere")
    register_text_encoder(name, lambda arg: object())
    with pytest.raises(EncoderUnavailable, match="not a TextEncoder"):
        resolve_text_encoder(name)


def test_a_dimension_other_than_the_recorded_one_is_refused(name):
    register_text_encoder(name, lambda arg: WordEncoder(16))
    assert resolve_text_encoder(name, dim=16).dim == 16
    with pytest.raises(DimensionMismatch, match="16-dimensional.*512"):
        resolve_text_encoder(name, dim=512)


def test_registration_rejects_bad_names_and_factories():
    with pytest.raises(EncoderUnavailable):
        register_text_encoder("a:b", lambda arg: WordEncoder())
    with pytest.raises(EncoderUnavailable):
        register_text_encoder("x", "not callable")


@pytest.fixture
def plugin_dist(tmp_path, monkeypatch):
    """A real installed distribution (dist-info on sys.path) declaring two encoder entry points."""
    (tmp_path / "fake_enc_plugin.py").write_text(textwrap.dedent("""
        import numpy as np
        class Enc:
            model_id = "plugin-enc"
            def __init__(self, arg):
                self.dim = int(arg or 4)
            def encode(self, texts):
                return np.tile(np.eye(self.dim, dtype=np.float32)[:1], (len(texts), 1))
        def text_encoder(arg):
            return Enc(arg)
    """))
    info = tmp_path / "fake_enc_plugin-1.0.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: fake-enc-plugin\nVersion: 1.0\n")
    (info / "entry_points.txt").write_text(
        "[lego_graph.encoders]\nplugin-enc = fake_enc_plugin:text_encoder\n"
        "broken-enc = fake_enc_plugin_missing:text_encoder\n"
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    yield
    for key in [k for k in encoders._cache if k.startswith(("plugin-enc", "broken-enc"))]:
        del encoders._cache[key]
    sys.modules.pop("fake_enc_plugin", None)


def test_entry_point_encoders_resolve(plugin_dist):
    assert {"plugin-enc", "broken-enc"} <= set(known_text_encoders())
    enc = resolve_text_encoder("plugin-enc:6")
    assert enc.dim == 6 and encode_texts(enc, ["a", "b"]).shape == (2, 6)


def test_a_runtime_registration_wins_over_an_entry_point(plugin_dist):
    register_text_encoder("plugin-enc", lambda arg: WordEncoder(5))
    try:
        assert resolve_text_encoder("plugin-enc").dim == 5
    finally:
        unregister_text_encoder("plugin-enc")
    assert resolve_text_encoder("plugin-enc").dim == 4


def test_an_entry_point_that_cannot_be_imported_says_what_to_install(plugin_dist):
    with pytest.raises(EncoderUnavailable, match="fake_enc_plugin_missing.*ModuleNotFoundError.*pip install"):
        resolve_text_encoder("broken-enc")


class Raw:
    model_id, dim = "raw", 3

    def __init__(self, out):
        self.out = out

    def encode(self, texts):
        return self.out


def test_encode_texts_checks_and_renormalises():
    out = encode_texts(Raw(np.array([[3.0, 4.0, 0.0]])), ["x"])
    assert out.dtype == np.float32 and np.allclose(out, [[0.6, 0.8, 0.0]])
    with pytest.raises(DimensionMismatch, match=r"\[1, 2\].*\[1, 3\]"):
        encode_texts(Raw(np.ones((1, 2))), ["x"])
    with pytest.raises(EncoderUnavailable, match="zero or non-finite vector for 'x'"):
        encode_texts(Raw(np.zeros((1, 3))), ["x"])
    with pytest.raises(EncoderUnavailable, match="nan"):
        encode_texts(Raw(np.array([[np.nan, 1.0, 0.0]])), ["nan"])


@pytest.mark.skipif("clip-onnx" not in known_text_encoders(), reason="clip-onnx entry point not installed")
def test_the_clip_onnx_entry_point_refuses_a_missing_model_directory(tmp_path):
    with pytest.raises(EncoderUnavailable):
        resolve_text_encoder(f"clip-onnx:{tmp_path / 'absent'}")
