"""The offline `rules` parser: a table of English phrasings -> chains, refusals, and fuzzing."""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lego_graph.errors import ParseError
from lego_graph.parsers import Chain, get_parser
from lego_graph.parsers.rules import RulesParser, parse_rules, singularise

H, A = "hier", "adj"

PHRASINGS = [
    # the paper's examples (Supp A.3, Sec 4)
    ("Find the handle of the pitcher beside the rolling pin", ["rolling pin", "pitcher", "handle"], [A, H]),
    ("the mug on a cardboard box next to the bicycle", ["bicycle", "cardboard box", "mug"], [A, A]),
    ("the dried flowers in the flowerpot", ["flowerpot", "dried flower"], [H]),
    ("Segment the logo on Pringles chip", ["pringles chip", "logo"], [A]),
    ("flowerpot dried flowers in the flowerpot", ["flowerpot", "flowerpot dried flower"], [H]),
    # single phrases
    ("pirate hat", ["pirate hat"], []),
    ("The Pirate Hats!", ["pirate hat"], []),
    ("  a   red   mug  ", ["red mug"], []),
    ("Show me the teapot.", ["teapot"], []),
    ("where is the bicycle?", ["bicycle"], []),
    ("Where's the rolling pin", ["rolling pin"], []),
    ("Locate all the knives", ["knife"], []),
    ("Could you please find the glasses for me?", ["glasses"], []),
    ("Can you show me where the wheels are", ["wheel"], []),
    # part-whole (hier)
    ("the wheel of the bicycle", ["bicycle", "wheel"], [H]),
    ("the bicycle's wheel", ["bicycle", "wheel"], [H]),
    ("the car's door's handle", ["car", "door", "handle"], [H, H]),
    ("the handle of the door of the car", ["car", "door", "handle"], [H, H]),
    ("the lid from the teapot", ["teapot", "lid"], [H]),
    ("the screen that is part of the laptop", ["laptop", "screen"], [H]),
    ("the flowers inside the vase", ["vase", "flower"], [H]),
    ("the coins inside of the jar", ["jar", "coin"], [H]),
    ("the spoon in the cup", ["cup", "spoon"], [H]),
    ("the pitcher with a handle", ["handle", "pitcher"], [H]),
    ("the box containing the mugs", ["mug", "box"], [H]),
    ("the vase filled with roses", ["rose", "vase"], [H]),
    ("the light mounted on the truck", ["truck", "light"], [H]),
    ("the pitcher's handle beside the rolling pin", ["rolling pin", "pitcher", "handle"], [A, H]),
    ("the children's toys", ["child", "toy"], [H]),
    ("the dogs' bowls", ["dog", "bowl"], [H]),
    # adjacency
    ("the cup beside the plate", ["plate", "cup"], [A]),
    ("the cup next to the plate", ["plate", "cup"], [A]),
    ("the chair near the window", ["window", "chair"], [A]),
    ("the lamp by the sofa", ["sofa", "lamp"], [A]),
    ("the cat under the table", ["table", "cat"], [A]),
    ("the bag behind the door", ["door", "bag"], [A]),
    ("the stool in front of the counter", ["counter", "stool"], [A]),
    ("the shelf above the desk", ["desk", "shelf"], [A]),
    ("the rug below the bed", ["bed", "rug"], [A]),
    ("the book on top of the shelves", ["shelf", "book"], [A]),
    ("the cup to the left of the plate", ["plate", "cup"], [A]),
    ("the cup on the right of the plate", ["plate", "cup"], [A]),
    ("the broom leaning against the wall", ["wall", "broom"], [A]),
    ("the mug that is sitting on the box", ["box", "mug"], [A]),
    ("the mug which is placed right next to the kettle", ["kettle", "mug"], [A]),
    ("the table with a vase on it", ["vase", "table"], [A]),
    ("the benches opposite the fountain", ["fountain", "bench"], [A]),
    ("the standing lamp close to the sofa", ["sofa", "standing lamp"], [A]),
    # mixed chains
    ("the knives in the drawer under the counter", ["counter", "drawer", "knife"], [A, H]),
    ("Find the spout of the teapot on the tray next to the sink", ["sink", "tray", "teapot", "spout"], [A, A, H]),
    ("the wheel of the bike near the tree", ["tree", "bike", "wheel"], [A, H]),
    ("the leaves of the plant on the windowsill", ["windowsill", "plant", "leaf"], [A, H]),
    ("highlight the buttons on the remote beside the TV", ["tv", "remote", "button"], [A, A]),
    ("Please locate the mug on the table's corner", ["table", "corner", "mug"], [H, A]),
    ("the cup, on the plate, beside the teapot", ["teapot", "plate", "cup"], [A, A]),
    ("salt and pepper shakers by the stove", ["stove", "salt and pepper shaker"], [A]),
    ("the t-shirt on the chair", ["chair", "t-shirt"], [A]),
    ("THE MUG ON THE BOX", ["box", "mug"], [A]),
    ("the mug over there", ["mug"], []),
    ("the cookies in the jar in this image", ["jar", "cookie"], [H]),
]


