"""FAISS inner-product indexes over node embeddings.

One `NodeIndex` per (version, embedding model). Vectors are unit rows, so inner product = cosine
similarity (the score of Supp A.3 and Supp B). Below `exact_threshold` vectors the index is exact
(`IndexFlatIP`); above it, HNSW (`IndexHNSWFlat`, inner-product metric) which needs no training and
keeps recall high at 1M vectors. Search can be restricted to some levels: a per-level sub-index is
built lazily for each level set asked for (small: levels are few), so a level-restricted search is as
fast as an unrestricted one.

`to_bytes` / `from_bytes` serialise with `faiss.serialize_index` plus the ids and levels; the store
keeps a SHA-256 checksum beside the blob and rebuilds from the embeddings when it does not match.
"""

from __future__ import annotations

import hashlib
import io
from collections.abc import Iterable
from dataclasses import dataclass

import faiss
import numpy as np

from lego_graph.errors import DimensionMismatch, IndexError_

__all__ = ["IndexParams", "NodeIndex", "normalise_rows"]


def normalise_rows(x: np.ndarray) -> np.ndarray:
    """float32 ``[n, d]`` with unit rows (zero rows stay zero)."""
    x = np.ascontiguousarray(x, dtype=np.float32)
    if x.ndim == 1:
        x = x[None]
    norm = np.linalg.norm(x, axis=1, keepdims=True)
    return x / np.where(norm > 0, norm, 1.0)


@dataclass(frozen=True)
class IndexParams:
    exact_threshold: int = 50_000  # at or below: IndexFlatIP; above: HNSW
    hnsw_m: int = 32  # graph degree
    ef_construction: int = 80
    ef_search: int = 128


