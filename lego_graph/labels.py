"""Zero-shot node labels for graphs built without a vocabulary.

A graph built without ``--vocabulary`` has no labels, and an agent reading it sees only numbers. Here
each embedded node gets the word of `DEFAULT_VOCABULARY` (common household objects, furniture and
their parts) whose text embedding, made by the graph's own text encoder, has the highest cosine with
the node embedding E_v (the same space as queries, Sec 3.3). The labels are guesses from a fixed list,
so whatever shows them says they are zero-shot; queries never use them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lego_graph.encoders import TextEncoder, encode_texts, resolve_text_encoder
from lego_graph.model import SceneGraph

__all__ = ["DEFAULT_VOCABULARY", "ZeroShotLabels", "zero_shot_labels"]

DEFAULT_VOCABULARY: tuple[str, ...] = (
    # furniture and room
    "table", "desk", "chair", "stool", "bench", "sofa", "bed", "shelf", "cabinet", "drawer", "door",
    "window", "wall", "floor", "rug", "lamp", "mirror", "picture frame", "curtain", "pillow", "plant",
    # kitchen and table
    "mug", "cup", "glass", "bottle", "jar", "bowl", "plate", "pot", "pan", "kettle", "pitcher", "vase",
    "teapot", "spoon", "fork", "knife", "rolling pin", "cutting board", "toaster", "basket", "tray",
    "box", "cardboard box", "bag", "book", "candle", "clock", "flowerpot", "flower", "bouquet", "fruit",
    "apple", "banana", "orange",
    # objects and toys
    "bicycle", "car", "toy", "ball", "hat", "shoe", "umbrella", "laptop", "keyboard", "phone", "camera",
    "remote control", "headphones", "bucket", "watering can", "statue", "figurine", "helmet",
    # parts
    "handle", "lid", "spout", "rim", "base", "body", "neck", "cap", "leg", "seat", "backrest",
    "armrest", "tabletop", "wheel", "tire", "spoke", "frame", "saddle", "pedal", "chain", "petal",
    "stem", "leaf", "blade", "button", "screen", "strap", "knob", "hinge", "shade", "cushion",
)


@dataclass(frozen=True)
class ZeroShotLabels:
    """``labels[node id] = (word, cosine)`` for the embedded nodes, with the model that scored them."""

    labels: dict[int, tuple[str, float]]
    model_id: str
    vocabulary: tuple[str, ...]


def zero_shot_labels(graph: SceneGraph, model_id: str, *, encoder: TextEncoder | None = None,
                     vocabulary: tuple[str, ...] = DEFAULT_VOCABULARY) -> ZeroShotLabels:
    """The best word of `vocabulary` for every node embedded with `model_id` (module docstring);
    the text encoder is `encoder` or the one registered for `model_id`."""
    ids, vectors = graph.embedding_matrix(model_id)
    enc = encoder if encoder is not None else resolve_text_encoder(model_id, dim=graph.embedding_dims.get(model_id))
    words = list(dict.fromkeys(vocabulary))
    sims = vectors @ encode_texts(enc, words).T  # [n, n_words]
    best = sims.argmax(1) if len(ids) else np.zeros(0, np.int64)
    labels = {int(i): (words[b], float(sims[k, b])) for k, (i, b) in enumerate(zip(ids, best))}
    return ZeroShotLabels(labels, model_id, tuple(words))
