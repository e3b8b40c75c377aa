"""CLIP's text encoder through onnxruntime and HF `tokenizers` (no torch), for queries (Sec 3.3).

A CLIP model directory holds four files, written by ``lego export-clip`` (or by hand):

- ``text.onnx``: input ``input_ids`` int64 ``[n, context_length]``, output ``text_embeds`` float32
  ``[n, embed_dim]``. The graph pools the end-of-text position itself, as open_clip does: the row of
  ``argmax(input_ids)`` (the end token has the largest id of the vocabulary, padding is 0 and the
  transformer is causal, so padding never changes the pooled row).
- ``image.onnx``: input ``pixel_values`` float32 ``[n, 3, S, S]`` (normalised), output ``image_embeds``
  float32 ``[n, embed_dim]`` (used by the trainer, `lego.language.clip_onnx`).
- ``tokenizer.json``: the byte-level BPE of CLIP (``</w>`` end-of-word suffix) as an HF tokenizer;
  open_clip's layout (``<start_of_text>``/``<end_of_text>``) or Hugging Face's (``<|startoftext|>``/
  ``<|endoftext|>``, e.g. ``openai/clip-vit-base-patch32``): when the file lacks config.json's token
  names, its own special start and end tokens are used (the ids are what matter, not the spelling).
- ``config.json``: ``{"format": "lego-clip-onnx/1", "name", "embed_dim", "image_size", "mean",
  "std", "context_length", "sot_token", "eot_token", "pad_id"}`` (plus free ``source`` metadata).

Tokenisation follows open_clip's ``SimpleTokenizer`` exactly except for ``ftfy`` (not a dependency):
HTML unescape, whitespace collapsed, lower case; BPE without special tokens; then
``[sot] + tokens[:context_length - 2] + [eot]`` (truncation keeps the end token), padded with ``pad_id``.

Model ids. An encoder's ``model_id`` is ``clip-onnx:<name>`` with ``name`` from config.json, never a
path, so a database built on one machine can be queried on another; a query resolves a model id
from a database by name only (`text_encoder`), never as a path. `resolve_model_dir` turns a
user's ``clip-onnx:DIR`` option into a directory: an existing directory path is used as is; a bare
name is looked up as ``<root>/<name>`` in each root of ``$LEGO_MODELS`` (``os.pathsep``-separated),
then in ``~/.cache/lego/models``; a directory found by name must have that name in its config.
Export models to ``$LEGO_MODELS/<name>`` (or ``~/.cache/lego/models/<name>``) to make them findable.
"""

from __future__ import annotations

import html
import json
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from lego_graph.errors import EncoderUnavailable, ModelError

__all__ = [
    "CONFIG_FORMAT",
    "MODEL_FILES",
    "ClipConfig",
    "ClipTokenizer",
    "ClipTextEncoder",
    "build_clip_tokenizer",
    "check_static_dim",
    "default_providers",
    "model_roots",
    "onnx_session",
    "read_config",
    "resolve_model_dir",
    "text_encoder",
    "unit_rows",
]

CONFIG_FORMAT = "lego-clip-onnx/1"
MODEL_FILES = ("image.onnx", "text.onnx", "tokenizer.json", "config.json")
DEFAULT_MODELS_DIR = Path("~/.cache/lego/models")
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]*$")
# open_clip's pre-tokenisation pattern (without its special-token alternatives: we add those ids ourselves)
_CLIP_SPLIT = r"""'s|'t|'re|'ve|'m|'ll|'d|[\p{L}]+|[\p{N}]|[^\s\p{L}\p{N}]+"""


@dataclass(frozen=True)
class ClipConfig:
    """The contents of a CLIP model directory's config.json."""

    name: str  # model name recorded in model ids, e.g. "ViT-B-16-laion2b_s34b_b88k"
    embed_dim: int
    image_size: int  # S of the square input
    mean: tuple[float, float, float]
    std: tuple[float, float, float]
    context_length: int = 77
    sot_token: str = "<start_of_text>"
    eot_token: str = "<end_of_text>"
    pad_id: int = 0
    source: dict = field(default_factory=dict)  # free metadata (open_clip model, pretrained tag, versions)

    def to_json(self) -> dict[str, Any]:
        return {"format": CONFIG_FORMAT, "name": self.name, "embed_dim": self.embed_dim,
                "image_size": self.image_size, "mean": list(self.mean), "std": list(self.std),
                "context_length": self.context_length, "sot_token": self.sot_token,
                "eot_token": self.eot_token, "pad_id": self.pad_id, "source": self.source}