class NodeIndex:
    """Cosine search over ``vectors [n, d]`` of nodes ``ids [n]`` at ``levels [n]``."""

    def __init__(self, ids: np.ndarray, vectors: np.ndarray, levels: np.ndarray,
                 params: IndexParams = IndexParams(), *, _index: "faiss.Index | None" = None) -> None:
        ids = np.ascontiguousarray(ids, dtype=np.int64).reshape(-1)
        levels = np.ascontiguousarray(levels, dtype=np.int64).reshape(-1)
        vectors = normalise_rows(vectors) if len(ids) else np.zeros((0, vectors.shape[-1] if vectors.ndim == 2 else 0), np.float32)
        if not (len(ids) == len(levels) == vectors.shape[0]):
            raise IndexError_(f"{len(ids)} ids, {len(levels)} levels and {vectors.shape[0]} vectors: they must match")
        self.ids, self.levels, self.vectors, self.params = ids, levels, vectors, params
        self.dim = int(vectors.shape[1])
        self._index = _index if _index is not None else self._build(vectors)
        self._by_levels: dict[tuple[int, ...], tuple[np.ndarray, "faiss.Index"]] = {}
        self._order = np.argsort(ids, kind="stable")

    def _build(self, vectors: np.ndarray) -> "faiss.Index":
        if len(vectors) > self.params.exact_threshold:
            index = faiss.IndexHNSWFlat(self.dim, self.params.hnsw_m, faiss.METRIC_INNER_PRODUCT)
            index.hnsw.efConstruction = self.params.ef_construction
            index.hnsw.efSearch = self.params.ef_search
        else:
            index = faiss.IndexFlatIP(self.dim)
        if len(vectors):
            index.add(vectors)
        return index

    def __len__(self) -> int:
        return len(self.ids)

    @property
    def exact(self) -> bool:
        return isinstance(self._index, faiss.IndexFlatIP)

    def _sub(self, levels: tuple[int, ...]) -> tuple[np.ndarray, "faiss.Index"]:
        if levels not in self._by_levels:
            rows = np.flatnonzero(np.isin(self.levels, levels))
            if len(rows) == len(self.ids):
                self._by_levels[levels] = (np.arange(len(self.ids)), self._index)
            else:
                sub = self._build(self.vectors[rows])
                self._by_levels[levels] = (rows, sub)
        return self._by_levels[levels]

    def search(self, queries: np.ndarray, k: int, levels: Iterable[int] | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Top-k nodes per query: ``(ids [q, k] int64, scores [q, k] float32)``, best first.

        `queries` is ``[d]`` or ``[q, d]`` (normalised here). Fewer than k results are padded with
        id -1 and score -inf. `levels` restricts the search to nodes at those levels.
        """
        q = normalise_rows(queries)
        if q.shape[1] != self.dim:
            raise DimensionMismatch(f"query vectors have {q.shape[1]} dimensions, the index has {self.dim}")
        if k < 1:
            raise IndexError_(f"k must be >= 1, got {k}")
        if levels is None:
            rows, index = np.arange(len(self.ids)), self._index
        else:
            rows, index = self._sub(tuple(sorted(set(int(l) for l in levels))))
        out_ids = np.full((q.shape[0], k), -1, np.int64)
        out_scores = np.full((q.shape[0], k), -np.inf, np.float32)
        if index.ntotal == 0:
            return out_ids, out_scores
        scores, pos = index.search(q, min(k, index.ntotal))
        found = pos >= 0
        n = pos.shape[1]
        out_ids[:, :n] = np.where(found, self.ids[rows[np.maximum(pos, 0)]], -1)
        out_scores[:, :n] = np.where(found, scores, -np.inf)
        return out_ids, out_scores

    def scores(self, query: np.ndarray, node_ids: np.ndarray) -> np.ndarray:
        """Exact cosine ``[m]`` of one query ``[d]`` with the given nodes (for re-scoring candidates)."""
        q = normalise_rows(query)[0]
        if q.shape[0] != self.dim:
            raise DimensionMismatch(f"query vector has {q.shape[0]} dimensions, the index has {self.dim}")
        pos = self._positions(node_ids)
        return self.vectors[pos] @ q

    def _positions(self, node_ids: np.ndarray) -> np.ndarray:
        node_ids = np.asarray(node_ids, dtype=np.int64)
        at = np.searchsorted(self.ids, node_ids, sorter=self._order)
        at = np.minimum(at, len(self.ids) - 1)
        pos = self._order[at]
        if len(node_ids) and (len(self.ids) == 0 or (self.ids[pos] != node_ids).any()):
            missing = node_ids[self.ids[pos] != node_ids] if len(self.ids) else node_ids
            raise IndexError_(f"nodes {missing[:5].tolist()} are not in the index")
        return pos

    # -- serialisation ------------------------------------------------------------------------------
    def to_bytes(self) -> bytes:
        buf = io.BytesIO()
        np.savez(buf, ids=self.ids, levels=self.levels, index=faiss.serialize_index(self._index),
                 params=np.array([self.params.exact_threshold, self.params.hnsw_m,
                                  self.params.ef_construction, self.params.ef_search], np.int64))
        return buf.getvalue()

    @staticmethod
    def checksum(blob: bytes) -> str:
        return hashlib.sha256(blob).hexdigest()

    @classmethod
    def from_bytes(cls, blob: bytes, vectors: np.ndarray) -> "NodeIndex":
        """Rebuild a serialised index; `vectors` are the embeddings it was built from (kept for
        level sub-indexes and exact re-scoring). Raises `IndexError_` when the blob is unreadable or
        does not match the vectors."""
        try:
            with np.load(io.BytesIO(blob), allow_pickle=False) as z:
                ids, levels, raw, p = z["ids"], z["levels"], z["index"], z["params"]
            index = faiss.deserialize_index(raw)
        except Exception as exc:  # faiss raises RuntimeError, numpy ValueError/OSError/KeyError
            raise IndexError_(f"serialised index is unreadable ({type(exc).__name__}: {exc})") from None
        if index.ntotal != len(ids) or index.d != np.asarray(vectors).shape[-1] or len(ids) != len(vectors):
            raise IndexError_(
                f"serialised index holds {index.ntotal} vectors of {index.d} dimensions, "
                f"the embeddings are {list(np.asarray(vectors).shape)}"
            )
        if isinstance(index, faiss.IndexHNSW):
            index.hnsw.efSearch = int(p[3])
        return cls(ids, vectors, levels, IndexParams(*(int(x) for x in p)), _index=index)