def test_the_table_has_at_least_forty_phrasings():
    assert len(PHRASINGS) >= 40


@pytest.mark.parametrize(("text", "objects", "relations"), PHRASINGS, ids=[p[0][:40] for p in PHRASINGS])
def test_phrasings(text, objects, relations):
    chain = parse_rules(text)
    assert (chain.objects, chain.relations) == (tuple(objects), tuple(relations))


@pytest.mark.parametrize(("text", "types"), [
    ("the mug on the box", ["on"]),
    ("the mug on top of the box", ["on"]),
    ("the mug that is sitting on the box", ["on"]),
    ("the cat under the table", ["under"]),
    ("the rug beneath the bed", ["under"]),
    ("the rug below the bed", ["under"]),
    ("the shelf above the desk", ["above"]),
    ("the cup next to the plate", ["beside"]),
    ("the cup beside the plate", ["beside"]),
    ("the chair near the window", [None]),
    ("the lamp by the sofa", [None]),
    ("the spoon in the cup", ["inside"]),
    ("the flowers inside the vase", ["inside"]),
    ("the wheel of the bicycle", [None]),
    ("the table with a vase on it", ["under"]),
    ("the handle of the mug on the box next to the bicycle", ["beside", "on", None]),
    ("the pitcher's handle beside the rolling pin", ["beside", None]),
])
def test_directed_types(text, types):
    chain = parse_rules(text)
    assert list(chain.types) == types
    assert chain.paper() == Chain(chain.objects, chain.relations) and chain.paper().types == (None,) * len(types)


@pytest.mark.parametrize(("text", "match"), [
    ("", "empty"),
    ("   \n\t", "empty"),
    ("find", "names no object"),
    ("show me the", "names no object"),
    ("?!...", "names no object"),
    ("on the table", "'on' has no object before it"),
    ("the mug on", "nothing follows 'on'"),
    ("the mug on next to the box", "between 'on' and 'next to'"),
    ("'s handle", "has no object before it"),
])
def test_refusals_say_what_is_wrong(text, match):
    with pytest.raises(ParseError, match=match):
        parse_rules(text)


def test_non_strings_and_overlong_chains_are_refused():
    with pytest.raises(ParseError, match="string"):
        parse_rules(42)
    with pytest.raises(ParseError, match="1 to 16 objects"):
        parse_rules(" on ".join(["box"] * 17))


@pytest.mark.parametrize(("plural", "singular"), [
    ("flowers", "flower"), ("boxes", "box"), ("benches", "bench"), ("dishes", "dish"), ("berries", "berry"),
    ("knives", "knife"), ("leaves", "leaf"), ("shoes", "shoe"), ("potatoes", "potato"), ("gloves", "glove"),
    ("glasses", "glasses"), ("scissors", "scissors"), ("cactus", "cactus"), ("bus", "bus"), ("people", "person"),
    ("cookies", "cookie"), ("glass", "glass"), ("mug", "mug"), ("tv", "tv"), ("keys", "key"),
])
def test_singularise(plural, singular):
    assert singularise(plural) == singular


def test_rules_is_the_default_parser():
    p = get_parser()
    assert isinstance(p, RulesParser) and p.parse("the mug on the box") == Chain(("box", "mug"), ("adj",), ("on",))


@settings(max_examples=400, deadline=None)
@given(st.text(max_size=200))
def test_fuzz_any_text_gives_a_chain_or_a_parse_error(text):
    try:
        chain = parse_rules(text)
    except ParseError as exc:
        assert str(exc)
        return
    assert isinstance(chain, Chain) and 1 <= len(chain) and len(chain.relations) == len(chain) - 1
    assert all(o.strip() for o in chain.objects)


WORDS = st.sampled_from(
    "the a of on in with beside next to near by under behind front above below 's find show me where is "
    "mug box handle pitcher rolling pin it that sitting please ? , . inside".split()
)


@settings(max_examples=400, deadline=None)
@given(st.lists(WORDS, max_size=25).map(" ".join))
def test_fuzz_english_like_word_salad(text):
    try:
        chain = parse_rules(text)
    except ParseError:
        return
    assert all(o and o == o.strip() for o in chain.objects)
    assert set(chain.relations) <= {"hier", "adj"}
