"""Encoder specs of the trainer (``lego build --encoder SPEC``) -> an `Encoder`.

- ``clip-onnx:DIR``: real CLIP on onnxruntime (`lego.language.clip_onnx.ClipEncoder`); DIR is a
  model directory or a model name found under ``$LEGO_MODELS`` (see `lego_graph.clip_onnx`).
- ``synthetic``: the synthetic world's simulated vision-language encoder, which needs the scene
  directory it describes (``SyntheticEncoder.from_scene(scene_dir)``); for synthetic scenes only.

An `Encoder` object passes through unchanged, so the pipeline can take either.
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

from lego.errors import ConfigError
from lego.language.encoders import Encoder

__all__ = ["ENCODER_SPECS", "resolve_encoder"]

ENCODER_SPECS = ("clip-onnx:DIR", "synthetic")


def resolve_encoder(spec: str | Encoder, *, scene_dir: str | Path | None = None,
                    providers: Sequence[str] | None = None) -> Encoder:
    """The encoder named by `spec` (see the module docstring). providers: onnxruntime execution
    providers for ``clip-onnx`` (default CUDA when available, else CPU)."""
    if not isinstance(spec, str):
        if isinstance(spec, Encoder):
            return spec
        raise ConfigError(f"an encoder must be a spec string ({' | '.join(ENCODER_SPECS)}) or an Encoder, got {spec!r}")
    name, sep, arg = spec.strip().partition(":")
    if name == "clip-onnx":
        if not arg.strip():
            raise ConfigError("clip-onnx needs a model directory or name: --encoder clip-onnx:DIR")
        from lego.language.clip_onnx import ClipEncoder

        return ClipEncoder(arg.strip(), providers=providers)
    if name == "synthetic" and not sep:
        if scene_dir is None:
            raise ConfigError("the synthetic encoder simulates one synthetic scene: give its scene directory")
        from lego.synthetic.encoder import SyntheticEncoder

        return SyntheticEncoder.from_scene(scene_dir)
    raise ConfigError(f"unknown encoder {spec!r}; choose one of: {', '.join(ENCODER_SPECS)}")