def unit_rows(x: np.ndarray) -> np.ndarray:
    """Rows of `x` scaled to unit L2 norm, float32 (all-zero rows stay zero)."""
    x = np.asarray(x, dtype=np.float32)
    return x / np.maximum(np.linalg.norm(x, axis=-1, keepdims=True), 1e-12)


def read_config(model_dir: str | Path) -> ClipConfig:
    """Read and check ``model_dir/config.json``; `ModelError` names the file and the bad field."""
    path = Path(model_dir) / "config.json"
    try:
        raw = json.loads(path.read_text())
    except FileNotFoundError:
        raise ModelError(f"CLIP model directory {model_dir} has no config.json (expected {', '.join(MODEL_FILES)})") from None
    except (OSError, ValueError) as exc:
        raise ModelError(f"cannot read {path}: {exc}") from None
    if not isinstance(raw, dict) or raw.get("format") != CONFIG_FORMAT:
        raise ModelError(f"{path} is not a lego CLIP config (expected \"format\": \"{CONFIG_FORMAT}\")")

    def need(key: str, kind, check=lambda v: True, what: str = ""):
        if key not in raw:
            raise ModelError(f"{path} lacks the field {key!r}")
        value = raw[key]
        ok = isinstance(value, kind) and not isinstance(value, bool) and check(value)
        if not ok:
            raise ModelError(f"{path}: field {key!r} must be {what or kind.__name__}, got {value!r}")
        return value

    def triple(key: str, positive: bool) -> tuple[float, float, float]:
        value = need(key, list, lambda v: len(v) == 3 and all(isinstance(x, (int, float)) for x in v),
                     "a list of 3 numbers")
        if positive and min(value) <= 0:
            raise ModelError(f"{path}: field {key!r} must be positive, got {value!r}")
        return tuple(float(x) for x in value)

    name = need("name", str, lambda v: bool(_NAME.match(v)), "a name of letters, digits, '.', '_' or '-'")
    return ClipConfig(
        name=name,
        embed_dim=need("embed_dim", int, lambda v: v > 0, "a positive int"),
        image_size=need("image_size", int, lambda v: v > 0, "a positive int"),
        mean=triple("mean", False),
        std=triple("std", True),
        context_length=need("context_length", int, lambda v: v >= 2, "an int >= 2") if "context_length" in raw else 77,
        sot_token=need("sot_token", str) if "sot_token" in raw else "<start_of_text>",
        eot_token=need("eot_token", str) if "eot_token" in raw else "<end_of_text>",
        pad_id=need("pad_id", int, lambda v: v >= 0, "an int >= 0") if "pad_id" in raw else 0,
        source=raw.get("source") if isinstance(raw.get("source"), dict) else {},
    )


def model_roots() -> list[Path]:
    roots = [Path(p).expanduser() for p in os.environ.get("LEGO_MODELS", "").split(os.pathsep) if p]
    return roots + [DEFAULT_MODELS_DIR.expanduser()]


def resolve_model_dir(arg: str | os.PathLike | None) -> Path:
    """A CLIP model directory from a path or a model name (see the module docstring)."""
    if arg is None or not str(arg).strip():
        raise EncoderUnavailable(
            "clip-onnx needs a model directory or name, e.g. clip-onnx:/models/ViT-B-16 or "
            "clip-onnx:ViT-B-16-laion2b_s34b_b88k (looked up under $LEGO_MODELS)"
        )
    text = str(arg).strip()
    path = Path(text).expanduser()
    if path.is_dir():
        return path
    if _NAME.match(text):
        for root in model_roots():
            candidate = root / text
            if candidate.is_dir():
                found = read_config(candidate).name
                if found != text:
                    raise ModelError(f"{candidate} holds the CLIP model {found!r}, not {text!r}")
                return candidate
        searched = ", ".join(str(r) for r in model_roots())
        raise EncoderUnavailable(
            f"CLIP model {text!r} not found in {searched}: export it there with "
            f"`lego export-clip --out <dir>/{text}` or set $LEGO_MODELS to the folder that holds it"
        )
    raise EncoderUnavailable(f"CLIP model directory {text} does not exist")


def default_providers() -> list[str]:
    """CUDA when onnxruntime has it, else CPU."""
    import onnxruntime as ort

    available = ort.get_available_providers()
    return (["CUDAExecutionProvider"] if "CUDAExecutionProvider" in available else []) + ["CPUExecutionProvider"]


