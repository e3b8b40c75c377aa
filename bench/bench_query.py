"""Benchmark: query latency (flat Supp B, Chain-of-Retrieval Supp A.3) and the beam-width sweep.

    python bench/bench_query.py [--quick] [--sizes 10000,100000,1000000] [--dim 512] [--queries 300]
    python bench/bench_query.py --sweep-only

1. **Latency.** Graphs of n nodes with realistic degrees (`lego_graph.synthetic.random_graph`):
   8 levels, mean fan-out 4.5 (the middle of 3-6), ~5 adjacency edges per node between same-level
   nodes; embeddings are `--dim`-dimensional unit vectors drifting from parent to child (parts
   resemble their object). The index is the
   one the store builds (`NodeIndex`: exact up to 100k vectors, IVF above; `--exact-threshold`). A chain query (K = 5,
   T = 3, adj then hier) follows a random real path v1 -adj-> v2 -hier-> v3 and uses noisy copies
   of their embeddings as E_o, so candidate sets are those of a real query; a flat query is a noisy
   copy of a random node's embedding. Text encoding is excluded. Prints build seconds, p50/p95
   milliseconds per query, and the p50 of the entry step's index search alone (top-K over all nodes).
2. **Beam sweep** (the default K): crafted confusable scenes -- 40 objects, with 2, 4 or 8
   instances of each object class, each object with 2-4 parts drawn from 6 part classes shared
   across objects ("handle" on mugs and pitchers), ~3 adjacent objects per object; embeddings are
   class prototypes, plus half the object's prototype in its parts (context bleeding), plus noise.
   A query "the P of the O beside the A" is drawn from a real triple; an answer is right when it
   is a P-part of an O-object adjacent to an A-object. Prints accuracy and latency per K.

Timings depend on the machine (report them with the command line and the CPU).
"""

from __future__ import annotations

import argparse
import os
import platform
import time

import faiss
import numpy as np

from lego_graph.index import IndexParams, NodeIndex
from lego_graph.model import NodeTable, SceneGraph
from lego_graph.query import beam_search, flat
from lego_graph.synthetic import random_graph

MODEL = "bench"


def table(ids, level, parent, vectors) -> NodeTable:
    n = len(ids)
    z3 = np.zeros((n, 3))
    return NodeTable(
        ids=ids, level=level, parent=parent, centroid=z3, radius=np.zeros(n), bbox_min=z3, bbox_max=z3,
        n_gaussians=np.zeros(n, np.int64), member_offsets=np.zeros(n + 1, np.int64),
        members=np.zeros(0, np.uint32), embeddings={MODEL: (ids, vectors)},
        view_offsets=np.zeros(n + 1, np.int64), view_ids=np.zeros(0, np.int64),
        view_scores=np.zeros(0), view_names=[], label=[None] * n, caption=[None] * n,
        score=np.full(n, np.nan), attrs=[{} for _ in range(n)],
    )


def unit(x: np.ndarray) -> np.ndarray:
    return (x / np.linalg.norm(x, axis=-1, keepdims=True)).astype(np.float32)


def make_graph(n: int, dim: int) -> SceneGraph:
    """`lego_graph.synthetic.random_graph` with mean fan-out 4.5 (the middle of 3-6) over 8 levels and
    2.5 adj pairs per node (~5 adj edges at each node)."""
    return random_graph(n, 8, dim, branching=4.5, adj_per_node=2.5, gaussians_per_leaf=2, views_per_node=1,
                        model_id=MODEL)


def chain_queries(g: SceneGraph, vectors: np.ndarray, count: int, rng, noise: float = 0.5) -> list[np.ndarray]:
    """E_o for `count` real paths v1 -adj-> v2 -hier-> v3 (noisy copies of the node embeddings)."""
    out = []
    adj = g.adjacency()
    while len(out) < count:
        a, b = adj[rng.integers(len(adj))]
        kids = g.descendants(int(b), 1)
        if not kids:
            continue
        c = kids[rng.integers(len(kids))]
        q = vectors[[a, b, c]] + noise * rng.standard_normal((3, vectors.shape[1])) / np.sqrt(vectors.shape[1])
        out.append(unit(q))
    return out


