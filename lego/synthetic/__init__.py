"""The synthetic world: procedural Gaussian scenes with ground-truth part hierarchies, and honest
simulators of SAM and of a vision-language encoder (DESIGN.md, decision 4). Never used on real data.

- `generate` (`world`): a scene from a preset and a seed (objects from `templates`, cameras from
  `cameras`), `render_world` (`render`): RGB, depth, contributions and per-pixel GT node maps;
- `simulate_sam` (`sensors`): per-view `MaskSet`s whose granularity depends on apparent size, with
  `SamNoise` (profiles clean | mild | realistic | harsh: SAM's failure modes); `granularity_shift`
  measures that view dependence, `mask_statistics` what any masks look like against the truth;
- `SyntheticEncoder` (`encoder`): crops -> mixed MiniLM text embeddings of what they cover, with
  `EncoderMix` (the same four profiles); `MiniLMTextEncoder` / `text_encoder`: the real sentence
  encoder (query side: ``synthetic-minilm``);
- `encoder_names` / `query_names` (`vocabulary`): the words the encoder embeds a label as, and the
  other words queries use for it;
- `synthesize` / `write_scene` / `load_ground_truth` (`io`): scene directories (`lego synth`).

The names below are imported lazily, so that ``import lego.synthetic.encoder`` (the query side's
entry point) does not import the renderer.
"""

from __future__ import annotations

import importlib

__all__ = [
    "generate", "World", "Preset", "PRESETS", "TEMPLATES", "render_world", "ViewRender",
    "simulate_sam", "SamNoise", "SamModel", "granularity_shift", "GranularityShift", "mask_statistics", "MaskStats",
    "SyntheticEncoder", "EncoderMix", "MiniLMTextEncoder", "text_encoder", "encoder_names", "query_names",
    "GroundTruth", "GTNode", "synthesize", "write_scene", "load_ground_truth", "load_masks", "contact_sheet",
]

_WHERE = {
    "generate": "world", "World": "world", "Preset": "world", "PRESETS": "world", "TEMPLATES": "templates",
    "render_world": "render", "ViewRender": "render",
    "simulate_sam": "sensors", "SamNoise": "sensors", "SamModel": "sensors", "granularity_shift": "sensors",
    "GranularityShift": "sensors", "mask_statistics": "sensors", "MaskStats": "sensors",
    "encoder_names": "vocabulary", "query_names": "vocabulary",
    "SyntheticEncoder": "encoder", "EncoderMix": "encoder", "MiniLMTextEncoder": "encoder", "text_encoder": "encoder",
    "GroundTruth": "groundtruth", "GTNode": "groundtruth",
    "synthesize": "io", "write_scene": "io", "load_ground_truth": "io", "load_masks": "io",
    "contact_sheet": "contact",
}


def __getattr__(name: str):
    if name in _WHERE:
        return getattr(importlib.import_module(f"lego.synthetic.{_WHERE[name]}"), name)
    raise AttributeError(f"module 'lego.synthetic' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(__all__)