def onnx_session(path: Path, providers: Sequence[str] | None, input_name: str, input_type: str,
                 input_rank: int, output_name: str):
    """An onnxruntime session for `path`, checked to take `input_name` (`input_type`, rank
    `input_rank`) and give `output_name`; `ModelError` names the file and what is wrong."""
    import onnxruntime as ort

    if not path.is_file():
        raise ModelError(f"CLIP model directory {path.parent} lacks {path.name} (expected {', '.join(MODEL_FILES)})")
    available = ort.get_available_providers()
    chosen = list(providers) if providers is not None else default_providers()
    missing = [p for p in chosen if p not in available]
    if missing or not chosen:
        raise ModelError(f"onnxruntime execution providers {missing or chosen} are not available here "
                         f"(available: {available})")
    try:
        session = ort.InferenceSession(str(path), providers=chosen)
    except Exception as exc:  # onnxruntime raises its own (non-exported) exception types
        raise ModelError(f"cannot load ONNX model {path}: {exc}") from None
    inputs = {i.name: i for i in session.get_inputs()}
    if input_name not in inputs:
        raise ModelError(f"{path} has no input {input_name!r} (its inputs: {sorted(inputs)})")
    info = inputs[input_name]
    if info.type != input_type or len(info.shape) != input_rank:
        raise ModelError(f"{path}: input {input_name!r} must be {input_type} of rank {input_rank}, "
                         f"got {info.type} with shape {info.shape}")
    if len(inputs) != 1:
        raise ModelError(f"{path} must take only {input_name!r}, it also takes {sorted(set(inputs) - {input_name})}")
    outputs = [o.name for o in session.get_outputs()]
    if output_name not in outputs:
        raise ModelError(f"{path} has no output {output_name!r} (its outputs: {outputs})")
    return session


def check_static_dim(path: Path, info, axis: int, expected: int, what: str) -> None:
    """Where an ONNX input/output (`info`, from ``get_inputs()``/``get_outputs()``) fixes the size
    of `axis`, it must equal `expected` (from config.json)."""
    dim = info.shape[axis] if info.shape else None
    if isinstance(dim, int) and dim != expected:
        raise ModelError(f"{path}: {info.name!r} has {what} {dim} but config.json says {expected}")


def build_clip_tokenizer(vocab: dict[str, int], merges: Sequence[tuple[str, str]], sot_token: str,
                         eot_token: str):
    """CLIP's byte-level BPE as an HF `tokenizers.Tokenizer` (what ``tokenizer.json`` holds).

    `vocab` maps byte-level BPE tokens (``</w>`` marks a word end) to ids and must hold the two
    special tokens, the end token with the largest id (the text graph pools at ``argmax(ids)``);
    `merges` are the BPE merges in rank order.
    """
    from tokenizers import AddedToken, Regex, Tokenizer, decoders, models, normalizers, pre_tokenizers

    for tok in (sot_token, eot_token):
        if tok not in vocab:
            raise ModelError(f"the vocabulary lacks the special token {tok!r}")
    if vocab[eot_token] != max(vocab.values()):
        raise ModelError(f"the end token {eot_token!r} must have the largest id (the text model pools at argmax)")
    bpe = models.BPE(vocab=dict(vocab), merges=[tuple(m) for m in merges], end_of_word_suffix="</w>")
    tok = Tokenizer(bpe)
    tok.normalizer = normalizers.Sequence(
        [normalizers.NFC(), normalizers.Replace(Regex(r"\s+"), " "), normalizers.Lowercase()]
    )
    tok.pre_tokenizer = pre_tokenizers.Sequence([
        pre_tokenizers.Split(Regex(_CLIP_SPLIT), behavior="removed", invert=True),
        pre_tokenizers.ByteLevel(add_prefix_space=False, use_regex=False),
    ])
    tok.decoder = decoders.ByteLevel()
    tok.add_special_tokens([AddedToken(sot_token, special=True), AddedToken(eot_token, special=True)])
    return tok


