"""Queries generated from a synthetic scene's ground truth, worded as people word them, answered with
and without Chain-of-Retrieval (the analogue of the paper's Table 4), negatives included.

Generation (deterministic for a ground truth and a seed). Each **form** is a meaning with slots and
at least eight phrasings written as a person would ask (possessives, noun compounds, "that sits
on", relative clauses with a stranded preposition, "with ... on it", request words ...); they were
not taken from the rule parser, so a parser that misreads one is a finding, not a bug of the set:

- ``part-of``: a part of an object ("the cup's handhold", "the handle on the mug")
- ``sub-part``: a part of a part of an object ("the spoke of the bike's wheel")
- ``on``: an object on another one (the ``on`` triples, read from the top object)
- ``under``: the support of an object (the same triples read from below: "the carton the cup sits on")
- ``near``: an object next to another (``next_to`` triples; ``on`` counts as near too)
- ``left-right``: an object to the left / right of a related object, as seen in the scene's first
  view (centres of their regions in that image, at least a tenth of its width apart)
- ``with``: an object by one of its parts ("the kettle with a nozzle")
- ``part-in-context``: a part of an object picked out by what it is on or next to

Words: a node of label L is named with `lego.synthetic.vocabulary.query_names` (other words than the
simulated encoder embeds it with: "cup" for a mug, "carton" for a cardboard box, "kettle" for a
teapot), the label itself where no synonym suits; the words are drawn per query from the seed.
A word denotes every node whose label it names (or that is it), so a query's meaning is evaluated
on the ground truth (``part_of`` = the parent, the relation triples as above) and it is kept as a
**positive** only when exactly one node satisfies it (one right answer), as a **negative** when
none does: ``absent`` (an object that is not in the scene, worded with every form), ``wrong-part``
(a part the named object does not have, but another object does) and ``wrong-relation`` (two
objects of the scene that stand in no such relation); the right answer of a negative is "nothing
matches". Each form's queries cycle through its phrasings; the list interleaves the forms, so any
prefix (``limit``) is balanced. Queries are answered end to end: the text goes through the query
parser.

Scoring: a prediction is a set of Gaussians (CoR: the terminal node's members; flat, as Supp B: the
union of every returned node of the selected level), empty when the engine answers no-match
(`QueryResult.no_match`) or nothing. On positives, ``mIoU`` is its IoU with the target's ground-truth
Gaussians over **every** Gaussian, ``accuracy`` the share with IoU >= 0.5; ``mIoU_clustered``
(secondary, the earlier figure) counts only the Gaussians the segmentation kept (the union of the
level-1 nodes). On negatives, an answer is a **false positive**. No-match precision is the share of
the engine's no-match answers that were negatives, no-match recall the share of negatives answered
no-match.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from lego.errors import ConfigError

__all__ = ["GeneratedQuery", "QueryScore", "QueryReport", "PHRASINGS", "generate_queries", "evaluate_queries"]

# Slots: {O} object, {P} part, {S} sub-part, {A} the object asked for, {B} its anchor, {X} an absent
# object, {R} a relation's words, {p}/{x} with an article ("a handle", "an ear").
PHRASINGS: dict[str, tuple[str, ...]] = {
    "part-of": (
        "the {P} of the {O}", "the {O}'s {P}", "the {O} {P}", "the {P} on the {O}", "the {P} that belongs to the {O}",
        "where is the {P} of that {O}?", "show me the {O}'s {P}", "the {P} attached to the {O}",
        "I'm looking for the {P} on the {O}", "can you highlight the {O}'s {P} please",
    ),
    "sub-part": (
        "the {S} of the {P} of the {O}", "the {O}'s {P}'s {S}", "the {S} on the {O}'s {P}", "the {S} of the {O} {P}",
        "the {S} that is part of the {P} of the {O}", "the {S} of the {P} on the {O}",
        "find the {S} in the {P} of the {O}", "the {P} {S} of the {O}",
    ),
    "on": (
        "the {A} on the {B}", "the {A} that sits on the {B}", "the {A} sitting on top of the {B}",
        "the {A} resting on the {B}", "the {A} which is standing on the {B}", "the {A} placed on the {B}",
        "the {A} lying on the {B}", "the {A} up on the {B}", "the {A} that someone put on the {B}",
    ),
    "under": (
        "the {B} under the {A}", "the {B} beneath the {A}", "the {B} below the {A}", "the {B} that the {A} sits on",
        "the {B} with the {A} on it", "the {B} holding up the {A}", "the {B} supporting the {A}",
        "the {B} the {A} is standing on", "the {B} underneath the {A}",
    ),
    "near": (
        "the {A} next to the {B}", "the {A} near the {B}", "the {A} beside the {B}", "the {A} close to the {B}",
        "the {A} by the {B}", "the {A} that is next to the {B}", "the {A} standing beside the {B}",
        "the {A} right by the {B}", "the {A} sitting near the {B}", "the {A} alongside the {B}",
    ),
    "left-right": (
        "the {A} to the {R} of the {B}", "the {A} on the {R} of the {B}", "the {A} {R} of the {B}",
        "the {A} on the {B}'s {R}", "the {A} that is to the {R} of the {B}", "the {A} just {R} of the {B}",
        "the {A} sitting to the {R} of the {B}", "the {A} at the {R} of the {B}",
    ),
    "with": (
        "the {O} with {p}", "the {O} that has {p}", "the {O} with the {P}", "the {O} having {p}",
        "the {O} which has {p} on it", "the {O} featuring {p}", "that {O} with {p}", "the {O} that comes with {p}",
    ),
    "part-in-context": (
        "the {P} of the {A} {R} the {B}", "the {P} of the {A} that is {R} the {B}", "the {A}'s {P}, the one {R} the {B}",
        "the {P} on the {A} {R} the {B}", "the {A} {P} {R} the {B}", "the {P} belonging to the {A} {R} the {B}",
        "the {P} of whichever {A} is {R} the {B}", "the {A} {R} the {B}: its {P}",
    ),
    "absent": (
        "the {X}", "is there {x}?", "the {P} of the {X}", "the {X} on the {B}", "the {X}'s {P}",
        "find me the {X}", "the {X} next to the {B}", "the {B} with the {X} on it",
    ),
}
# How each phrasing of "absent" reads: the chain it means (with B / P of the scene)
_ABSENT_CHAINS = (("X",), ("X",), ("X", "P"), ("B", "X"), ("X", "P"), ("X",), ("B", "X"), ("X", "B"))
_RELATION_WORDS = {"on": ("on", "sitting on", "on top of", "resting on"), "next_to": ("next to", "beside", "near", "by")}
# things that are in no scene of the synthetic world (checked against its whole vocabulary)
ABSENT_THINGS = ("laptop", "banana", "umbrella", "toaster", "guitar", "wine glass", "remote control", "backpack",
                 "skateboard", "pineapple")
NEGATIVE_FORMS = ("absent", "wrong-part", "wrong-relation")
MAX_NEGATIVES = 10  # per negative form and scene
MIN_SIDE_GAP = 0.1  # left-right: centres at least this share of the image width apart


@dataclass(frozen=True)
class GeneratedQuery:
    text: str
    objects: tuple[str, ...]  # the chain the text means, coarse to fine, in the words it uses
    relations: tuple[str, ...]
    target: int | None  # ground-truth node id; None: nothing in the scene matches (a negative)
    form: str  # a key of PHRASINGS, or one of NEGATIVE_FORMS
    phrasing: int  # index into the phrasings the text was made from

    @property
    def negative(self) -> bool:
        return self.target is None


@dataclass
class QueryScore:
    query: GeneratedQuery
    parsed: tuple[tuple[str, ...], tuple[str, ...]] | None  # (objects, relations) parsed; None: parse error
    cor_node: int | None  # None: no-match (or nothing) answered
    cor_iou: float  # over every Gaussian (0 for a negative)
    cor_iou_clustered: float
    flat_nodes: list[int]  # empty: no-match (or nothing) answered
    flat_iou: float
    flat_iou_clustered: float

    def to_json(self) -> dict[str, Any]:
        q = self.query
        return {"text": q.text, "form": q.form, "phrasing": q.phrasing, "target": q.target, "chain": list(q.objects),
                "relations": list(q.relations), "parsed": None if self.parsed is None else
                [list(self.parsed[0]), list(self.parsed[1])], "parsed_as_meant": _parsed_as_meant(self),
                "cor": {"node": self.cor_node, "iou": round(self.cor_iou, 4),
                        "iou_clustered": round(self.cor_iou_clustered, 4)},
                "flat": {"nodes": self.flat_nodes, "iou": round(self.flat_iou, 4),
                         "iou_clustered": round(self.flat_iou_clustered, 4)}}


def _agg(scores: list[QueryScore], method: str) -> dict[str, Any]:
    """Positives' mIoU / accuracy, negatives' false positives and the no-match precision / recall."""
    pos = [s for s in scores if not s.query.negative]
    neg = [s for s in scores if s.query.negative]
    answered = (lambda s: s.cor_node is not None) if method == "cor" else (lambda s: bool(s.flat_nodes))
    iou = np.array([getattr(s, f"{method}_iou") for s in pos], float)
    clustered = np.array([getattr(s, f"{method}_iou_clustered") for s in pos], float)
    no_match_right = sum(not answered(s) for s in neg)
    no_match_all = no_match_right + sum(not answered(s) for s in pos)
    return {"mIoU": float(iou.mean()) if iou.size else 0.0, "accuracy": float((iou >= 0.5).mean()) if iou.size else 0.0,
            "mIoU_clustered": float(clustered.mean()) if clustered.size else 0.0,
            "false_positives": len(neg) - no_match_right,
            "no_match_precision": no_match_right / no_match_all if no_match_all else 0.0,
            "no_match_recall": no_match_right / len(neg) if neg else 0.0}


@dataclass
class QueryReport:
    scores: list[QueryScore] = field(default_factory=list)

    def summary(self) -> dict[str, Any]:
        expected = [_parsed_as_meant(s) for s in self.scores]
        out = {"queries": len(self.scores), "positives": sum(not s.query.negative for s in self.scores),
               "negatives": sum(s.query.negative for s in self.scores),
               "cor": _agg(self.scores, "cor"), "flat": _agg(self.scores, "flat"),
               "parsed_as_generated": float(np.mean(expected)) if expected else 0.0}
        forms = sorted({s.query.form for s in self.scores})
        out["by_form"] = {}
        for f in forms:
            sel = [s for s in self.scores if s.query.form == f]
            out["by_form"][f] = {"n": len(sel), "cor": _agg(sel, "cor"), "flat": _agg(sel, "flat"),
                                 "parsed_as_generated": float(np.mean([e for e, s in zip(expected, self.scores)
                                                                       if s.query.form == f]))}
        return out

    def to_json(self) -> dict[str, Any]:
        return {"summary": self.summary(), "queries": [s.to_json() for s in self.scores]}


def _parsed_as_meant(score: QueryScore) -> bool:
    """Whether the parser produced the chain the query means (a noun's number aside: "petals" = "petal")."""
    from lego_graph.parsers.rules import singularise

    def norm(objects: tuple[str, ...]) -> tuple[str, ...]:
        return tuple(" ".join([*o.split()[:-1], singularise(o.split()[-1])]) for o in objects)

    q = score.query
    return score.parsed is not None and (norm(score.parsed[0]), score.parsed[1]) == (norm(q.objects), q.relations)


def _label_names(label: str) -> tuple[str, ...]:
    """The words a person uses for `label` (`query_names`; the label itself where there are none)."""
    from lego.synthetic.vocabulary import labels, query_names

    return (query_names(label) if label in labels() else ()) or (label,)


def _world_words() -> set[str]:
    from lego.synthetic.vocabulary import encoder_names, labels, query_names

    return {w for label in labels() for w in (label, *encoder_names(label), *query_names(label))}


def _article(word: str) -> str:
    """ "a handle", "an ear", and plurals bare ("petals")."""
    from lego_graph.parsers.rules import singularise

    last = word.split()[-1]
    if singularise(last) != last:
        return word
    return f"{'an' if word[0] in 'aeiou' else 'a'} {word}"


class _World:
    """The meanings of words and relations on one ground truth."""

    def __init__(self, truth) -> None:
        self.truth = truth
        self.nodes = [n for n in truth.nodes if n.depth > 0]
        self.names = {n.id: _label_names(n.label) for n in self.nodes}
        self._named: dict[str, set[int]] = {}
        for n in self.nodes:
            for word in {n.label, *self.names[n.id]}:
                self._named.setdefault(word, set()).add(n.id)
        self.on = {(a, b) for a, r, b in truth.relations if r == "on"}
        self.adjacent = {(a, b) for a, r, b in truth.relations if r in ("on", "next_to")}
        self.adjacent |= {(b, a) for a, b in self.adjacent}
        self.x = self._first_view_centres()

    def _first_view_centres(self) -> dict[int, float]:
        """Object -> x of its region's centre in the first view, as a share of the width ({} without maps)."""
        if 0 not in self.truth.maps and (self.truth.scene_dir is None or not self.truth.view_names):
            return {}
        objects = self.truth.view_map(0, 1)
        out = {}
        for o in np.unique(objects[objects > 0]):
            out[int(o)] = float(np.nonzero(objects == o)[1].mean() / objects.shape[1])
        return out

    def named(self, word: str) -> set[int]:
        """The nodes `word` names (its label or one of its query words)."""
        return self._named.get(word, set())

    def parent(self, node: int) -> int | None:
        return self.truth.nodes[node].parent

    def part_of(self, part: str, whole: str) -> set[int]:
        wholes = self.named(whole)
        return {n for n in self.named(part) if self.parent(n) in wholes}

    def related(self, pairs: set[tuple[int, int]], first: str, second: str) -> set[int]:
        """Nodes named `first` that stand in `pairs` with a node named `second` (first, second order)."""
        others = self.named(second)
        return {a for a in self.named(first) if any((a, b) in pairs for b in others)}

    def beside(self, word: str, anchor: str, side: str) -> set[int]:
        anchors = [b for b in self.named(anchor) if b in self.x]
        sign = -1 if side == "left" else 1
        return {a for a in self.named(word) if a in self.x
                and any(sign * (self.x[a] - self.x[b]) >= MIN_SIDE_GAP for b in anchors)}


def _fill(text: str, **words: str) -> str:
    slots = {**words, **{k.lower(): _article(v) for k, v in words.items() if k in ("P", "X")}}
    return text.format(**slots)


def generate_queries(truth, limit: int | None = None, seed: int = 0) -> list[GeneratedQuery]:
    """Positive and negative queries from the ground truth (see the module docstring), the same for the
    same `truth` and `seed`; at most `limit` of them (None: all)."""
    if limit is not None and (isinstance(limit, bool) or not isinstance(limit, (int, np.integer)) or limit < 1):
        raise ConfigError(f"the query limit must be an integer >= 1 (or None for all), got {limit!r}")
    rng = np.random.default_rng(seed)
    w = _World(truth)

    def name(node: int) -> str:
        options = w.names[node]
        return options[int(rng.integers(len(options)))]

    # per form kept (negatives by kind): (the form phrasing it, slot words, chain, relations, target)
    found: dict[str, list[tuple[set[int], dict[str, str], tuple[str, ...], tuple[str, ...], int | None]]] = {}

    def consider(form: str, meaning: set[int], words: dict[str, str], chain: tuple[str, ...],
                 relations: tuple[str, ...], target: int | None, negative_form: str | None = None) -> None:
        wanted = set() if target is None else {target}
        if meaning == wanted:
            found.setdefault(negative_form or form, []).append((form, words, chain, relations, target))

    objects = [n for n in w.nodes if n.depth == 1]
    present_parts = sorted({n.label for n in w.nodes if n.depth > 1})
    for obj in objects:
        O = name(obj.id)
        for part in truth.children(obj.id):
            P = name(part)
            consider("part-of", w.part_of(P, O), {"P": P, "O": O}, (O, P), ("hier",), part)
            consider("with", {o for o in w.named(O) if any(p in w.named(P) for p in truth.children(o))},
                     {"O": O, "P": P}, (P, O), ("hier",), obj.id)
            for sub in truth.children(part):
                S = name(sub)
                meaning = {s for s in w.named(S) if w.parent(s) in w.part_of(P, O)}
                consider("sub-part", meaning, {"S": S, "P": P, "O": O}, (O, P, S), ("hier", "hier"), sub)
        own = {n.label for n in w.nodes if n.object == obj.id and n.depth > 1}
        lacking = [p for p in present_parts if p not in own]
        if lacking:  # a part of another object: no node so named lies anywhere under an object so named
            P = _label_names(lacking[int(rng.integers(len(lacking)))])[0]
            wholes = w.named(O)
            meaning = {p for p in w.named(P) if wholes & set(truth.ancestors(p)[:-1])}
            consider("part-of", meaning, {"P": P, "O": O}, (O, P), ("hier",), None, "wrong-part")
    for a, rel, b in truth.relations:
        if rel not in ("on", "next_to"):
            continue
        for x, y in ((a, b), (b, a)) if rel == "next_to" else ((a, b),):
            A, B = name(x), name(y)
            if rel == "on":
                consider("on", w.related(w.on, A, B), {"A": A, "B": B}, (B, A), ("adj",), x)
                consider("under", w.related({(q, p) for p, q in w.on}, B, A), {"A": A, "B": B}, (A, B), ("adj",), y)
            else:
                consider("near", w.related(w.adjacent, A, B), {"A": A, "B": B}, (B, A), ("adj",), x)
            if x in w.x and y in w.x and abs(w.x[x] - w.x[y]) >= MIN_SIDE_GAP:
                side = "left" if w.x[x] < w.x[y] else "right"
                consider("left-right", w.beside(A, B, side), {"A": A, "B": B, "R": side}, (B, A), ("adj",), x)
            R = _RELATION_WORDS[rel][int(rng.integers(len(_RELATION_WORDS[rel])))]
            pairs = w.on if rel == "on" else w.adjacent
            for part in truth.children(x):
                P = name(part)
                meaning = {p for p in w.named(P) if w.parent(p) in w.related(pairs, A, B)}
                consider("part-in-context", meaning, {"P": P, "A": A, "B": B, "R": R}, (B, A, P), ("adj", "hier"), part)
    for x in objects:  # "on" read the wrong way round is a wrong relation too
        for y in objects:
            A, B = name(x.id), name(y.id)
            if x.id == y.id or A == B:
                continue
            consider("near", w.related(w.adjacent, A, B), {"A": A, "B": B}, (B, A), ("adj",), None, "wrong-relation")
            consider("on", w.related(w.on, A, B), {"A": A, "B": B}, (B, A), ("adj",), None, "wrong-relation")
    _absent(truth, w, rng, name, objects, present_parts, found)

    queries: dict[str, list[GeneratedQuery]] = {}
    seen: set[str] = set()
    for form in sorted(found):
        items = found[form]
        order = rng.permutation(len(items))
        if form in NEGATIVE_FORMS:
            order = order[:MAX_NEGATIVES]
        start = int(rng.integers(100))
        for i, k in enumerate(order):
            phrasing_form, words, chain, relations, target = items[k]
            n = (start + i) % len(PHRASINGS[phrasing_form])
            if phrasing_form == "absent":
                chain = tuple(words[s] for s in _ABSENT_CHAINS[n])
                relations = {1: (), 2: ("hier",) if "P" in _ABSENT_CHAINS[n] else ("adj",)}[len(chain)]
            text = _fill(PHRASINGS[phrasing_form][n], **words)
            if text not in seen:
                seen.add(text)
                queries.setdefault(form, []).append(GeneratedQuery(text, chain, relations, target, form, n))
    interleaved = []
    for i in range(max((len(v) for v in queries.values()), default=0)):
        interleaved += [v[i] for _, v in sorted(queries.items()) if i < len(v)]
    return interleaved[:limit]


def _absent(truth, w: _World, rng, name: Callable[[int], str], objects, present_parts, found) -> None:
    """``absent`` negatives: objects of other templates and things of no template, one per phrasing."""
    from lego.synthetic.templates import TEMPLATES

    here = {n.label for n in objects}
    words = [_label_names(t)[0] for t in sorted(TEMPLATES) if t not in here]
    world = _world_words()
    words += [t for t in ABSENT_THINGS if t not in world]
    words = [x for x in words if not w.named(x)]
    if not words or not objects:
        return
    for i in range(len(PHRASINGS["absent"])):
        X = words[int(rng.integers(len(words)))]
        B = name(objects[int(rng.integers(len(objects)))].id)
        P = _label_names(present_parts[int(rng.integers(len(present_parts)))])[0] if present_parts else B
        found.setdefault("absent", []).append(("absent", {"X": X, "B": B, "P": P}, (), (), None))


def _iou(pred: np.ndarray, target: np.ndarray, universe: np.ndarray | None = None) -> float:
    """IoU of two sets of Gaussian ids, over `universe` (None: over every Gaussian)."""
    if universe is not None:
        pred, target = np.intersect1d(pred, universe), np.intersect1d(target, universe)
    union = np.union1d(pred, target).size
    return float(np.intersect1d(pred, target).size / union) if union else 0.0


def evaluate_queries(graph, truth, queries: list[GeneratedQuery], *, parser: str = "rules",
                     query=None, encoder=None) -> QueryReport:
    """Answer every query with CoR (parsed chain, beam search) and flat retrieval (Supp B) and score both
    (see the module docstring), with the `lego_graph.settings.QuerySettings` `query` (default its
    defaults). A text the parser refuses gets no CoR answer (a no-match)."""
    from lego_graph import query as q
    from lego_graph.encoders import resolve_text_encoder
    from lego_graph.errors import ParseError
    from lego_graph.settings import QuerySettings

    model = q.default_model(graph)
    encoder = encoder or resolve_text_encoder(model)
    universe = np.unique(np.concatenate([n.members for n in graph.at_level(1)])) if graph.levels else np.zeros(0)
    report = QueryReport()
    query = query or QuerySettings()
    none = np.zeros(0, np.int64)
    for gq in queries:
        target = none if gq.negative else np.flatnonzero(
            truth.gaussian_ids[:, truth.nodes[gq.target].depth] == gq.target)
        parsed, cor_node, cor_members = None, None, none
        try:
            chain = q.parse(gq.text, parser)
        except ParseError:
            chain = None
        if chain is not None:
            parsed = (tuple(chain.objects), tuple(chain.relations))
            cor = q.query(graph, chain, mode="chain", encoder=encoder, model_id=model, beam=query.beam,
                          descend=query.descend, rel=query.rel)
            if cor.best is not None and not cor.no_match:
                cor_node = cor.best.node_id
                cor_members = graph.node(cor_node).members
        flat = q.query(graph, gq.text, mode="flat", encoder=encoder, model_id=model, levels=query.flat_levels,
                       ratio=query.ratio)
        flat_nodes = [] if flat.no_match else [h.node_id for h in flat.results]
        flat_members = np.concatenate([graph.node(i).members for i in flat_nodes]) if flat_nodes else none
        ious = [0.0 if gq.negative else _iou(m, target, u) for m in (cor_members, flat_members) for u in (None, universe)]
        report.scores.append(QueryScore(gq, parsed, cor_node, ious[0], ious[1], flat_nodes, ious[2], ious[3]))
    return report
