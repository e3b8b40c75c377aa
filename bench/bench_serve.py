"""Benchmark: the query service (`lego-query serve`) and the one-shot CLI, end to end, on loopback.

    python bench/bench_serve.py [--quick] [--nodes 10000] [--requests 1000] [--clients 8] [--db DB]

The text encoder is the real MiniLM (``synthetic-minilm``) through its ONNX export
(`lego_graph.minilm_onnx`, written by ``lego export-minilm`` under ``$LEGO_MODELS`` or
``~/.cache/lego/models``); without one the script stops and says so. Steps:

1. A graph of ``--nodes`` nodes (`lego_graph.synthetic.random_graph`, 384-d embeddings under
   ``synthetic-minilm``, about 5 adjacency edges per node) is committed to a temporary database
   (or ``--db`` is used as it is).
2. **Start-up**: ``lego-query serve DB --port P`` is spawned; seconds until ``/health`` answers (the
   server loads the latest version, its index and the text encoder before it binds).
3. **Latency**: compound queries through ``POST /query``, one client, after 20 warm-up queries,
   p50 / p95 ms per query, text encoding included: (a) every query with three new object phrases
   ("the red7 handle of the red7 mug on the red7 box": all three are encoded), (b) recurring ones
   ("the handle of the mug on the cardboard box" and five more: the encoder's cache answers).
   Start-up, queries (the server's CPU time per query) and the CLI are also given in CPU seconds
   (user + system), which a loaded machine inflates far less than wall time.
4. **Load**: ``--requests`` requests (query, node, neighbours, subgraph in turn) from ``--clients``
   concurrent clients (threads, one httpx client each): errors, and the server's resident memory
   (VmRSS) after each quarter of the requests.
5. **CLI**: wall seconds of ``lego-query query DB TEXT --json`` in a fresh process (median of 3).

Loopback only; every number depends on the machine and its load (report them with the command).
"""

from __future__ import annotations

import argparse
import os
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx

ADJECTIVES = ["red", "old", "small", "big", "blue", "wooden", "green", "dark"]
TRIPLES = [("handle", "mug", "box"), ("spout", "pitcher", "table"), ("wheel", "bicycle", "wall"),
           ("petal", "flower", "flowerpot"), ("lid", "pot", "shelf")]