def percentiles(times: list[float]) -> tuple[float, float]:
    ms = np.array(times) * 1e3
    return float(np.percentile(ms, 50)), float(np.percentile(ms, 95))


def bench_latency(n: int, dim: int, queries: int, threads: int | None, params: IndexParams) -> None:
    rng = np.random.default_rng(1)
    t0 = time.perf_counter()
    g = make_graph(n, dim)
    t_graph = time.perf_counter() - t0
    ids, vectors = g.embedding_matrix(MODEL)
    t0 = time.perf_counter()
    index = NodeIndex(ids, vectors, g.level_of(ids), params)
    t_index = time.perf_counter() - t0
    stats = g.stats()
    deg = 2 * stats["n_edges"]["adj"] / len(g)
    build_threads = faiss.omp_get_max_threads()
    if threads:
        faiss.omp_set_num_threads(threads)
    chains = chain_queries(g, vectors, queries, rng)
    flats = unit(vectors[rng.integers(0, len(g), queries)] + 0.5 * rng.standard_normal((queries, dim)) / np.sqrt(dim))
    for k in range(10):  # warm the lookups and the level sub-indexes (built once per level set)
        beam_search(g, chains[k % len(chains)], ["adj", "hier"], index=index, beam=5)
        flat(g, flats[k % len(flats)], index=index)
    t_beam, t_entry, t_flat, n_flat = [], [], [], []
    for q in chains:
        t0 = time.perf_counter()
        beam_search(g, q, ["adj", "hier"], index=index, beam=5)
        t_beam.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        index.search(q[0], 5)  # the entry step alone: top-K over every node
        t_entry.append(time.perf_counter() - t0)
    for q in flats:
        t0 = time.perf_counter()
        r = flat(g, q, index=index)
        t_flat.append(time.perf_counter() - t0)
        n_flat.append(len(r.results))
    b50, b95 = percentiles(t_beam)
    e50, _ = percentiles(t_entry)
    f50, f95 = percentiles(t_flat)
    print(f"{len(g):>9,d} nodes  levels {len(stats['levels'])}  adj/node {deg:4.1f}  d={dim}  index {index.kind:4s} "
          f"(graph {t_graph:5.1f} s, index {t_index:6.1f} s) | beam K=5 T=3: p50 {b50:6.2f} ms  p95 {b95:6.2f} ms "
          f"(entry search p50 {e50:6.2f} ms) | flat: p50 {f50:6.2f} ms  p95 {f95:6.2f} ms "
          f"({np.mean(n_flat):.1f} hits)", flush=True)
    faiss.omp_set_num_threads(build_threads)


def confusable_scene(rng, dim: int, noise: float, protos_obj, protos_part):
    """40 objects of ``len(protos_obj)`` classes with 2-4 parts each; parts carry half their object's
    prototype (context bleeding); ~3 adjacent objects per object; sibling parts touch."""
    n_obj, beta = 40, 0.5
    obj_cls = rng.permutation(np.arange(n_obj) % len(protos_obj))  # equal instance counts per class
    parent, vec, cls = [], [], []
    for o in range(n_obj):
        parent.append(-1)
        cls.append(("o", int(obj_cls[o])))
        vec.append(protos_obj[obj_cls[o]] + noise * unit(rng.standard_normal(dim)))
    for o in range(n_obj):
        for pc in rng.choice(len(protos_part), rng.integers(2, 5), replace=False):
            parent.append(o)
            cls.append(("p", int(pc)))
            vec.append(protos_part[pc] + beta * protos_obj[obj_cls[o]] + noise * unit(rng.standard_normal(dim)))
    adj = set()
    for o in range(n_obj):
        for other in rng.choice(n_obj, 3, replace=False):
            if other != o:
                adj.add((min(o, int(other)), max(o, int(other))))
    parent_a = np.array(parent, np.int64)
    for o in range(n_obj):
        kids = np.flatnonzero(parent_a == o)
        adj.update((int(a), int(b)) for a, b in zip(kids[:-1], kids[1:]))
    ids = np.arange(len(parent_a), dtype=np.int64)
    level = np.where(parent_a < 0, 1, 2)
    g = SceneGraph.from_table(table(ids, level, parent_a, unit(np.array(vec))),
                              np.array(sorted(adj), np.int64).reshape(-1, 2))
    return g, cls


