"""Text encoders at query time: the `TextEncoder` protocol and the registry that resolves a model id.

A version records the embedding model its nodes were embedded with (``clip-onnx:<name>``,
``synthetic-minilm``, ...). A query must be embedded in that same space (Sec 3.3: node embeddings
E_v and text embeddings E_o are compared by cosine), so the query side resolves the recorded model
id to a text encoder here, never guesses one.

Model ids are ``name`` or ``name:arg`` (split at the first colon, so ``arg`` may itself hold colons,
e.g. a Windows path). `resolve_text_encoder` looks ``name`` up in

1. the runtime registrations (`register_text_encoder`), then
2. the entry-point group ``lego_graph.encoders`` (``importlib.metadata``), whose entry names are
   ``name`` and whose objects are factories ``factory(arg: str | None) -> TextEncoder``.

A plugin may be an image-and-text encoder for the trainer as well (``lego build --encoder
NAME[:ARG]``, `lego.language.registry`): the same factory then returns an object with ``model_id``,
``dim``, ``encode_crops`` and ``encode_texts``; at query time such an object without ``encode`` is
used through its ``encode_texts``, so one entry point serves both the build and the queries.

Resolved encoders are cached per model id for the life of the process (loading an ONNX model or a
sentence model takes seconds; a query takes milliseconds); registering a name again drops the cached
encoders of that name. No torch is imported here; a factory may import what it needs when called.

Failures are `EncoderUnavailable` (unknown name: the message lists the known names and how to add
one; a factory that raises: the message carries the cause) and `DimensionMismatch` (the encoder's
``dim`` differs from the dimension the version recorded for that model).
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Sequence
from importlib import metadata
from typing import Protocol, runtime_checkable

import numpy as np

from lego_graph.errors import DimensionMismatch, EncoderUnavailable

__all__ = [
    "ENTRY_POINT_GROUP",
    "TextEncoder",
    "register_text_encoder",
    "unregister_text_encoder",
    "resolve_text_encoder",
    "known_text_encoders",
    "encoder_factory",
    "split_model_id",
    "encode_texts",
]

ENTRY_POINT_GROUP = "lego_graph.encoders"

Factory = Callable[[str | None], "TextEncoder"]


@runtime_checkable
class TextEncoder(Protocol):
    """Embeds texts in the space a version's nodes were embedded in."""

    model_id: str
    dim: int

    def encode(self, texts: Sequence[str]) -> np.ndarray:  # [n, dim] float32, unit rows
        ...


_registry: dict[str, Factory] = {}
_cache: dict[str, TextEncoder] = {}
_lock = threading.RLock()


def split_model_id(model_id: str) -> tuple[str, str | None]:
    """``"name:arg"`` -> ``("name", "arg")``; ``"name"`` -> ``("name", None)``."""
    if not isinstance(model_id, str) or not model_id.strip():
        raise EncoderUnavailable(f"an embedding model id must be a non-empty string, got {model_id!r}")
    name, sep, arg = model_id.strip().partition(":")
    if not name:
        raise EncoderUnavailable(f"embedding model id {model_id!r} has no name before ':'")
    return name, (arg if sep else None)


def register_text_encoder(name: str, factory: Factory) -> None:
    """Make ``name`` (and ``name:<arg>``) resolvable; the factory gets ``arg`` (None without one).

    A runtime registration takes precedence over an entry point of the same name. Registering a name
    again replaces the factory and forgets the encoders it had made.
    """
    if not isinstance(name, str) or not name or ":" in name:
        raise EncoderUnavailable(f"an encoder name must be a non-empty string without ':', got {name!r}")
    if not callable(factory):
        raise EncoderUnavailable(f"the factory registered for {name!r} is not callable: {factory!r}")
    with _lock:
        _registry[name] = factory
        _forget(name)


def unregister_text_encoder(name: str) -> None:
    """Remove a runtime registration (entry points of that name become visible again)."""
    with _lock:
        _registry.pop(name, None)
        _forget(name)


def _forget(name: str) -> None:
    for key in [k for k in _cache if split_model_id(k)[0] == name]:
        del _cache[key]


def _entry_points() -> dict[str, metadata.EntryPoint]:
    return {ep.name: ep for ep in metadata.entry_points(group=ENTRY_POINT_GROUP)}


def known_text_encoders() -> list[str]:
    """Names resolvable now: runtime registrations and entry points, sorted."""
    with _lock:
        return sorted(set(_registry) | set(_entry_points()))


def encoder_factory(name: str) -> Factory | None:
    """The factory of encoder `name` (a runtime registration, else an entry point), None when unknown;
    `EncoderUnavailable` when its entry point cannot be loaded."""
    with _lock:
        if name in _registry:
            return _registry[name]
    ep = _entry_points().get(name)
    if ep is None:
        return None
    try:
        return ep.load()
    except Exception as exc:  # an entry point's module may need an optional install
        raise EncoderUnavailable(
            f"the encoder {name!r} cannot be loaded: entry point {ep.value!r} failed with "
            f"{type(exc).__name__}: {exc}. Install what it needs (e.g. the trainer extras: "
            f"pip install 'lego-toolkit[train]')"
        ) from exc


