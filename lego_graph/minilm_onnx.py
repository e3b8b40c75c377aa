"""The MiniLM sentence encoder (all-MiniLM-L6-v2) through onnxruntime and HF `tokenizers`, no torch.

The synthetic world's graphs are embedded with the real all-MiniLM-L6-v2 sentence model
(``synthetic-minilm``). Loading it through sentence-transformers imports torch and takes seconds
for one sentence; this module runs the same model exported to ONNX (``lego export-minilm``,
`lego.language.export.export_minilm`, which checks the export against sentence-transformers), so a
query process starts in well under a second.

A model directory holds

- ``model.onnx``: inputs ``input_ids``, ``attention_mask``, ``token_type_ids`` (int64 ``[n, t]``),
  output ``sentence_embedding`` float32 ``[n, dim]``: the transformer, then the mean of the token
  states under the attention mask (sentence-transformers' pooling of this model), L2-normalised;
- ``tokenizer.json``: the model's own WordPiece tokenizer (lower-casing included);
- ``config.json``: ``{"format": "lego-minilm-onnx/1", "name", "dim", "max_length", "source"}``.

The embeddings of the last `CACHE_TEXTS` texts are kept (a chain's object phrases recur across
queries). It is found by name (`MODEL_NAME`) under the roots of ``$LEGO_MODELS`` and ``~/.cache/lego/models``
(`lego_graph.clip_onnx.model_roots`), or given as a directory.
"""

from __future__ import annotations

import json
import os
import threading
from collections import OrderedDict
from pathlib import Path
from typing import Sequence

import numpy as np

from lego_graph.clip_onnx import default_providers, model_roots, unit_rows
from lego_graph.errors import ModelError

__all__ = ["CONFIG_FORMAT", "MODEL_NAME", "MODEL_FILES", "MiniLMOnnxEncoder", "find_model_dir", "write_config"]

CONFIG_FORMAT = "lego-minilm-onnx/1"
MODEL_NAME = "all-MiniLM-L6-v2"
MODEL_FILES = ("model.onnx", "tokenizer.json", "config.json")
INPUTS = ("input_ids", "attention_mask", "token_type_ids")
OUTPUT = "sentence_embedding"
CACHE_TEXTS = 4096  # embeddings kept per encoder: agents ask about the same objects again and again


def write_config(model_dir: Path, dim: int, max_length: int, source: dict) -> None:
    (Path(model_dir) / "config.json").write_text(json.dumps(
        {"format": CONFIG_FORMAT, "name": MODEL_NAME, "dim": int(dim), "max_length": int(max_length),
         "source": source}, indent=1))


def find_model_dir() -> Path | None:
    """The first ``<root>/all-MiniLM-L6-v2`` holding every model file, or None."""
    for root in model_roots():
        candidate = root / MODEL_NAME
        if all((candidate / f).is_file() for f in MODEL_FILES):
            return candidate
    return None


class MiniLMOnnxEncoder:
    """A `TextEncoder`: texts -> ``[n, dim]`` float32 unit rows, from a model directory (module docstring)."""

    def __init__(self, model_dir: str | os.PathLike, *, model_id: str = "synthetic-minilm",
                 providers: Sequence[str] | None = None) -> None:
        import onnxruntime as ort
        from tokenizers import Tokenizer

        self.model_dir = Path(model_dir)
        self.model_id = model_id
        missing = [f for f in MODEL_FILES if not (self.model_dir / f).is_file()]
        if missing:
            raise ModelError(f"MiniLM model directory {self.model_dir} lacks {', '.join(missing)}: "
                             "write it with `lego export-minilm`")
        path = self.model_dir / "config.json"
        try:
            config = json.loads(path.read_text())
        except (OSError, ValueError) as exc:
            raise ModelError(f"cannot read {path}: {exc}") from None
        if not isinstance(config, dict) or config.get("format") != CONFIG_FORMAT:
            raise ModelError(f"{path} is not a lego MiniLM config (expected \"format\": \"{CONFIG_FORMAT}\")")
        try:
            self.dim, self.max_length = int(config["dim"]), int(config["max_length"])
        except (KeyError, TypeError, ValueError):
            raise ModelError(f"{path} needs integer fields 'dim' and 'max_length'") from None
        try:
            self.tokenizer = Tokenizer.from_file(str(self.model_dir / "tokenizer.json"))
            self.session = ort.InferenceSession(str(self.model_dir / "model.onnx"),
                                                providers=list(providers or default_providers()))
        except Exception as exc:  # tokenizers and onnxruntime raise their own exception types
            raise ModelError(f"cannot load the MiniLM model in {self.model_dir}: {exc}") from None
        self.tokenizer.enable_truncation(self.max_length)
        self.tokenizer.no_padding()
        self._cache: OrderedDict[str, np.ndarray] = OrderedDict()  # the most recently used texts' embeddings
        self._lock = threading.Lock()
        names = {i.name for i in self.session.get_inputs()}
        outputs = {o.name for o in self.session.get_outputs()}
        if names != set(INPUTS) or OUTPUT not in outputs:
            raise ModelError(f"{self.model_dir / 'model.onnx'} must take {', '.join(INPUTS)} and give {OUTPUT!r}; "
                             f"it takes {sorted(names)} and gives {sorted(outputs)}")

    def encode(self, texts: Sequence[str]) -> np.ndarray:  # [n, dim] float32, unit rows
        if isinstance(texts, str) or not all(isinstance(t, str) for t in texts):
            raise ModelError("encode expects a sequence of strings (wrap a single text in a list)")
        texts = list(texts)
        if not texts:
            return np.zeros((0, self.dim), np.float32)
        with self._lock:
            missing = list(dict.fromkeys(t for t in texts if t not in self._cache))
        if missing:
            vectors = self._run(missing)
            with self._lock:
                for text, vec in zip(missing, vectors):
                    self._cache[text] = vec
                while len(self._cache) > CACHE_TEXTS:
                    self._cache.popitem(last=False)
        with self._lock:
            for t in texts:
                if t in self._cache:
                    self._cache.move_to_end(t)
            rows = [self._cache.get(t) for t in texts]
        if any(r is None for r in rows):  # evicted by another thread meanwhile: embed them again
            return self._run(texts)
        return np.stack(rows)

    def _run(self, texts: list[str]) -> np.ndarray:  # [n, dim]
        encoded = [self.tokenizer.encode(t) for t in texts]  # encode_batch's thread pool costs more than a few texts
        t = max(len(e.ids) for e in encoded)
        feeds = {name: np.zeros((len(texts), t), np.int64) for name in INPUTS}
        for k, e in enumerate(encoded):
            n = len(e.ids)
            feeds["input_ids"][k, :n] = e.ids
            feeds["attention_mask"][k, :n] = e.attention_mask
            feeds["token_type_ids"][k, :n] = e.type_ids
        (out,) = self.session.run([OUTPUT], feeds)
        return unit_rows(out)