def beam_sweep(quick: bool) -> None:
    dim, noise = 64, 0.5
    widths = (1, 2, 3, 5, 8, 16)
    scenes, per_scene = (8, 20) if quick else (30, 30)
    print(f"\nbeam sweep: {scenes} scenes x {per_scene} draws of 'the P of the O beside the A' per setting, "
          f"40 objects, d={dim}, noise {noise}; accuracy (p50 latency) per beam width K")
    for instances in (2, 4, 8):  # instances of each object class in a scene
        rng = np.random.default_rng(7)
        protos_obj = unit(rng.standard_normal((40 // instances, dim)))
        protos_part = unit(rng.standard_normal((6, dim)))
        right = {k: 0 for k in widths}
        times = {k: [] for k in widths}
        total = 0
        for _ in range(scenes):
            g, cls = confusable_scene(rng, dim, noise, protos_obj, protos_part)
            nb = {i: set(g.neighbours(i, "adj")) for i in range(len(g))}
            objects = [i for i in range(len(g)) if cls[i][0] == "o"]
            for _ in range(per_scene):
                o = objects[rng.integers(len(objects))]
                anchors = [a for a in nb[o] if cls[a][0] == "o"]
                if not anchors:
                    continue
                a = anchors[rng.integers(len(anchors))]
                parts = g.descendants(o, 1)
                p = parts[rng.integers(len(parts))]
                A, O, P = cls[a][1], cls[o][1], cls[p][1]
                q = np.stack([protos_obj[A], protos_obj[O], protos_part[P]])
                total += 1
                for k in widths:
                    t0 = time.perf_counter()
                    r = beam_search(g, q, ["adj", "hier"], beam=k)
                    times[k].append(time.perf_counter() - t0)
                    if r.best is None:
                        continue
                    v = r.best.node_id
                    par = g.node(v).parent
                    right[k] += (cls[v] == ("p", P) and par is not None and cls[par] == ("o", O)
                                 and any(cls[x] == ("o", A) for x in nb[par]))
        line = "  ".join(f"K={k}: {100 * right[k] / total:5.1f}% ({percentiles(times[k])[0]:.2f} ms)" for k in widths)
        print(f"  {instances} instances/class ({total} queries): {line}", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="10k and 100k nodes, 50 queries, a smaller sweep")
    ap.add_argument("--sizes", default=None, help="comma-separated node counts (default 10000,100000,1000000)")
    ap.add_argument("--dim", type=int, default=512, help="embedding dimension (CLIP ViT-B/16: 512)")
    ap.add_argument("--queries", type=int, default=None, help="queries per size (default 300; quick 50)")
    ap.add_argument("--sweep-only", action="store_true", help="only the beam-width sweep")
    ap.add_argument("--no-sweep", action="store_true", help="skip the beam-width sweep")
    ap.add_argument("--exact-threshold", type=int, default=None,
                    help="IndexParams.exact_threshold (default the store's: exact search up to 100k vectors)")
    ap.add_argument("--threads", type=int, default=None,
                    help="FAISS OpenMP threads while querying (default: FAISS's own; 1 avoids the thread "
                         "start-up of each single query). Indexes are built with FAISS's default.")
    args = ap.parse_args()
    print(f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, numpy {np.__version__}, "
          f"faiss {faiss.__version__}, query threads {args.threads or faiss.omp_get_max_threads()}")
    if not args.sweep_only:
        sizes = [int(s) for s in (args.sizes or ("10000,100000" if args.quick else "10000,100000,1000000")).split(",")]
        queries = args.queries or (50 if args.quick else 300)
        params = IndexParams() if args.exact_threshold is None else IndexParams(exact_threshold=args.exact_threshold)
        for n in sizes:
            bench_latency(n, args.dim, queries, args.threads, params)
    if not args.no_sweep:
        beam_sweep(args.quick)


if __name__ == "__main__":
    main()
