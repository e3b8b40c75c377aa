"""Compound queries generated from a synthetic scene's ground truth, answered with and without
Chain-of-Retrieval (the analogue of the paper's Table 4).

Generation (deterministic, from the ground-truth tree and relation triples): four forms,
coarse-to-fine chains as the paper's LLM would produce them —

- ``the {part} of the {object}``                      -> [object, part], [hier]
- ``the {object} on / next to the {anchor}``           -> [anchor, object], [adj]
- ``the {part} of the {object} on / next to the {a}``  -> [anchor, object, part], [adj, hier]
- ``the {sub} of the {part} of the {object}``          -> [object, part, sub], [hier, hier]

``part_of`` is the ground-truth parent; ``on`` and ``next_to`` triples are adjacency (``on`` is
read in both directions, as the paper's "the mug on a cardboard box"). A query is kept only when its
chain of labels and relations picks out exactly one ground-truth node (so it has one right answer),
and preferably when its target label alone is ambiguous (so flat retrieval has something to get
wrong). Queries are answered end to end: the text goes through the query parser.

Scoring: a prediction is a set of Gaussians (CoR: the terminal node's members; flat, as Supp B: the
union of every returned node of the selected level); its IoU with the target's ground-truth Gaussians
is measured over the Gaussians the segmentation kept (the union of the level-1 nodes), so Gaussians
excluded from clustering count neither way. Accuracy = share of queries with IoU >= 0.5.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from lego.errors import ConfigError

__all__ = ["GeneratedQuery", "QueryScore", "generate_queries", "evaluate_queries"]


@dataclass(frozen=True)
class GeneratedQuery:
    text: str
    objects: tuple[str, ...]  # the chain the text should parse to, coarse to fine
    relations: tuple[str, ...]
    target: int  # ground-truth node id
    form: str  # "part-of" | "context" | "part-in-context" | "sub-part"
    ambiguous_target: bool  # the target's label alone matches several ground-truth nodes


@dataclass
class QueryScore:
    query: GeneratedQuery
    parsed: tuple[tuple[str, ...], tuple[str, ...]]  # (objects, relations) the parser produced
    cor_node: int | None
    cor_iou: float
    flat_nodes: list[int]
    flat_iou: float

    def to_json(self) -> dict[str, Any]:
        q = self.query
        return {"text": q.text, "form": q.form, "target": q.target, "chain": list(q.objects),
                "relations": list(q.relations), "parsed": [list(self.parsed[0]), list(self.parsed[1])],
                "cor": {"node": self.cor_node, "iou": round(self.cor_iou, 4)},
                "flat": {"nodes": self.flat_nodes, "iou": round(self.flat_iou, 4)}}


@dataclass
class QueryReport:
    scores: list[QueryScore] = field(default_factory=list)

    def summary(self) -> dict[str, Any]:
        def agg(values: list[float]) -> dict[str, float]:
            v = np.asarray(values, float)
            return {"mIoU": float(v.mean()) if len(v) else 0.0, "accuracy": float((v >= 0.5).mean()) if len(v) else 0.0}

        out = {"queries": len(self.scores),
               "cor": agg([s.cor_iou for s in self.scores]),
               "flat": agg([s.flat_iou for s in self.scores]),
               "parsed_as_generated": float(np.mean([
                   s.parsed == (s.query.objects, s.query.relations) for s in self.scores])) if self.scores else 0.0}
        forms = sorted({s.query.form for s in self.scores})
        out["by_form"] = {f: {"n": sum(s.query.form == f for s in self.scores),
                              "cor": agg([s.cor_iou for s in self.scores if s.query.form == f]),
                              "flat": agg([s.flat_iou for s in self.scores if s.query.form == f])} for f in forms}
        return out

    def to_json(self) -> dict[str, Any]:
        return {"summary": self.summary(), "queries": [s.to_json() for s in self.scores]}


def _matches(truth, labels: tuple[str, ...], relations: tuple[str, ...], adjacent: dict[int, set[int]]) -> set[int]:
    """Ground-truth terminal nodes of every node path whose labels and relations match the chain."""
    frontier = {n.id for n in truth.nodes if n.label == labels[0] and n.depth > 0}
    for label, rel in zip(labels[1:], relations):
        nxt = set()
        for v in frontier:
            if rel == "hier":
                near = set(truth.children(v)) | ({truth.nodes[v].parent} if truth.nodes[v].parent else set())
            else:
                near = adjacent.get(v, set())
            nxt |= {u for u in near if truth.nodes[u].label == label}
        frontier = nxt
    return frontier


def generate_queries(truth, limit: int | None = None) -> list[GeneratedQuery]:
    """Unique-answer compound queries from the ground truth (see the module docstring); at most
    `limit` of them (None: all)."""
    if limit is not None and (isinstance(limit, bool) or not isinstance(limit, (int, np.integer)) or limit < 1):
        raise ConfigError(f"the query limit must be an integer >= 1 (or None for all), got {limit!r}")
    nodes = truth.nodes
    label_count: dict[str, int] = {}
    for n in nodes:
        label_count[n.label] = label_count.get(n.label, 0) + 1
    adjacent: dict[int, set[int]] = {}
    context: list[tuple[int, str, int]] = []  # (object, phrase, anchor)
    for a, rel, b in truth.relations:
        if rel in ("on", "next_to"):
            adjacent.setdefault(a, set()).add(b)
            adjacent.setdefault(b, set()).add(a)
            context.append((a, "on" if rel == "on" else "next to", b))
            if rel == "next_to":
                context.append((b, "beside", a))
    candidates: list[GeneratedQuery] = []

    def add(text: str, labels: tuple[str, ...], relations: tuple[str, ...], target: int, form: str) -> None:
        hits = _matches(truth, labels, relations, adjacent)
        if hits == {target}:
            candidates.append(GeneratedQuery(text, labels, relations, target, form, label_count[nodes[target].label] > 1))

    for obj in (n for n in nodes if n.depth == 1):
        for part in truth.children(obj.id):
            p = nodes[part]
            add(f"the {p.label} of the {obj.label}", (obj.label, p.label), ("hier",), part, "part-of")
            for sub in truth.children(part):
                s = nodes[sub]
                add(f"the {s.label} of the {p.label} of the {obj.label}", (obj.label, p.label, s.label),
                    ("hier", "hier"), sub, "sub-part")
    for a, phrase, b in context:
        oa, ob = nodes[a], nodes[b]
        add(f"the {oa.label} {phrase} the {ob.label}", (ob.label, oa.label), ("adj",), a, "context")
        for part in truth.children(a):
            p = nodes[part]
            add(f"the {p.label} of the {oa.label} {phrase} the {ob.label}", (ob.label, oa.label, p.label),
                ("adj", "hier"), part, "part-in-context")
    seen: set[str] = set()
    unique = [q for q in candidates if not (q.text in seen or seen.add(q.text))]
    # compound, ambiguous-target queries first: they are the ones the paper's benchmark targets
    unique.sort(key=lambda q: (not q.ambiguous_target, q.form == "context", q.text))
    return unique[:limit]


def _iou(pred: np.ndarray, truth_ids: np.ndarray, universe: np.ndarray) -> float:
    pred = np.intersect1d(pred, universe, assume_unique=False)
    target = np.intersect1d(truth_ids, universe)
    union = np.union1d(pred, target).size
    return float(np.intersect1d(pred, target).size / union) if union else 0.0


def evaluate_queries(graph, truth, queries: list[GeneratedQuery], *, parser: str = "rules",
                     query=None, encoder=None) -> QueryReport:
    """Answer every query with CoR (parsed chain, beam search) and flat retrieval (Supp B) and score both,
    with the `lego_graph.settings.QuerySettings` `query` (default its defaults)."""
    from lego_graph import query as q
    from lego_graph.encoders import resolve_text_encoder
    from lego_graph.settings import QuerySettings

    model = q.default_model(graph)
    encoder = encoder or resolve_text_encoder(model)
    universe = np.unique(np.concatenate([n.members for n in graph.at_level(1)])) if graph.levels else np.zeros(0)
    report = QueryReport()
    query = query or QuerySettings()
    for gq in queries:
        target_ids = np.flatnonzero(truth.gaussian_ids[:, truth.nodes[gq.target].depth] == gq.target)
        chain = q.parse(gq.text, parser)
        cor = q.query(graph, chain, mode="chain", encoder=encoder, model_id=model, beam=query.beam,
                      descend=query.descend)
        cor_node = cor.best.node_id if cor.best else None
        cor_iou = _iou(graph.node(cor_node).members, target_ids, universe) if cor_node is not None else 0.0
        flat = q.query(graph, gq.text, mode="flat", encoder=encoder, model_id=model, levels=query.flat_levels,
                       ratio=query.ratio)
        flat_nodes = [h.node_id for h in flat.results]
        members = np.concatenate([graph.node(i).members for i in flat_nodes]) if flat_nodes else np.zeros(0, np.int64)
        report.scores.append(QueryScore(gq, (tuple(chain.objects), tuple(chain.relations)), cor_node, cor_iou,
                                        flat_nodes, _iou(members, target_ids, universe)))
    return report