QUERIES = ["the handle of the mug on the cardboard box", "the petal of the flower in the flowerpot",
           "the wheel of the bicycle next to the table", "the spout of the pitcher beside the rolling pin",
           "the lid of the pot on the table", "the saddle of the bicycle beside the box"]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def cpu_s(pid: int) -> float:
    """User + system CPU seconds of a running process."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def make_db(folder: Path, nodes: int) -> Path:
    from lego_graph import store
    from lego_graph.synthetic import random_graph

    path = folder / "bench-serve.db"
    graph = random_graph(nodes, n_levels=5, dim=384, model_id="synthetic-minilm", adj_per_node=5.0, seed=0)
    with store.open(path, create=True) as database:
        database.commit("bench", graph, f"random graph of {len(graph)} nodes", {})
    return path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="1,000 nodes, 200 requests")
    ap.add_argument("--nodes", type=int, default=10_000)
    ap.add_argument("--requests", type=int, default=1000)
    ap.add_argument("--clients", type=int, default=8)
    ap.add_argument("--latency-queries", type=int, default=200)
    ap.add_argument("--db", type=Path, help="serve this database instead of a generated one")
    args = ap.parse_args()
    if args.quick:
        args.nodes, args.requests, args.latency_queries = 1000, 200, 50
    from lego_graph.minilm_onnx import find_model_dir

    if find_model_dir() is None:
        sys.exit("no MiniLM ONNX export found: run `lego export-minilm` (or set LEGO_MODELS) first")
    lego_query = str(Path(sys.executable).with_name("lego-query"))
    with tempfile.TemporaryDirectory() as tmp:
        db = args.db or make_db(Path(tmp), args.nodes)
        port = free_port()
        base = f"http://127.0.0.1:{port}"
        t0 = time.perf_counter()
        server = subprocess.Popen([lego_query, "serve", str(db), "--port", str(port), "-q"],
                                  stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        try:
            with httpx.Client(base_url=base, timeout=60) as client:
                while True:
                    if server.poll() is not None:
                        sys.exit(f"the server stopped: {server.stderr.read()}")
                    try:
                        if client.get("/health").status_code == 200:
                            break
                    except httpx.TransportError:
                        time.sleep(0.02)
                startup, startup_cpu = time.perf_counter() - t0, cpu_s(server.pid)
                nodes = client.get("/describe").json()["graph"]["n_nodes"]
                print(f"graph: {nodes} nodes; server start-up (spawn -> /health answers, warm): {startup:.2f} s wall, "
                      f"{startup_cpu:.2f} s CPU")
                for i in range(20):
                    client.post("/query", json={"text": f"the mug {i}"}).raise_for_status()
                for label, make in (
                        ("new object phrases (all three encoded)",
                         lambda i: "the {0}{1} {2} of the {0}{1} {3} on the {0}{1} {4}".format(
                             ADJECTIVES[i % len(ADJECTIVES)], i, *TRIPLES[i % len(TRIPLES)])),
                        ("recurring object phrases (the encoder's cache)", lambda i: QUERIES[i % len(QUERIES)])):
                    times, cpu0 = [], cpu_s(server.pid)
                    for i in range(args.latency_queries):
                        t = time.perf_counter()
                        r = client.post("/query", json={"text": make(i)})
                        times.append((time.perf_counter() - t) * 1000)
                        r.raise_for_status()
                        assert r.json()["mode"] == "chain", (make(i), r.json()["chain"])
                    cpu = (cpu_s(server.pid) - cpu0) * 1000 / args.latency_queries
                    times.sort()
                    print(f"compound query through the server, {label}: {args.latency_queries} queries of 3-object "
                          f"chains, p50 {statistics.median(times):.1f} ms, p95 {times[int(0.95 * len(times)) - 1]:.1f} ms "
                          f"wall; server CPU {cpu:.1f} ms per query")
                ids = [r[0] for r in client.get("/subgraph", params={"level": 2}).json()["nodes"]][:50]

            def request(i: int, c: httpx.Client) -> bool:
                kind = i % 4
                if kind == 0:
                    r = c.post("/query", json={"text": f"{QUERIES[i % len(QUERIES)]} {i}"})
                elif kind == 1:
                    r = c.get(f"/nodes/{ids[i % len(ids)]}")
                elif kind == 2:
                    r = c.get(f"/nodes/{ids[i % len(ids)]}/neighbours")
                else:
                    r = c.get("/subgraph", params={"around": ids[i % len(ids)], "hops": 1})
                return r.status_code == 200

            def quarter(start: int, count: int) -> int:
                def worker(w: int) -> int:
                    with httpx.Client(base_url=base, timeout=60) as c:
                        return sum(not request(start + i, c) for i in range(w, count, args.clients))

                with ThreadPoolExecutor(args.clients) as pool:
                    return sum(pool.map(worker, range(args.clients)))

            memory = [rss_mb(server.pid)]
            errors, done, step = 0, 0, max(args.requests // 4, 1)
            t = time.perf_counter()
            while done < args.requests:
                count = min(step, args.requests - done)
                errors += quarter(done, count)
                done += count
                memory.append(rss_mb(server.pid))
            wall = time.perf_counter() - t
            print(f"load: {args.requests} requests from {args.clients} concurrent clients in {wall:.1f} s "
                  f"({args.requests / wall:.0f}/s): {errors} errors; server RSS (MB) before and after each quarter: "
                  + " -> ".join(f"{m:.0f}" for m in memory))
        finally:
            server.terminate()
            server.wait(10)
        walls, cpus = [], []
        for _ in range(3):
            t, before = time.perf_counter(), os.times()
            subprocess.run([lego_query, "query", str(db), QUERIES[0], "--json"], check=True, stdout=subprocess.DEVNULL,
                           stderr=subprocess.DEVNULL)
            after = os.times()
            walls.append(time.perf_counter() - t)
            cpus.append(after.children_user - before.children_user + after.children_system - before.children_system)
        print(f"CLI `lego-query query DB TEXT --json` in a fresh process (MiniLM ONNX): median "
              f"{statistics.median(walls):.2f} s wall ({', '.join(f'{w:.2f}' for w in walls)}), "
              f"{statistics.median(cpus):.2f} s CPU")
    print(f"machine: {os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
