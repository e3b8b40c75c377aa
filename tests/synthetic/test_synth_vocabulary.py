"""The world's vocabulary: every label has encoder words and (other) query words."""

from __future__ import annotations

import numpy as np
import pytest

from lego.errors import ConfigError
from lego.synthetic.templates import TEMPLATES, build_object
from lego.synthetic.vocabulary import STUFF_LABELS, encoder_names, labels, query_names


def _template_labels() -> set[str]:
    out = set()
    for name in TEMPLATES:
        for seed in range(3):  # optional parts (a label on the box, a lid on the teapot) vary by seed
            out |= {node.label for node, _ in build_object(name, np.random.default_rng(seed)).walk()}
    return out


def test_every_template_and_stuff_label_is_covered():
    every = _template_labels() | set(STUFF_LABELS)
    assert every <= set(labels())
    for label in every:
        enc, qry = encoder_names(label), query_names(label)
        assert enc and enc[0] == label
        assert not set(enc) & set(qry), label
        assert all(isinstance(w, str) and w.strip() for w in enc + qry)


def test_synonyms_a_person_would_use():
    assert "cup" in query_names("mug")
    assert "teddy" in query_names("plush bear")
    assert "carton" in query_names("cardboard box")
    assert "kettle" in query_names("teapot")
    assert "cup" not in encoder_names("mug")
    # most labels have a synonym, so the queries are not the encoder's own words
    assert sum(bool(query_names(lb)) for lb in labels()) >= 0.8 * len(labels())


def test_unknown_label_is_a_clear_error():
    with pytest.raises(ConfigError, match="no vocabulary for label 'spaceship'"):
        encoder_names("spaceship")
