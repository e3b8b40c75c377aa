"""Encoder specs of the trainer (``lego build --encoder SPEC``) -> an `Encoder`, or None.

- ``clip-onnx:DIR``: real CLIP on onnxruntime (`lego.language.clip_onnx.ClipEncoder`); DIR is a
  model directory or a model name found under ``$LEGO_MODELS`` (see `lego_graph.clip_onnx`).
- ``synthetic``: the synthetic world's simulated vision-language encoder, which needs the scene
  directory it describes (``SyntheticEncoder.from_scene(scene_dir)``); for synthetic scenes only.
- ``none``: no language model; the build makes the structure (levels, features, tree, graph) and
  commits a graph without embeddings (`resolve_encoder` returns None).
- ``NAME[:ARG]``, any other name: a plugin, the factory ``factory(ARG or None)`` registered under NAME
  in `lego_graph.encoders` (the entry-point group ``lego_graph.encoders``, or
  ``lego_graph.encoders.register_text_encoder(NAME, factory)`` at run time). It must return an
  image-and-text encoder (``model_id``, ``dim``, ``encode_crops``, ``encode_texts``, see
  `lego.language.encoders.Encoder`); the same factory then embeds the queries of the graphs it built
  (its ``model_id`` should be ``NAME`` or ``NAME:ARG``).

An `Encoder` object passes through unchanged, so the pipeline can take either.
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

from lego.errors import ConfigError, ModelError
from lego.language.encoders import Encoder

__all__ = ["ENCODER_SPECS", "NO_ENCODER", "check_encoder_spec", "resolve_encoder"]

NO_ENCODER = "none"
ENCODER_SPECS = ("clip-onnx:DIR", "synthetic", NO_ENCODER, "NAME[:ARG] (a plugin)")
_IMAGE_TEXT = ("model_id", "dim", "encode_crops", "encode_texts")


def check_encoder_spec(spec: str) -> None:
    """`ConfigError` for a spec `resolve_encoder` refuses by its form alone (an unknown name, a missing
    argument), found without loading any model: what a command checks before any work."""
    if not isinstance(spec, str):
        raise ConfigError(f"an encoder must be a spec string ({' | '.join(ENCODER_SPECS)}) or an Encoder, got {spec!r}")
    name, sep, arg = spec.strip().partition(":")
    if name in (NO_ENCODER, "synthetic") and not sep:
        return
    if name == "clip-onnx":
        if not arg.strip():
            raise ConfigError("clip-onnx needs a model directory or name: --encoder clip-onnx:DIR")
        return
    _plugin_factory(spec, name)


def resolve_encoder(spec: str | Encoder, *, scene_dir: str | Path | None = None,
                    providers: Sequence[str] | None = None) -> Encoder | None:
    """The encoder named by `spec` (see the module docstring), None for ``none``. providers:
    onnxruntime execution providers for ``clip-onnx`` (default CUDA when available, else CPU)."""
    if isinstance(spec, Encoder):
        return spec
    check_encoder_spec(spec)
    name, sep, arg = spec.strip().partition(":")
    if name == NO_ENCODER and not sep:
        return None
    if name == "clip-onnx":
        from lego.language.clip_onnx import ClipEncoder

        return ClipEncoder(arg.strip(), providers=providers)
    if name == "synthetic" and not sep:
        if scene_dir is None:
            raise ConfigError("the synthetic encoder simulates one synthetic scene: give its scene directory")
        from lego.synthetic.encoder import SyntheticEncoder

        return SyntheticEncoder.from_scene(scene_dir)
    return _plugin(spec, name, arg.strip() if sep else None)


def _plugin_factory(spec: str, name: str):
    """The factory registered for the plugin `name`; `ConfigError` listing the installed ones if none."""
    from lego_graph.encoders import ENTRY_POINT_GROUP, encoder_factory, known_text_encoders
    from lego_graph.errors import LegoGraphError

    try:
        factory = encoder_factory(name) if name else None
    except LegoGraphError as exc:
        raise ModelError(str(exc)) from None
    if factory is None:
        plugins = [n for n in known_text_encoders() if n not in ("clip-onnx", "synthetic-minilm")]
        raise ConfigError(f"unknown encoder {spec!r}; choose one of: {', '.join(ENCODER_SPECS)}, where NAME is an "
                          f"entry point of the group {ENTRY_POINT_GROUP!r} (installed here: "
                          f"{', '.join(plugins) or 'none'})")
    return factory


def _plugin(spec: str, name: str, arg: str | None) -> Encoder:
    factory = _plugin_factory(spec, name)
    try:
        encoder = factory(arg)
    except (ConfigError, ModelError):
        raise
    except Exception as exc:  # a third party's factory: report what it raised, as the query side does
        raise ModelError(f"the encoder plugin {name!r} failed to load {spec!r}: {type(exc).__name__}: {exc}") from None
    missing = [a for a in _IMAGE_TEXT if not hasattr(encoder, a)]
    if missing:
        raise ConfigError(f"the encoder plugin {name!r} gave a {type(encoder).__name__} without "
                          f"{', '.join(missing)}: a build needs an image-and-text encoder (a text-only encoder "
                          "embeds queries, not the crops of segments)")
    return encoder