def _factory(name: str, model_id: str) -> Factory:
    factory = encoder_factory(name)
    if factory is None:
        known = ", ".join(known_text_encoders()) or "none"
        raise EncoderUnavailable(
            f"no text encoder is known for embedding model {model_id!r} (encoder name {name!r}); known "
            f"encoders: {known}. Install the package that provides it (an entry point in the group "
            f"{ENTRY_POINT_GROUP!r} named {name!r}), call lego_graph.encoders.register_text_encoder("
            f"{name!r}, factory), or pass precomputed query vectors"
        )
    return factory


class _TextSide:
    """The text side of an image-and-text encoder: ``encode`` is its ``encode_texts``."""

    def __init__(self, encoder) -> None:
        self.model_id, self.dim, self._encoder = encoder.model_id, encoder.dim, encoder

    def encode(self, texts: Sequence[str]) -> np.ndarray:  # [n, dim]
        return self._encoder.encode_texts(texts)


def resolve_text_encoder(model_id: str, *, dim: int | None = None) -> TextEncoder:
    """The text encoder of embedding model `model_id` (cached per model id).

    `dim`, when given (the dimension the version recorded for this model), is checked against the
    encoder's ``dim``: a different size raises `DimensionMismatch`.
    """
    name, arg = split_model_id(model_id)
    key = model_id.strip()
    with _lock:
        encoder = _cache.get(key)
    if encoder is None:
        factory = _factory(name, key)
        try:
            encoder = factory(arg)
        except EncoderUnavailable:
            raise
        except Exception as exc:
            raise EncoderUnavailable(
                f"the text encoder {name!r} failed to load embedding model {key!r}: "
                f"{type(exc).__name__}: {exc}"
            ) from exc
        if (not hasattr(encoder, "encode") and callable(getattr(encoder, "encode_texts", None))
                and hasattr(encoder, "model_id") and hasattr(encoder, "dim")):
            encoder = _TextSide(encoder)
        _check_encoder(encoder, key)
        with _lock:
            encoder = _cache.setdefault(key, encoder)
    if dim is not None and int(encoder.dim) != int(dim):
        raise DimensionMismatch(
            f"the text encoder for {key!r} makes {encoder.dim}-dimensional vectors, but the nodes were "
            f"embedded with {dim} dimensions: the query would be in another space. Use the encoder the "
            f"version was built with, or pass query vectors of {dim} dimensions"
        )
    return encoder


def _check_encoder(encoder: object, model_id: str) -> None:
    missing = [a for a in ("model_id", "dim", "encode") if not hasattr(encoder, a)]
    if missing or not callable(getattr(encoder, "encode")):
        raise EncoderUnavailable(
            f"the factory for {model_id!r} returned {type(encoder).__name__}, which is not a TextEncoder "
            f"(missing {', '.join(missing) or 'a callable encode'})"
        )
    if isinstance(encoder.dim, bool) or not isinstance(encoder.dim, (int, np.integer)) or encoder.dim < 1:
        raise EncoderUnavailable(f"the text encoder for {model_id!r} has an invalid dim {encoder.dim!r}")


def encode_texts(encoder: TextEncoder, texts: Sequence[str]) -> np.ndarray:
    """``encoder.encode(texts)`` checked at the boundary: ``[n, dim]`` float32, finite, unit rows.

    Rows are renormalised (an encoder's rounding should not bias cosines); a zero or non-finite row
    is an error naming the text, since no cosine can be taken with it.
    """
    texts = list(texts)
    try:
        out = encoder.encode(texts)
    except EncoderUnavailable:
        raise
    except Exception as exc:
        raise EncoderUnavailable(
            f"the text encoder {encoder.model_id!r} failed on {texts!r}: {type(exc).__name__}: {exc}"
        ) from exc
    arr = np.asarray(out, dtype=np.float32)
    if arr.shape != (len(texts), int(encoder.dim)):
        raise DimensionMismatch(
            f"the text encoder {encoder.model_id!r} returned shape {list(arr.shape)} for {len(texts)} "
            f"texts, expected {[len(texts), int(encoder.dim)]}"
        )
    norm = np.linalg.norm(arr, axis=1)
    bad = ~np.isfinite(norm) | (norm == 0)
    if bad.any():
        raise EncoderUnavailable(
            f"the text encoder {encoder.model_id!r} returned a zero or non-finite vector for "
            f"{texts[int(np.flatnonzero(bad)[0])]!r}"
        )
    return np.ascontiguousarray(arr / norm[:, None], dtype=np.float32)
