"""Benchmark: node-embedding search, exact vs approximate (the store's `NodeIndex`), at 10k / 100k / 1M.

    python bench/bench_index.py [--quick] [--sizes 10000,100000,1000000] [--dim 512] [--dist clustered,uniform]
                                [--queries 200] [--hnsw]

Vectors (`lego_graph.synthetic`): *clustered* -- 4000 cluster centres grouped around 200 concept
directions, each vector a centre plus noise (cosine ~0.86 to its centre), like CLIP embeddings of
segments; queries are centres plus stronger noise (cosine ~0.78), so they sit between the data,
as text queries do. *uniform* -- unit vectors uniform on the sphere, queries too: the structureless
worst case, where nearest neighbours are barely nearer than anything else.

For each size and distribution: the exact search (`faiss.knn`, the kernel `IndexFlatIP` runs; no
build), and the approximate index the store builds above 100k vectors (`NodeIndex` with IVF-Flat:
~sqrt(n) lists, spherical k-means on 48 vectors per list, nprobe calibrated to recall@10 >= 0.95
on perturbed indexed vectors). Printed: build seconds (k-means + assignment + calibration), nlist,
the calibrated nprobe, recall@10 of the approximate top-10 against the exact top-10 on the
held-out queries, per-query milliseconds batched (all queries in one call, 2 threads) and one at a
time (p50 over `min(queries, 100)` single calls on one thread), and the serialised index size. When
the calibration finds no nprobe within 1/8 of the lists (uniform vectors) the index falls back to
exact search and says so. `--hnsw` also
builds the rejected HNSW (M=32, efConstruction=80; M=16, efConstruction=40) at sizes <= 100k.
Target (issue 2): approximate search at 1M <= 5 ms per query with recall@10 >= 0.95. Run the 1M
size alone (it needs ~8 GB of memory and minutes); `--quick` runs 10k and 100k with 100 queries.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time

import faiss
import numpy as np

from lego_graph.index import IndexParams, NodeIndex, normalise_rows
from lego_graph.synthetic import clustered_vectors, uniform_vectors


def data(dist: str, n: int, dim: int, queries: int) -> tuple[np.ndarray, np.ndarray]:
    if dist == "clustered":
        x, centres = clustered_vectors(n, dim, seed=0)
        q, _ = clustered_vectors(queries, dim, centres=centres, spread=0.8, seed=1)
        return x, q
    return uniform_vectors(n, dim, seed=0), uniform_vectors(queries, dim, seed=1)


def recall_at_10(found: np.ndarray, truth: np.ndarray) -> float:
    return float(np.mean([len(set(f.tolist()) & set(t.tolist())) / len(t) for f, t in zip(found, truth)]))


def per_query_ms(search, q: np.ndarray) -> tuple[float, float]:
    """(batched ms per query on all threads, p50 ms of single-query calls on one thread)."""
    start = time.perf_counter()
    search(q)
    batched = (time.perf_counter() - start) / len(q) * 1e3
    threads = faiss.omp_get_max_threads()
    faiss.omp_set_num_threads(1)  # one query per call: OpenMP start-up would dominate (and a server runs one per core)
    singles = []
    try:
        for row in q[: min(len(q), 100)]:
            start = time.perf_counter()
            search(row[None])
            singles.append((time.perf_counter() - start) * 1e3)
    finally:
        faiss.omp_set_num_threads(threads)
    return batched, statistics.median(singles)


def run(dist: str, n: int, dim: int, queries: int, hnsw: bool) -> None:
    x, q = data(dist, n, dim, queries)
    q = normalise_rows(q)
    ids, levels = np.arange(n), np.ones(n, np.int64)
    exact_b, exact_1 = per_query_ms(lambda v: faiss.knn(v, x, 10, metric=faiss.METRIC_INNER_PRODUCT), q)
    _, truth = faiss.knn(q, x, 10, metric=faiss.METRIC_INNER_PRODUCT)
    print(f"{dist:9s} n={n:>8d}  exact   : build 0.0 s, {exact_b:7.2f} ms/query batched, {exact_1:7.2f} ms single")
    start = time.perf_counter()
    index = NodeIndex(ids, x, levels, IndexParams(exact_threshold=0))
    build = time.perf_counter() - start
    found = index.search(q, 10)[0]
    ivf_b, ivf_1 = per_query_ms(lambda v: index.search(v, 10), q)
    blob = index.to_bytes()
    what = (f"nlist {len(index._centroids)}, nprobe {index.nprobe}" if index.kind == "ivf"
            else "no cluster structure: fell back to exact")
    print(f"{dist:9s} n={n:>8d}  IVF-Flat: build {build:5.1f} s, {what}, "
          f"recall@10 {recall_at_10(found, truth):.3f}, {ivf_b:7.2f} ms/query batched, {ivf_1:7.2f} ms single, "
          f"stored {len(blob) / 1e6:.1f} MB (vectors {x.nbytes / 1e6:.0f} MB)")
    del index
    if hnsw and n <= 100_000:
        for m, efc in ((32, 80), (16, 40)):
            h = faiss.IndexHNSWFlat(dim, m, faiss.METRIC_INNER_PRODUCT)
            h.hnsw.efConstruction = efc
            start = time.perf_counter()
            h.add(x)
            build = time.perf_counter() - start
            for ef in (64, 128):
                h.hnsw.efSearch = ef
                hb, h1 = per_query_ms(lambda v: h.search(v, 10), q)
                print(f"{dist:9s} n={n:>8d}  HNSW M={m} efC={efc} efS={ef}: build {build:5.1f} s, "
                      f"recall@10 {recall_at_10(h.search(q, 10)[1], truth):.3f}, {hb:.2f} ms/query batched, {h1:.2f} ms single")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="10k and 100k vectors, 100 queries")
    ap.add_argument("--sizes", default=None, help="comma-separated sizes (default 10000,100000,1000000)")
    ap.add_argument("--dim", type=int, default=512)
    ap.add_argument("--dist", default="clustered,uniform", help="clustered and/or uniform")
    ap.add_argument("--queries", type=int, default=None, help="held-out queries (default 200; quick 100)")
    ap.add_argument("--hnsw", action="store_true", help="also time HNSW at sizes <= 100k")
    args = ap.parse_args()
    sizes = [int(s) for s in (args.sizes or ("10000,100000" if args.quick else "10000,100000,1000000")).split(",")]
    queries = args.queries or (100 if args.quick else 200)
    print(f"# bench_index: {args.dim}-d, {queries} queries; {platform.processor() or platform.machine()}, "
          f"{os.cpu_count()} CPUs, faiss {faiss.__version__} with {faiss.omp_get_max_threads()} threads")
    for n in sizes:
        for dist in args.dist.split(","):
            run(dist, n, args.dim, queries, args.hnsw)


if __name__ == "__main__":
    main()
