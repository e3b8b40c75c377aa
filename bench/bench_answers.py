"""Answers that say what they are: directed relations and the calibrated no-match on a synthetic scene.

    python bench/bench_answers.py [--quick] [--scene DIR --db DB [--ref REF]] [--preset P --seed S] [--json]

Without ``--scene``, builds one with ``lego demo --preset P --seed S`` (default tabletop 0, 5,000
iterations; ``--quick``: the tiny preset, 300 iterations) in a temporary folder. Then, on the graph:

1. **Relation queries** from the ground-truth triples: "the A on the B", "the B under the A" (for
   ``A on B``) and "the A next to the B" (for ``A next_to B``, both ways), kept when the directed
   relation picks out one ground-truth node. Each is answered by Chain-of-Retrieval with the graph's
   rel edges (``rel=True``, the default) and without them (``rel=False``: the paper's CoR, adj only);
   accuracy = share with IoU >= 0.5 against the target's Gaussians (the protocol of
   `lego.eval.queries`). The subset "direction matters" holds the queries whose undirected reading
   (adjacency, as the paper's CoR sees them) matches several ground-truth nodes: "the mug on the
   box" where another mug stands beside the box.
2. **No-match**: every ground-truth label as a flat query (present: a no-match is wrong), household
   nouns the scene does not hold (absent: a no-match is right) and nonsense strings; the share of
   each answered "no match".
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

ABSENT = ("laptop", "keyboard", "toaster", "umbrella", "guitar", "sofa", "shoe", "banana", "television",
          "refrigerator", "bicycle helmet", "backpack", "scissors", "candle", "clock", "telephone", "pillow",
          "lamp", "bottle", "sock")
NONSENSE = ("asdf qwerty", "zxcv", "qwop blorf", "xyzzy", "lorem ipsum dolor", "mmmmm", "jkl;jkl", "fnord")


def _build(preset: str, seed: int, iterations: int | None, out: Path) -> tuple[Path, Path]:
    lego = Path(sys.executable).with_name("lego")
    cmd = [str(lego if lego.exists() else shutil.which("lego")), "demo", "--preset", preset, "--seed", str(seed),
           "--out", str(out), "--overwrite", "--quiet"] + (["--iterations", str(iterations)] if iterations else [])
    subprocess.run(cmd, check=True, env={**os.environ, "OMP_WAIT_POLICY": "PASSIVE"}, stdout=subprocess.DEVNULL)
    return out / "scene", out / "scene.db"


def relation_queries(truth) -> list[dict]:
    """Unique-answer queries from the directed ground-truth relations (module docstring)."""
    nodes = truth.nodes
    on = [(a, b) for a, r, b in truth.relations if r == "on"]
    beside = [(a, b) for a, r, b in truth.relations if r == "next_to"]
    beside += [(b, a) for a, b in beside]
    undirected = {(a, b) for a, b in on + beside} | {(b, a) for a, b in on + beside}

    def picks(label: str, anchor: str, pairs) -> set[int]:
        return {x for x, y in pairs if nodes[x].label == label and nodes[y].label == anchor}

    out = []
    for phrase, pairs, flip in (("on", on, False), ("under", on, True), ("next to", beside, False)):
        for a, b in pairs:
            target, anchor = (b, a) if flip else (a, b)
            directed = [(y, x) for x, y in pairs] if flip else pairs
            label, alabel = nodes[target].label, nodes[anchor].label
            if picks(label, alabel, directed) != {target}:
                continue
            out.append({"text": f"the {label} {phrase} the {alabel}", "target": target, "phrase": phrase,
                        "direction_matters": len(picks(label, alabel, undirected)) > 1})
    seen: set[str] = set()
    return [q for q in out if not (q["text"] in seen or seen.add(q["text"]))]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="the tiny preset, 300 iterations (when building)")
    ap.add_argument("--scene", type=Path, help="a synthetic scene folder (lego synth) already built into --db")
    ap.add_argument("--db", type=Path)
    ap.add_argument("--ref", default=None, help="version to score (default: the latest)")
    ap.add_argument("--preset", default="tabletop")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    if (args.scene is None) != (args.db is None):
        ap.error("--scene and --db go together")

    from lego.eval.queries import _iou
    from lego.synthetic import load_ground_truth
    from lego_graph import query as q
    from lego_graph import store
    from lego_graph.encoders import resolve_text_encoder

    with tempfile.TemporaryDirectory() as tmp:
        if args.scene is None:
            preset = "tiny" if args.quick else args.preset
            scene, db = _build(preset, args.seed, 300 if args.quick else None, Path(tmp) / "demo")
        else:
            scene, db = args.scene, args.db
        truth = load_ground_truth(scene)
        with store.open(db) as st:
            version = st.resolve(args.ref or "latest")
            graph = st.checkout(version.id)
        model = q.default_model(graph)
        encoder = resolve_text_encoder(model)
        universe = np.unique(np.concatenate([n.members for n in graph.at_level(1)]))

        rows = []
        for gq in relation_queries(truth):
            target = np.flatnonzero(truth.gaussian_ids[:, truth.nodes[gq["target"]].depth] == gq["target"])
            row = dict(gq)
            for name, rel in (("rel", True), ("paper", False)):
                res = q.query(graph, gq["text"], encoder=encoder, model_id=model, rel=rel)
                row[name] = _iou(graph.node(res.best.node_id).members, target, universe) if res.best else 0.0
            rows.append(row)

        def accuracy(sel: list[dict], key: str) -> float:
            return float(np.mean([r[key] >= 0.5 for r in sel])) if sel else float("nan")

        groups = {"all": rows, "direction matters": [r for r in rows if r["direction_matters"]]}
        groups.update({f"'{p}'": [r for r in rows if r["phrase"] == p] for p in ("on", "under", "next to")})
        relations = {g: {"n": len(sel), "cor_rel": accuracy(sel, "rel"), "cor_paper": accuracy(sel, "paper")}
                     for g, sel in groups.items()}

        labels = sorted({n.label for n in truth.nodes if n.depth > 0})
        absent = [w for w in ABSENT if w not in labels]

        def no_match_share(texts) -> float:
            return float(np.mean([q.query(graph, t, encoder=encoder, model_id=model).no_match for t in texts]))

        no_match = {"present": {"n": len(labels), "no_match": no_match_share(labels)},
                    "absent": {"n": len(absent), "no_match": no_match_share(absent)},
                    "nonsense": {"n": len(NONSENSE), "no_match": no_match_share(NONSENSE)}}
        ids, types = graph.relations()
        report = {"scene": str(scene), "version": version.id, "rel_edges": {t: types.count(t) for t in sorted(set(types))},
                  "adj_edges": int(len(graph.adjacency())), "relations": relations, "no_match": no_match,
                  "queries": rows}
    if args.json:
        print(json.dumps(report, indent=1))
        return 0
    print(f"{report['scene']} version {report['version']}: {report['adj_edges']} adj edges, rel edges {report['rel_edges']}")
    print("relation queries: CoR accuracy (IoU >= 0.5) with rel edges / the paper's CoR (adj)")
    for g, r in relations.items():
        print(f"  {g:18s} n={r['n']:3d}  rel {r['cor_rel']:.3f}  paper {r['cor_paper']:.3f}")
    print("no-match share (present: should be 0; absent and nonsense: should be 1)")
    for g, r in no_match.items():
        print(f"  {g:9s} n={r['n']:3d}  {r['no_match']:.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
