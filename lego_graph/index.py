"""FAISS inner-product indexes over node embeddings.

One `NodeIndex` per (version, embedding model). Vectors are unit rows, so inner product = cosine
similarity (the score of Supp A.3 and Supp B). The paper is silent on indexing; the choices here
were measured with ``bench/bench_index.py`` (512-d, a loaded 2-core machine; clustered = CLIP-like
vectors around 4000 centres, see `lego_graph.synthetic`):

- At or below `IndexParams.exact_threshold` vectors (20k) the index is exact (`IndexFlatIP`): no
  build at all, ~3 ms per query one at a time at 20k (an exact scan of 100k vectors costs 15-20 ms
  per single query on one core: too slow for the query engine's 5 ms target at 100k nodes).
- Above it, IVF-Flat: a spherical k-means coarse quantiser with ``nlist`` ~ sqrt(n) lists (a power
  of two), trained on ``train_per_list`` sampled vectors per list; vectors are scored exactly within
  the ``nprobe`` lists nearest the query. Build (2 idle cores): 1.3 s at 100k, 30 s at 1M
  (k-means and assigning every vector to its list); at 1M clustered: recall@10 0.977, 0.2 ms per
  query batched, 1.4 ms one at a time (exact: 13.7 and 132 ms). HNSW was rejected for its build time: 59 s per 100k vectors with M=32,
  efConstruction=80 (recall 1.0), 33 s with M=16, efConstruction=40 (recall 0.97 at efSearch 128),
  so 10-20 minutes at 1M. ``nprobe`` is *calibrated* at build time: the smallest power of two
  whose recall@10 against exact search reaches ``target_recall`` on queries made from the indexed
  vectors themselves (each a sampled vector plus noise of norm 1, cosine ~0.7 to it). On clustered
  embeddings that is 1-2 lists. When more than 1/8 of the lists would be needed (structureless
  vectors: uniform on the sphere need all of them), the index falls back to exact search, which is
  then both faster (BLAS beats scanning inverted lists: 8 ms vs 46 ms per query at 100k) and exact:
  never silently wrong, never slower than exact.
- Search can be restricted to some levels. A level set holding at most `exact_threshold` vectors
  is searched exactly over its rows (a sub-index built once per level set); a larger one searches
  the IVF with a bitmap selector and ``nprobe`` scaled by ``n / n_selected``.

Serialisation (`to_bytes` / `from_bytes`) stores what is expensive to recompute, not the vectors,
which the database already holds: ids, levels and parameters, plus for IVF the centroids, each
vector's list and the calibrated ``nprobe``; loading re-fills the inverted lists from the embeddings
without re-assigning them (2.5 MB at 100k, 22 MB at 1M, against 205 MB / 2 GB of vectors). The
store keeps each index with a SHA-256 `checksum`; it builds exact ones at commit and, by default,
approximate ones at the first query of a version, which stores them (`Store.commit`'s
``build_index``: an IVF costs ~4 s at 100k and ~2 minutes at 1M, which a commit need not pay for a
version nobody queries); a missing or corrupt index is rebuilt from the embeddings, with a warning.
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import json
from collections.abc import Iterable
from dataclasses import dataclass

import faiss
import numpy as np

from lego_graph.errors import DimensionMismatch, IndexError_

__all__ = ["IndexParams", "NodeIndex", "normalise_rows"]

_CALIBRATION_QUERIES = 256
_CALIBRATION_K = 10
_MAX_SCAN = 8  # IVF is kept only if the calibrated nprobe scans at most 1/8 of the lists


def normalise_rows(x: np.ndarray) -> np.ndarray:
    """float32 ``[n, d]`` with unit rows (zero rows stay zero)."""
    x = np.ascontiguousarray(x, dtype=np.float32)
    if x.ndim == 1:
        x = x[None]
    norm = np.linalg.norm(x, axis=1, keepdims=True)
    return x / np.where(norm > 0, norm, 1.0)


@dataclass(frozen=True)
class IndexParams:
    exact_threshold: int = 20_000  # at or below: exact IndexFlatIP; above: IVF-Flat
    nlist: int = 0  # IVF lists; 0 = the power of two nearest sqrt(n)
    nprobe: int = 0  # lists searched per query; 0 = calibrated at build to reach target_recall
    target_recall: float = 0.95  # recall@10 against exact search that the calibration aims for
    train_per_list: int = 48  # k-means training vectors per list (sampled)
    kmeans_iters: int = 10
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("exact_threshold", "nlist", "nprobe", "train_per_list", "kmeans_iters", "seed"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 0:
                raise IndexError_(f"IndexParams.{name} must be an int >= 0, got {value!r}")
        if not 0 < self.target_recall <= 1:
            raise IndexError_(f"IndexParams.target_recall must be in (0, 1], got {self.target_recall!r}")
        if self.train_per_list < 1 or self.kmeans_iters < 1:
            raise IndexError_("IndexParams.train_per_list and kmeans_iters must be >= 1")

    def kind_for(self, n: int) -> str:
        """``"flat"`` or ``"ivf"``: the index kind built over `n` vectors."""
        return "ivf" if n > self.exact_threshold else "flat"

    def nlist_for(self, n: int) -> int:
        if self.nlist:
            return max(1, min(self.nlist, n))
        return max(1, min(n, 1 << int(round(np.log2(max(np.sqrt(n), 1.0))))))


@dataclass(frozen=True)
class _Restricted:
    """A search restricted to some levels: index positions -> rows of `NodeIndex.ids`."""

    rows: np.ndarray  # [ntotal of `index`] row of each index position
    index: "faiss.Index"
    n: int  # vectors that can be returned
    search_params: "faiss.SearchParameters | None" = None
    keep_alive: tuple = ()  # the selector and its bitmap, referenced by search_params


def _recall(found: np.ndarray, truth: np.ndarray) -> float:
    """Mean fraction of each row of `truth` ([q, k] positions) present in the same row of `found`."""
    hits = (found[:, :, None] == truth[:, None, :]).any(1) & (truth >= 0)
    return float(hits.sum() / max(1, (truth >= 0).sum()))


class NodeIndex:
    """Cosine search over ``vectors [n, d]`` of nodes ``ids [n]`` at ``levels [n]``."""

    def __init__(self, ids: np.ndarray, vectors: np.ndarray, levels: np.ndarray,
                 params: IndexParams = IndexParams(), *, _state: dict | None = None) -> None:
        ids = np.ascontiguousarray(ids, dtype=np.int64).reshape(-1)
        levels = np.ascontiguousarray(levels, dtype=np.int64).reshape(-1)
        vectors = np.asarray(vectors)
        if vectors.ndim != 2:
            raise DimensionMismatch(f"vectors must have shape [n, d], got {list(vectors.shape)}")
        if not (len(ids) == len(levels) == vectors.shape[0]):
            raise IndexError_(f"{len(ids)} ids, {len(levels)} levels and {vectors.shape[0]} vectors: they must match")
        if not isinstance(params, IndexParams):
            raise IndexError_(f"params must be IndexParams, got {type(params).__name__}")
        self.ids, self.levels, self.params = ids, levels, params
        self.dim = int(vectors.shape[1])
        self._raw, self._vectors, self._faiss = vectors, None, None
        self.kind = params.kind_for(len(ids)) if _state is None else _state["kind"]
        self.nprobe = 0
        self._centroids = self._assign = None
        if self.kind == "ivf":
            if _state is None:
                self._train()
            else:
                self._centroids, self._assign, self.nprobe = _state["centroids"], _state["assign"], _state["nprobe"]
            self._faiss = self._ivf(self._centroids, self._assign)
            if _state is None and not params.nprobe:
                self.nprobe = self._calibrate()
            if self.nprobe:
                self._faiss.nprobe = self.nprobe
            else:  # no cluster structure to exploit: exact search is faster than scanning most lists
                self.kind, self._faiss, self._centroids, self._assign = "flat", None, None, None
        self._by_levels: dict[tuple[int, ...], _Restricted] = {}
        self._order = np.argsort(ids, kind="stable")

    @property
    def vectors(self) -> np.ndarray:
        """``[n, d]`` float32 unit rows (normalised on first use: a flat index costs nothing until searched)."""
        if self._vectors is None:
            self._vectors = normalise_rows(self._raw) if len(self.ids) else np.zeros((0, self.dim), np.float32)
            self._raw = None
        return self._vectors

    @property
    def _index(self) -> "faiss.Index":
        if self._faiss is None:
            self._faiss = self._flat(self.vectors)
        return self._faiss

    # -- building ----------------------------------------------------------------------------------
    def _flat(self, vectors: np.ndarray) -> "faiss.Index":
        index = faiss.IndexFlatIP(self.dim)
        if len(vectors):
            index.add(vectors)
        return index

    def _train(self) -> None:
        """Spherical k-means on a sample -> centroids ``[nlist, d]``; every vector's nearest list."""
        n, p = len(self.ids), self.params
        nlist = p.nlist_for(n)
        rng = np.random.default_rng(p.seed)
        n_train = min(n, p.train_per_list * nlist)
        sample = self.vectors[np.sort(rng.choice(n, n_train, replace=False))] if n_train < n else self.vectors
        kmeans = faiss.Kmeans(self.dim, nlist, niter=p.kmeans_iters, seed=p.seed, spherical=True,
                              min_points_per_centroid=1, max_points_per_centroid=p.train_per_list + 1)
        kmeans.train(np.ascontiguousarray(sample))
        self._centroids = np.ascontiguousarray(kmeans.centroids, dtype=np.float32)
        _, assign = kmeans.index.search(self.vectors, 1)
        self._assign = assign.reshape(-1).astype(np.int32)
        self.nprobe = min(p.nprobe, nlist) if p.nprobe else 0

    def _ivf(self, centroids: np.ndarray, assign: np.ndarray) -> "faiss.Index":
        """IVF-Flat over `self.vectors` with the given centroids and list of each vector (no re-assignment)."""
        quantizer = faiss.IndexFlatIP(self.dim)
        quantizer.add(np.ascontiguousarray(centroids, dtype=np.float32))
        ivf = faiss.IndexIVFFlat(quantizer, self.dim, len(centroids), faiss.METRIC_INNER_PRODUCT)
        lists = np.ascontiguousarray(assign, dtype=np.int64)
        ivf.add_core(len(self.vectors), faiss.swig_ptr(self.vectors), None, faiss.swig_ptr(lists))
        return ivf

    def _calibrate(self) -> int:
        """The smallest nprobe (a power of two, or the limit) whose recall@10 on perturbed indexed vectors reaches the
        target, or 0 when more than 1/`_MAX_SCAN` of the lists would be needed (an index of fewer
        than `_MAX_SCAN` lists, too small for speed to matter, may use all of them)."""
        n, nlist = len(self.ids), len(self._centroids)
        rng = np.random.default_rng(self.params.seed + 1)
        rows = rng.choice(n, min(n, _CALIBRATION_QUERIES), replace=False)
        noise = rng.standard_normal((len(rows), self.dim)).astype(np.float32) / np.float32(np.sqrt(self.dim))
        q = normalise_rows(self.vectors[rows] + noise)
        k = min(_CALIBRATION_K, n)
        _, truth = faiss.knn(q, self.vectors, k, metric=faiss.METRIC_INNER_PRODUCT)
        limit = nlist // _MAX_SCAN if nlist >= _MAX_SCAN else nlist
        for nprobe in sorted({1 << b for b in range(limit.bit_length()) if 1 << b < limit} | {limit}):
            self._index.nprobe = nprobe
            _, found = self._index.search(q, k)
            if _recall(found, truth) >= self.params.target_recall:
                return nprobe
        return 0

    def __len__(self) -> int:
        return len(self.ids)

    @property
    def exact(self) -> bool:
        return self.kind == "flat"

    # -- search ------------------------------------------------------------------------------------
    def _sub(self, levels: tuple[int, ...]) -> "_Restricted":
        """How to search a level set (built once per set)."""
        if levels not in self._by_levels:
            mask = np.isin(self.levels, levels)
            rows = np.flatnonzero(mask)
            if len(rows) == len(self.ids):
                entry = _Restricted(np.arange(len(self.ids)), self._index, len(rows))
            elif self.kind == "flat" or len(rows) <= self.params.exact_threshold:
                entry = _Restricted(rows, self._flat(self.vectors[rows]), len(rows))
            else:
                bitmap = np.packbits(mask, bitorder="little")
                selector = faiss.IDSelectorBitmap(len(mask), faiss.swig_ptr(bitmap))
                nprobe = min(len(self._centroids), int(np.ceil(self.nprobe * len(mask) / len(rows))))
                entry = _Restricted(np.arange(len(self.ids)), self._index, len(rows),
                                    faiss.SearchParametersIVF(sel=selector, nprobe=nprobe), (selector, bitmap))
            self._by_levels[levels] = entry
        return self._by_levels[levels]

    def search(self, queries: np.ndarray, k: int, levels: Iterable[int] | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Top-k nodes per query: ``(ids [q, k] int64, scores [q, k] float32)``, best first.

        `queries` is ``[d]`` or ``[q, d]`` (normalised here). Fewer than k results are padded with
        id -1 and score -inf. `levels` restricts the search to nodes at those levels.
        """
        q = normalise_rows(queries)
        if q.shape[1] != self.dim:
            raise DimensionMismatch(f"query vectors have {q.shape[1]} dimensions, the index has {self.dim}")
        if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 1:
            raise IndexError_(f"k must be an int >= 1, got {k!r}")
        if levels is None:
            how = _Restricted(np.arange(len(self.ids)), self._index, len(self.ids))
        else:
            how = self._sub(tuple(sorted({int(lv) for lv in levels})))
        out_ids = np.full((q.shape[0], k), -1, np.int64)
        out_scores = np.full((q.shape[0], k), -np.inf, np.float32)
        if how.n == 0:
            return out_ids, out_scores
        kk = min(int(k), how.n)
        scores, pos = how.index.search(q, kk, params=how.search_params)
        found = pos >= 0
        out_ids[:, :kk] = np.where(found, self.ids[how.rows[np.maximum(pos, 0)]], -1)
        out_scores[:, :kk] = np.where(found, scores, -np.inf)
        return out_ids, out_scores

    def scores(self, query: np.ndarray, node_ids: np.ndarray) -> np.ndarray:
        """Exact cosine ``[m]`` of one query ``[d]`` with the given nodes (for re-scoring candidates)."""
        q = normalise_rows(query)[0]
        if q.shape[0] != self.dim:
            raise DimensionMismatch(f"query vector has {q.shape[0]} dimensions, the index has {self.dim}")
        pos = self._positions(node_ids)
        return self.vectors[pos] @ q

    def _positions(self, node_ids: np.ndarray) -> np.ndarray:
        node_ids = np.asarray(node_ids, dtype=np.int64).reshape(-1)
        if not len(node_ids):
            return np.zeros(0, np.int64)
        if not len(self.ids):
            raise IndexError_(f"nodes {node_ids[:5].tolist()} are not in the index (it is empty)")
        at = np.minimum(np.searchsorted(self.ids, node_ids, sorter=self._order), len(self.ids) - 1)
        pos = self._order[at]
        if (self.ids[pos] != node_ids).any():
            raise IndexError_(f"nodes {node_ids[self.ids[pos] != node_ids][:5].tolist()} are not in the index")
        return pos

    # -- serialisation -----------------------------------------------------------------------------
    def to_bytes(self) -> bytes:
        """A compact, pickle-free blob (npz): kind, parameters, ids, levels and, for IVF, the
        centroids, each vector's list and nprobe. The vectors are not included."""
        buf = io.BytesIO()
        arrays = {"ids": self.ids, "levels": self.levels,
                  "meta": np.frombuffer(json.dumps({"kind": self.kind, "dim": self.dim, "nprobe": self.nprobe,
                                                    "params": dataclasses.asdict(self.params)}).encode(), np.uint8)}
        if self.kind == "ivf":
            arrays.update(centroids=self._centroids, assign=self._assign)
        np.savez(buf, **arrays)
        return buf.getvalue()

    @staticmethod
    def checksum(blob: bytes) -> str:
        return hashlib.sha256(blob).hexdigest()

    @classmethod
    def from_bytes(cls, blob: bytes, vectors: np.ndarray) -> "NodeIndex":
        """Rebuild a serialised index over `vectors` ``[n, d]``, the embeddings it was built from (in
        the order of its ids). Raises `IndexError_` when the blob is unreadable or does not fit them."""
        try:
            with np.load(io.BytesIO(blob), allow_pickle=False) as z:
                ids, levels = z["ids"], z["levels"]
                meta = json.loads(z["meta"].tobytes().decode())
                kind, dim, nprobe = meta["kind"], int(meta["dim"]), int(meta["nprobe"])
                params = IndexParams(**meta["params"])
                centroids = z["centroids"] if kind == "ivf" else None
                assign = z["assign"] if kind == "ivf" else None
        except Exception as exc:  # numpy raises ValueError/OSError/KeyError/BadZipFile, json ValueError
            raise IndexError_(f"serialised index is unreadable ({type(exc).__name__}: {exc})") from None
        vectors = np.asarray(vectors)
        if kind not in ("flat", "ivf") or vectors.ndim != 2 or len(ids) != len(vectors) or dim != vectors.shape[1] \
                or len(levels) != len(ids):
            raise IndexError_(
                f"serialised {kind} index holds {len(ids)} ids of {dim} dimensions, the embeddings are "
                f"{list(vectors.shape)}"
            )
        state = {"kind": kind}
        if kind == "ivf":
            if centroids.ndim != 2 or centroids.shape[1] != dim or assign.shape != (len(ids),) \
                    or (len(assign) and (assign.min() < 0 or assign.max() >= len(centroids))) \
                    or not 1 <= nprobe <= len(centroids):
                raise IndexError_("serialised IVF index has inconsistent centroids, list assignments or nprobe")
            state.update(centroids=centroids.astype(np.float32), assign=assign.astype(np.int32), nprobe=nprobe)
        return cls(ids, vectors, levels, params, _state=state)
