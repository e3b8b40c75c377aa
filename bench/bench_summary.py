"""Benchmark: the compact summary of a demo graph, its size, and whether it still answers the
benchmark's compound queries without embeddings.

    lego demo --out demo-out            # once
    python bench/bench_summary.py --db demo-out/scene.db --scene demo-out/scene [--max-tokens 8000]
    python bench/bench_summary.py --quick    # builds the tiny preset's demo first (a few minutes)

1. **Size**: the summary (`lego_graph.summary`) of the latest version, cut to ``--max-tokens``, in
   tokens (characters / 4), beside the lossless ``lego-graph`` JSON export.
2. **Answers from the summary alone**: each query of `lego.eval.queries.generate_queries`
   (the scene's ground truth: "the handle of the mug on the box", ...) is parsed by the rule parser
   into a chain o_1 -r_1-> o_2 ...; the walk keeps the summary nodes whose label is o_1, then the
   nodes labelled o_t joined to a kept node by r_{t-1} (hier: the parent column, either way; adj: the
   adjacency relations), and answers with the largest remaining node (the summary's order). It is
   right when that node's Gaussians cover the target with IoU >= 0.5 over every Gaussian (as `lego
   eval scene` scores CoR); a negative (its right answer: nothing) is right when the walk finds
   nothing; a query the rule parser refuses counts as not answered. Printed with the graph's own labels (the demo labels nodes from a vocabulary) and with
   zero-shot labels (the labels removed, `lego_graph.labels`), beside CoR on the full graph.
"""

from __future__ import annotations

import argparse
import dataclasses
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from lego_graph import store
from lego_graph.errors import ParseError
from lego_graph.export import to_json
from lego_graph.model import SceneGraph
from lego_graph.query import parse
from lego_graph.summary import estimate_tokens, summary


def matches(label: str | None, obj: str) -> bool:
    return label is not None and (label == obj or label in obj.split() or obj in label.split())


def walk(doc: dict, objects: list[str], relations: list[str]) -> int | None:
    """The answer of a chain on a summary document (module docstring), or None."""
    rows = doc["nodes"]
    label = {r[0]: r[3] for r in rows}
    order = {r[0]: k for k, r in enumerate(rows)}
    parent = {r[0]: r[2] for r in rows}
    near: dict[int, set[int]] = {}
    for a, kind, b in doc["relations"]:
        if kind == "adj":
            near.setdefault(a, set()).add(b)
            near.setdefault(b, set()).add(a)
    kept = {i for i in label if matches(label[i], objects[0])}
    for obj, rel in zip(objects[1:], relations):
        nxt = set()
        for i in label:
            if not matches(label[i], obj):
                continue
            if rel == "hier":
                joined = parent[i] in kept or any(parent.get(k) == i for k in kept)
            else:
                joined = bool(near.get(i, set()) & kept)
            if joined:
                nxt.add(i)
        kept = nxt
    return min(kept, key=order.get) if kept else None


def unlabelled(graph: SceneGraph) -> SceneGraph:
    t = dataclasses.replace(graph.table, label=[None] * len(graph))
    return SceneGraph.from_table(t, graph.adjacency(), embedding_dims=dict(graph.embedding_dims), attrs=graph.attrs)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--db", type=Path)
    ap.add_argument("--scene", type=Path, help="the synthetic scene folder (its ground truth)")
    ap.add_argument("--max-tokens", type=int, default=8000)
    ap.add_argument("--quick", action="store_true", help="build and use the tiny preset's demo")
    args = ap.parse_args()
    from lego.eval.queries import _iou, evaluate_queries, generate_queries
    from lego.synthetic import load_ground_truth

    with tempfile.TemporaryDirectory() as tmp:
        if args.quick:
            out = Path(tmp) / "demo"
            subprocess.run([str(Path(sys.executable).with_name("lego")), "demo", "--preset", "tiny", "--iterations",
                            "300", "--out", str(out), "-q"], check=True)
            args.db, args.scene = out / "scene.db", out / "scene"
        if args.db is None or args.scene is None:
            sys.exit("give --db and --scene (a `lego demo` output), or --quick")
        with store.open(args.db) as database:
            version = database.resolve("latest")
            graph = database.checkout(version.id)
        truth = load_ground_truth(args.scene)
        queries = generate_queries(truth)
        lossless = len(to_json(graph, scene=version.scene)) / 4
        print(f"{version.scene}@{version.id}: {len(graph)} nodes; lossless JSON export {lossless:,.0f} tokens "
              f"(characters / 4, without embeddings)")
        positives = [gq for gq in queries if not gq.negative]
        negatives = len(queries) - len(positives)
        for name, g in (("given labels", graph), ("zero-shot labels", unlabelled(graph))):
            doc = summary(g, scene=version.scene, version=version.id, max_tokens=args.max_tokens)
            right = unanswered = unparsed = refused = 0
            for gq in queries:
                try:
                    chain = parse(gq.text, "rules")
                except ParseError:
                    unparsed += 1
                    continue
                answer = walk(doc, list(chain.objects), list(chain.relations))
                if gq.negative:  # right: nothing answered
                    refused += answer is None
                    continue
                if answer is None:
                    unanswered += 1
                    continue
                target = np.flatnonzero(truth.gaussian_ids[:, truth.nodes[gq.target].depth] == gq.target)
                right += _iou(graph.node(answer).members, target, None) >= 0.5  # over every Gaussian
            print(f"summary ({name}, max {args.max_tokens} tokens): {estimate_tokens(doc):,} tokens, "
                  f"{len(doc['nodes'])} nodes, {len(doc['relations'])} relations; rule parser + walk answers "
                  f"{right}/{len(positives)} queries right ({unanswered} without an answer), "
                  f"{refused}/{negatives} negatives with none; {unparsed} of {len(queries)} not parsed")
        report = evaluate_queries(graph, truth, queries)
        cor = sum(s.cor_iou >= 0.5 for s in report.scores if not s.query.negative)
        print(f"CoR on the full graph (embeddings, MiniLM): {cor}/{len(positives)} queries right")


if __name__ == "__main__":
    main()
