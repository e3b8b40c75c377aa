"""Small hand-built scene graphs and a deterministic word-table text encoder for the query tests.

`WordEncoder` is a real `TextEncoder` registered through the plugin API (not a mock): each known word
has a fixed unit vector (a basis vector), unknown words get a fixed pseudo-random one (seeded by the
word's CRC32), and a text embeds as the normalised sum of its words' vectors (a bag of words, the
very effect the paper's Chain-of-Retrieval overcomes).
"""

from __future__ import annotations

import re
import zlib

import numpy as np
import pytest

from lego_graph.encoders import register_text_encoder, unregister_text_encoder
from lego_graph.model import Edge, Node, SceneGraph

MODEL = "words"  # the model id the kitchen graph is embedded with
DIM = 32
VOCAB = ("rolling", "pin", "pitcher", "handle", "mug", "body", "cardboard", "box", "bicycle",
         "flowerpot", "dried", "flower", "table", "wheel", "pot", "lid", "spout", "saddle")


class WordEncoder:
    """``model_id = "words"`` (or ``"words:<dim>"``) -> bag-of-words vectors of `dim` dimensions."""

    def __init__(self, dim: int = DIM, model_id: str = MODEL) -> None:
        self.dim, self.model_id = dim, model_id
        self.calls = 0

    def word(self, w: str) -> np.ndarray:
        v = np.zeros(self.dim, np.float32)
        if w in VOCAB and VOCAB.index(w) < self.dim:
            v[VOCAB.index(w)] = 1.0
        else:
            v = np.random.default_rng(zlib.crc32(w.encode())).standard_normal(self.dim).astype(np.float32)
        return v / np.linalg.norm(v)

    def encode(self, texts):
        self.calls += 1
        out = np.zeros((len(texts), self.dim), np.float32)
        for i, t in enumerate(texts):
            words = re.findall(r"[a-z]+", t.lower()) or ["<empty>"]
            out[i] = sum(self.word(w) for w in words)
            out[i] /= np.linalg.norm(out[i])
        return out


def register_words() -> None:
    register_text_encoder(MODEL, lambda arg: WordEncoder(int(arg) if arg else DIM,
                                                         MODEL if arg is None else f"{MODEL}:{arg}"))


def unregister_words() -> None:
    unregister_text_encoder(MODEL)


@pytest.fixture(autouse=True)
def words():
    """The word encoder registered for each test of a module that imports this fixture."""
    register_words()
    yield
    unregister_words()


def mix(*parts: tuple[float, str]) -> np.ndarray:
    """A node embedding as a weighted sum of word-table texts, e.g. ``mix((1, "handle"), (.5, "pitcher"))``."""
    enc = WordEncoder()
    v = sum(w * enc.encode([t])[0] for w, t in parts)
    return (v / np.linalg.norm(v)).astype(np.float32)


def unit_with_cos(q: np.ndarray, c: float, k: int) -> np.ndarray:
    """A unit vector whose cosine with unit `q` is `c`, its other part along basis axis `k` (k must
    be orthogonal to `q`)."""
    e = np.zeros_like(q)
    e[k] = 1.0
    e = e - (e @ q) * q
    e /= np.linalg.norm(e)
    return (c * q + np.sqrt(max(0.0, 1 - c * c)) * e).astype(np.float32)


def kitchen() -> SceneGraph:
    """Two pitchers, one beside a rolling pin, a mug; three handles at level 2.

    ====  =====  ======================  ===========================================
    id    level  label                   embedding
    ====  =====  ======================  ===========================================
    1     1      rolling pin             "rolling pin"
    2     1      pitcher (by the pin)    "pitcher"
    3     1      pitcher (far away)      "pitcher"
    4     1      mug                     "mug"
    11    2      handle of pitcher 2     handle + 0.6 pitcher (context bleeds in)
    12    2      body of pitcher 2       body + 0.5 pitcher
    13    2      handle of pitcher 3     "handle"
    14    2      handle of the mug       handle + 0.2 mug
    ====  =====  ======================  ===========================================

    adj: 1-2 (the pitcher beside the rolling pin), 3-4, 11-12 (siblings touch).
    Flat "handle" ranks 13 (1.0) > 14 (0.98) >= 0.9 > 11 (0.86): the handle asked for in "the handle
    of the pitcher beside the rolling pin" is not even returned; the chain finds it.
    """
    spec = [
        (1, 1, None, "rolling pin", mix((1, "rolling pin"))),
        (2, 1, None, "pitcher", mix((1, "pitcher"))),
        (3, 1, None, "pitcher", mix((1, "pitcher"))),
        (4, 1, None, "mug", mix((1, "mug"))),
        (11, 2, 2, "handle", mix((1, "handle"), (0.6, "pitcher"))),
        (12, 2, 2, "body", mix((1, "body"), (0.5, "pitcher"))),
        (13, 2, 3, "handle", mix((1, "handle"))),
        (14, 2, 4, "handle", mix((1, "handle"), (0.2, "mug"))),
    ]
    nodes = [Node(id=i, level=l, parent=p, label=lab, embeddings={MODEL: v}) for i, l, p, lab, v in spec]
    edges = [Edge(1, 2, "adj"), Edge(3, 4, "adj"), Edge(11, 12, "adj")]
    return SceneGraph(nodes, edges)


def garage(model: str = MODEL, dim: int = DIM) -> SceneGraph:
    """A bicycle (its wheel and saddle at level 2) beside a cardboard box; node embeddings are the
    word-table embeddings of their labels (with `model`'s id and `dim` dimensions)."""
    enc = WordEncoder(dim, model)
    spec = [(1, 1, None, "bicycle"), (2, 1, None, "cardboard box"), (3, 2, 1, "wheel"), (4, 2, 1, "saddle")]
    nodes = [Node(id=i, level=lv, parent=p, label=lab, embeddings={model: enc.encode([lab])[0]})
             for i, lv, p, lab in spec]
    return SceneGraph(nodes, [Edge(1, 2, "adj"), Edge(3, 4, "adj")])
