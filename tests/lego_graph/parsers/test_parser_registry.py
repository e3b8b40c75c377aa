"""`Chain` validation and the parser registry: built-ins, runtime registrations, entry points."""

from __future__ import annotations

import sys
import textwrap

import pytest

from lego_graph.errors import ParseError, ParserUnavailable
from lego_graph.parsers import Chain, available_parsers, get_parser, register_parser, unregister_parser
from lego_graph.parsers.openai_compat import OpenAIParser
from lego_graph.parsers.rules import RulesParser


def test_chain_validates_and_normalises():
    c = Chain(["rolling  pin", " pitcher", "handle "], ["adj", "hier"])
    assert c.objects == ("rolling pin", "pitcher", "handle") and c.relations == ("adj", "hier")
    assert c.target == "handle" and len(c) == 3
    assert str(c) == "rolling pin -adj-> pitcher -hier-> handle"
    assert Chain.from_json(c.to_json()) == c
    assert c.to_json() == {"objects": ["rolling pin", "pitcher", "handle"], "relations": ["adj", "hier"],
                           "types": [None, None]}
    typed = Chain(c.objects, c.relations, ("beside", None))
    assert str(typed) == "rolling pin -beside-> pitcher -hier-> handle" and Chain.from_json(typed.to_json()) == typed
    assert typed != c and typed.paper() == c
    with pytest.raises(ParseError, match="cannot have type 'on'"):
        Chain(c.objects, c.relations, (None, "on"))
    with pytest.raises(ParseError, match="needs 2 types"):
        Chain(c.objects, c.relations, ("on",))


@pytest.mark.parametrize(("objects", "relations", "match"), [
    ((), (), "1 to 16 objects"),
    (("a", "b"), (), "needs 1 relations"),
    (("a",), ("adj",), "needs 0 relations"),
    (("a", "b"), ("near",), "must be one of"),
    (("a", ""), ("adj",), "object 2 must be a non-empty string"),
    (("a", 3), ("adj",), "object 2"),
    ("mug", (), "list of strings"),
    (("a",), "adj", "list of strings"),
    (("x" * 201,), (), "at most 200"),
])
def test_chain_refuses_malformed_chains(objects, relations, match):
    with pytest.raises(ParseError, match=match):
        Chain(objects, relations)


def test_chain_from_json_refuses_non_objects():
    with pytest.raises(ParseError):
        Chain.from_json(["mug"])


def test_builtins_are_available():
    assert {"rules", "openai"} <= set(available_parsers())
    assert isinstance(get_parser("rules"), RulesParser)
    assert isinstance(get_parser("openai", base_url="http://127.0.0.1:9/v1", model="m"), OpenAIParser)


def test_unknown_parsers_are_refused_with_the_list():
    with pytest.raises(ParserUnavailable, match=r"unknown query parser 'nope'.*openai.*rules.*lego_graph.parsers"):
        get_parser("nope")


class Upper:
    def __init__(self, prefix=""):
        self.prefix = prefix

    def parse(self, text):
        return Chain((self.prefix + text.upper(),))


def test_runtime_registration_takes_options_and_wins_over_builtins():
    register_parser("upper", Upper)
    register_parser("rules", Upper)
    try:
        assert get_parser("upper", prefix="> ").parse("mug") == Chain(("> MUG",))
        assert get_parser("rules").parse("mug") == Chain(("MUG",))
        assert "upper" in available_parsers()
    finally:
        unregister_parser("upper")
        unregister_parser("rules")
    assert isinstance(get_parser("rules"), RulesParser)


def test_failing_or_invalid_factories_are_reported():
    register_parser("bad-options", Upper)
    register_parser("no-parse", lambda: object())
    try:
        with pytest.raises(ParserUnavailable, match="failed to start: TypeError"):
            get_parser("bad-options", colour="red")
        with pytest.raises(ParserUnavailable, match="no parse"):
            get_parser("no-parse")
    finally:
        unregister_parser("bad-options")
        unregister_parser("no-parse")
    with pytest.raises(ParserUnavailable):
        register_parser("", Upper)
    with pytest.raises(ParserUnavailable):
        register_parser("x", None)


@pytest.fixture
def plugin_dist(tmp_path, monkeypatch):
    """A real installed distribution (dist-info on sys.path) declaring parser entry points."""
    (tmp_path / "fake_parser_plugin.py").write_text(textwrap.dedent("""
        from lego_graph.parsers import Chain
        class Reverse:
            def __init__(self, sep=" "):
                self.sep = sep
            def parse(self, text):
                words = text.split()
                return Chain(tuple(reversed(words)), ("adj",) * (len(words) - 1))
    """))
    info = tmp_path / "fake_parser_plugin-1.0.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: fake-parser-plugin\nVersion: 1.0\n")
    (info / "entry_points.txt").write_text(
        "[lego_graph.parsers]\nreverse = fake_parser_plugin:Reverse\nbroken = no_such_module_x:Parser\n"
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    yield
    sys.modules.pop("fake_parser_plugin", None)


def test_entry_point_parsers_load(plugin_dist):
    assert {"reverse", "broken"} <= set(available_parsers())
    assert get_parser("reverse").parse("mug box") == Chain(("box", "mug"), ("adj",))
    with pytest.raises(ParserUnavailable, match="no_such_module_x.*ModuleNotFoundError"):
        get_parser("broken")
