"""Benchmark: the scene-graph store -- commit and checkout time and file size of a large version.

    python bench/bench_store.py [--quick] [--nodes 100000] [--levels 8] [--dim 512] [--repeats 3] [--rows]

A synthetic graph (`lego_graph.synthetic.random_graph`: a full tree over `--levels` levels, nested
Gaussian membership with ~16 Gaussians per leaf, one `--dim`-d float32 embedding per node, ~3
adjacency edges per node, 3 best views per node, labels on one node in ten) is committed
`--repeats` times into a fresh database (each commit is a new version of the same scene, one
transaction, ``synchronous=FULL``, WAL auto-checkpoint included), then each version is checked out
by a freshly opened store (the file is in the OS page cache: it was just written). Also printed:
the share of a checkout spent validating (`SceneGraph.from_table`), loading the stored index, a
diff of two versions, and a reference of this machine's speed (a 256 MB memcpy) to compare runs.
`--rows` also times the rejected layout, one SQLite row per node for the scalar columns.
Targets (issue 2): commit <= 5 s, checkout <= 1 s at 100k nodes, 8 levels, 512-d.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from lego_graph import store
from lego_graph.model import SceneGraph
from lego_graph.synthetic import random_graph


def seconds(fn, *args, **kwargs):
    start = time.perf_counter()
    out = fn(*args, **kwargs)
    return time.perf_counter() - start, out


def memcpy_reference() -> float:
    """Seconds to copy 256 MB (median of 3): how fast this machine is right now."""
    a = np.ones(1 << 26, np.float32)
    return statistics.median(seconds(np.copy, a)[0] for _ in range(3))


def row_layout(path: Path, graph: SceneGraph) -> tuple[float, float]:
    """(insert s, fetch s) of the node scalar columns as one row per node (the rejected layout)."""
    import sqlite3

    t = graph.table
    conn = sqlite3.connect(path)
    conn.execute("CREATE TABLE node_rows (version INTEGER, id INTEGER, level INTEGER, parent INTEGER, "
                 "n_gaussians INTEGER, radius REAL, cx REAL, cy REAL, cz REAL, label TEXT, score REAL, "
                 "PRIMARY KEY (version, id))")
    rows = zip([1] * len(t.ids), t.ids.tolist(), t.level.tolist(), t.parent.tolist(), t.n_gaussians.tolist(),
               t.radius.tolist(), *t.centroid.T.tolist(), t.label, [None if s != s else s for s in t.score.tolist()])
    insert, _ = seconds(lambda: (conn.executemany("INSERT INTO node_rows VALUES (?,?,?,?,?,?,?,?,?,?,?)", rows),
                                 conn.commit()))
    fetch, _ = seconds(lambda: conn.execute("SELECT * FROM node_rows WHERE version = 1 ORDER BY id").fetchall())
    conn.close()
    return insert, fetch


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="20k nodes, 2 repeats")
    ap.add_argument("--nodes", type=int, default=None, help="nodes (default 100000; quick 20000)")
    ap.add_argument("--levels", type=int, default=8)
    ap.add_argument("--dim", type=int, default=512)
    ap.add_argument("--repeats", type=int, default=None, help="versions committed (default 3; quick 2)")
    ap.add_argument("--rows", action="store_true", help="also time one SQLite row per node (rejected layout)")
    ap.add_argument("--dir", type=Path, default=None, help="where to write the database (default a temp dir)")
    args = ap.parse_args()
    nodes = args.nodes or (20_000 if args.quick else 100_000)
    repeats = args.repeats or (2 if args.quick else 3)
    print(f"# bench_store: {nodes} nodes, {args.levels} levels, {args.dim}-d; {platform.processor() or platform.machine()}, "
          f"{os.cpu_count()} CPUs; 256 MB memcpy {memcpy_reference() * 1e3:.0f} ms")
    gen_s, graph = seconds(random_graph, nodes, args.levels, args.dim)
    s = graph.stats()
    print(f"graph: {s['n_nodes']} nodes, {s['n_edges']['hier']} hier + {s['n_edges']['adj']} adj edges, "
          f"{len(graph.table.members)} memberships; generated in {gen_s:.1f} s")
    with tempfile.TemporaryDirectory(dir=args.dir) as tmp:
        path = Path(tmp) / "bench.db"
        commits, checkouts = [], []
        with store.open(path, create=True) as db:
            for k in range(repeats):
                t, v = seconds(db.commit, "bench", graph, f"version {k}", {"repeat": k})
                commits.append(t)
        size = path.stat().st_size + (Path(f"{path}-wal").stat().st_size if Path(f"{path}-wal").exists() else 0)
        for k in range(repeats):
            with store.open(path) as db:
                t, back = seconds(db.checkout, k + 1)
                checkouts.append(t)
        validate, _ = seconds(SceneGraph.from_table, back.table, back.adjacency(), edge_attrs=back.edge_attributes)
        with store.open(path) as db:
            first_index, _ = seconds(db.index, 1)  # builds (and stores) an index the commit deferred
            load_index, index = seconds(db.index, 1)
            diff_s, d = seconds(db.diff, 1, 2) if repeats > 1 else (float("nan"), None)
        print(f"commit   : median {statistics.median(commits):.2f} s  (each: {', '.join(f'{c:.2f}' for c in commits)})"
              "  target <= 5 s")
        print(f"checkout : median {statistics.median(checkouts):.2f} s  (each: {', '.join(f'{c:.2f}' for c in checkouts)};"
              f" of which validation {validate:.2f} s)  target <= 1 s")
        print(f"file     : {size / 1e6:.0f} MB for {repeats} versions = {size / 1e6 / repeats:.0f} MB per version"
              f" (embeddings alone {graph.table.embeddings['synthetic-clip'][1].nbytes / 1e6:.0f} MB)" if args.dim else "")
        print(f"index    : {index.kind} index: first query of a version {first_index:.2f} s "
              f"(builds it when the commit deferred it), then loaded in {load_index:.2f} s")
        if d is not None:
            print(f"diff     : version 1 -> 2 in {diff_s:.2f} s ({d.unchanged} nodes unchanged)")
        if args.rows:
            insert, fetch = row_layout(Path(tmp) / "rows.db", graph)
            print(f"rows     : one row per node (scalar columns only): insert {insert:.2f} s, fetch {fetch:.2f} s")


if __name__ == "__main__":
    main()