class ClipTokenizer:
    """Texts -> int64 ``[n, context_length]`` token ids, as open_clip's tokenizer makes them."""

    def __init__(self, path: str | Path, config: ClipConfig):
        from tokenizers import Tokenizer

        path = Path(path)
        if not path.is_file():
            raise ModelError(f"CLIP model directory {path.parent} lacks {path.name} (expected {', '.join(MODEL_FILES)})")
        try:
            self._tok = Tokenizer.from_file(str(path))
        except Exception as exc:  # tokenizers raises a bare Exception on malformed files
            raise ModelError(f"cannot read tokenizer {path}: {exc}") from None
        self._tok.no_padding()
        self._tok.no_truncation()
        self.sot_id, self.eot_id = (self._special_id(path, config.sot_token, "startoftext"),
                                    self._special_id(path, config.eot_token, "endoftext"))
        self.pad_id = config.pad_id
        self.context_length = config.context_length

    def _special_id(self, path: Path, named: str, kind: str) -> int:
        """The id of config.json's `named` token, or else of the tokenizer file's own special token of
        that `kind` (``startoftext`` / ``endoftext``, letters only: open_clip's ``<start_of_text>`` and
        Hugging Face's ``<|startoftext|>`` are both that kind)."""
        i = self._tok.token_to_id(named)
        if i is not None:
            return i
        specials = [t.content for t in self._tok.get_added_tokens_decoder().values() if t.special]
        found = [t for t in specials if re.sub(r"[^a-z]", "", t.lower()) == kind]
        if len(found) != 1:
            raise ModelError(f"tokenizer {path} has no token {named!r} (config.json's sot/eot token) and "
                             f"{'several' if found else 'no'} special {kind} token (its special tokens: {specials})")
        return self._tok.token_to_id(found[0])

    @staticmethod
    def clean(text: str) -> str:
        """open_clip's ``_clean_lower`` without ftfy: HTML unescape, collapse whitespace, lower case."""
        return " ".join(html.unescape(html.unescape(text)).split()).lower()

    def __call__(self, texts: Sequence[str]) -> np.ndarray:  # [n, context_length] int64
        out = np.full((len(texts), self.context_length), self.pad_id, dtype=np.int64)
        if not len(texts):
            return out
        encodings = self._tok.encode_batch([self.clean(t) for t in texts], add_special_tokens=False)
        body = self.context_length - 2
        for row, enc in enumerate(encodings):
            ids = [self.sot_id, *enc.ids[:body], self.eot_id]
            out[row, : len(ids)] = ids
        return out


def _as_texts(texts: Sequence[str] | str) -> list[str]:
    items = [texts] if isinstance(texts, str) else list(texts)
    for i, t in enumerate(items):
        if not isinstance(t, str):
            raise TypeError(f"texts[{i}] must be a str, got {type(t).__name__}")
    return items


class ClipTextEncoder:
    """CLIP's text tower on onnxruntime: ``encode(texts) -> float32 [n, embed_dim]`` unit rows.

    ``model_dir``: a CLIP model directory or a model name (`resolve_model_dir`). Texts go through in
    batches of `batch_size`; results do not depend on how texts are batched.
    """

    def __init__(self, model_dir: str | os.PathLike, *, providers: Sequence[str] | None = None,
                 batch_size: int = 256):
        self.model_dir = resolve_model_dir(model_dir)
        self.config = read_config(self.model_dir)
        self.model_id = f"clip-onnx:{self.config.name}"
        self.dim = self.config.embed_dim
        self.batch_size = max(1, int(batch_size))
        self.tokenizer = ClipTokenizer(self.model_dir / "tokenizer.json", self.config)
        path = self.model_dir / "text.onnx"
        self._session = onnx_session(path, providers, "input_ids", "tensor(int64)", 2, "text_embeds")
        check_static_dim(path, self._session.get_inputs()[0], 1, self.config.context_length, "context length")
        output = next(o for o in self._session.get_outputs() if o.name == "text_embeds")
        check_static_dim(path, output, -1, self.config.embed_dim, "embedding size")

    def encode(self, texts: Sequence[str] | str) -> np.ndarray:  # [n, dim] float32, unit rows
        """Embed texts (a single str counts as one text)."""
        items = _as_texts(texts)
        out = np.zeros((len(items), self.dim), dtype=np.float32)
        for start in range(0, len(items), self.batch_size):
            ids = self.tokenizer(items[start:start + self.batch_size])
            (emb,) = self._session.run(["text_embeds"], {"input_ids": ids})
            if emb.ndim != 2 or emb.shape != (len(ids), self.dim):
                raise ModelError(f"{self.model_dir / 'text.onnx'} returned shape {list(emb.shape)}, "
                                 f"expected [{len(ids)}, {self.dim}]")
            out[start:start + len(ids)] = unit_rows(emb)
        return out


def text_encoder(arg: str | None) -> ClipTextEncoder:
    """Entry point of ``lego_graph.encoders``: ``clip-onnx:<name>`` -> a `ClipTextEncoder`.

    The model id comes from a database (a graph anyone may have written), so it resolves only by name
    under the model roots, never as a path: a graph cannot make a query open a folder of its choosing."""
    if arg is not None and str(arg).strip() and not _NAME.match(str(arg).strip()):
        raise EncoderUnavailable(
            f"embedding model id 'clip-onnx:{str(arg)[:200]}' is not a model name: a model id from a graph "
            "resolves only by name under $LEGO_MODELS (never as a path); export the model there as "
            "`lego export-clip --out $LEGO_MODELS/<name>` and name the version's model by it")
    return ClipTextEncoder(arg)
