"""The query generator (lego.eval.queries) on a hand-made kitchen ground truth, and the query metrics
(IoU over every Gaussian, false positives, no-match precision and recall) on hand-made answers."""

from __future__ import annotations

import re

import numpy as np
import pytest

from lego.eval.queries import (NEGATIVE_FORMS, PHRASINGS, GeneratedQuery, QueryReport, QueryScore, _iou,
                               _parsed_as_meant, generate_queries)
from lego.synthetic.groundtruth import GroundTruth, GTNode
from lego.synthetic.vocabulary import encoder_names, query_names

# root 0; mug 1 (body 2, handle 3) on cardboard box 4 (lid 5 > flap 6, label 7); teapot 8 (body 9,
# handle 10, spout 11, lid 12 > knob 13) next to the box; a second mug 14 (body 15, handle 16) on
# nothing, far left
_NODES = [("scene", None), ("mug", 0), ("body", 1), ("handle", 1), ("cardboard box", 0), ("lid", 4), ("flap", 5),
          ("label", 4), ("teapot", 0), ("body", 8), ("handle", 8), ("spout", 8), ("lid", 8), ("knob", 12),
          ("mug", 0), ("body", 14), ("handle", 14)]


def _truth() -> GroundTruth:
    nodes, depth, obj = [], {None: -1}, {}
    for i, (label, parent) in enumerate(_NODES):
        depth[i] = depth[parent] + 1
        obj[i] = -1 if parent is None else i if parent == 0 else obj[parent]
        nodes.append(GTNode(i, label, depth[i], parent, None if i == 0 else "t", obj[i]))
    leaves = [i for i in range(1, len(_NODES)) if not any(p == i for _, p in _NODES)]
    path = np.zeros((len(nodes), 4), np.int64)
    for n in nodes[1:]:
        path[n.id] = path[n.parent]
        path[n.id, n.depth:] = n.id
    ids = np.repeat(path[leaves], 2, axis=0)  # two Gaussians per leaf
    # the first view, 1 x 10 pixels at depth 1: mug 14 | mug 1 over box 4 | teapot 8
    row = np.array([14, 14, -1, 1, 4, 4, -1, -1, 8, 8])
    maps = np.stack([np.where(row >= 0, 0, -1), row, row, row]).reshape(4, 1, 10).astype(np.int32)
    relations = [(1, "on", 4), (8, "next_to", 4)]
    return GroundTruth(nodes, relations, [], ids, ["v0"], maps={0: maps})


@pytest.fixture(scope="module")
def queries():
    return generate_queries(_truth())


def test_every_form_has_at_least_eight_phrasings():
    assert all(len(p) >= 8 for p in PHRASINGS.values()), {k: len(v) for k, v in PHRASINGS.items()}


def test_the_set_is_deterministic_per_seed(queries):
    assert generate_queries(_truth()) == queries
    other = generate_queries(_truth(), seed=1)
    assert [q.text for q in other] != [q.text for q in queries]


def test_each_positive_has_exactly_its_target_and_is_named_with_query_words(queries):
    truth = _truth()
    positives = [q for q in queries if not q.negative]
    assert {q.form for q in positives} == {"part-of", "sub-part", "on", "under", "near", "left-right", "with",
                                           "part-in-context"}
    for q in positives:  # the chain ends at the target, named with a query word
        assert q.objects[-1] in query_names(truth.nodes[q.target].label), q
    text = " | ".join(q.text for q in queries)
    for label in ("mug", "cardboard box", "teapot", "handle", "spout", "lid", "body"):  # never the encoder's word
        for w in encoder_names(label):
            assert not re.search(rf"\b{w}\b", text), (label, w)
    # the mug on the box is one of two mugs: "the cup on the carton" picks it, "the cup's handhold" none
    on = [q for q in positives if q.form == "on"]
    assert on and all(q.target == 1 for q in on)
    assert not any(q.form == "part-of" and truth.nodes[q.target].label == "handle"
                   and truth.nodes[truth.nodes[q.target].parent].label == "mug" for q in positives)
    under = [q for q in positives if q.form == "under"]
    assert under and all(q.target == 4 for q in under)
    # in the first view the box lies left of the teapot; "the cup left of the carton" fits both mugs
    sides = {q.target: q.text for q in positives if q.form == "left-right"}
    assert set(sides) == {4, 8} and "left" in sides[4] and "right" in sides[8], sides


def test_negatives_have_no_answer_in_the_scene(queries):
    truth = _truth()
    negatives = [q for q in queries if q.negative]
    assert {q.form for q in negatives} == set(NEGATIVE_FORMS)
    scene_words = {w for n in truth.nodes[1:] for w in (n.label, *query_names(n.label))}
    for q in negatives:
        if q.form == "absent":  # the object asked for is nowhere in the scene
            assert q.objects[-1] not in scene_words or q.objects[0] not in scene_words, q
        if q.form == "wrong-part":  # e.g. the cup's nozzle: the spout is the teapot's
            whole, part = q.objects
            owners = {truth.nodes[n.object].label for n in truth.nodes[1:] if part in query_names(n.label)}
            assert owners and all(whole not in query_names(o) for o in owners), q


def test_a_limit_keeps_a_balanced_prefix(queries):
    forms = {q.form for q in queries}
    assert generate_queries(_truth(), limit=len(forms)) == queries[:len(forms)]
    assert {q.form for q in queries[:len(forms)]} == forms


def test_iou_counts_every_gaussian_unless_told_otherwise():
    pred, target = np.array([0, 1, 2]), np.array([1, 2, 3, 4])
    assert _iou(pred, target) == pytest.approx(2 / 5)
    assert _iou(pred, target, universe=np.array([0, 1, 2])) == pytest.approx(2 / 3)  # 3, 4 unclustered


def _score(target, cor_node, iou=0.0) -> QueryScore:
    q = GeneratedQuery("q", ("a",), (), target, "absent" if target is None else "part-of", 0)
    return QueryScore(q, (("a",), ()), cor_node, iou, iou, [] if cor_node is None else [cor_node], iou, iou)


def test_an_answered_negative_is_a_false_positive():
    scores = [_score(3, 3, 1.0), _score(3, 5, 0.2), _score(4, None),  # a positive answered no-match
              _score(None, 7), _score(None, None), _score(None, None)]  # one negative answered
    cor = QueryReport(scores).summary()["cor"]
    assert cor["false_positives"] == 1
    assert cor["no_match_recall"] == pytest.approx(2 / 3)  # two of the three negatives
    assert cor["no_match_precision"] == pytest.approx(2 / 3)  # three no-match answers, one on a positive
    assert cor["mIoU"] == pytest.approx(1.2 / 3) and cor["accuracy"] == pytest.approx(1 / 3)


def test_a_chain_is_parsed_as_meant_up_to_a_noun_s_number():
    q = GeneratedQuery("the petals of the bloom", ("bloom", "petals"), ("hier",), 3, "part-of", 0)
    as_meant = QueryScore(q, (("bloom", "petal"), ("hier",)), 3, 1.0, 1.0, [3], 1.0, 1.0)
    assert _parsed_as_meant(as_meant)
    for parsed in ((("bloom petal",), ()), (("bloom", "petal"), ("adj",)), None):
        assert not _parsed_as_meant(QueryScore(q, parsed, 3, 1.0, 1.0, [3], 1.0, 1.0))
    assert QueryReport([as_meant, QueryScore(q, None, None, 0, 0, [], 0, 0)]).summary()["parsed_as_generated"] == 0.5
