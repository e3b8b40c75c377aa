"""`rules`: the default, offline English query parser (Supp A.3 "LLM Query Parsing", without an LLM).

The paper prompts an LLM to turn an instruction into a coarse-to-fine chain; this parser does the
same for the common English forms with fixed rules, so queries work with no network.

The text is case-folded; typographic apostrophes become ``'``; punctuation other than in-word
hyphens and apostrophes is dropped; then, on the word sequence:

1. **Request words** at the start are removed, repeatedly ("find", "segment", "show me",
   "where is", "locate", "can you please", ...), and meta words at the end ("please", "in the scene",
   "in this image", "?").
2. **Relation phrases** split the rest into noun phrases ``p_0 rel_1 p_1 rel_2 p_2 ...`` (longest
   phrase first, so "in front of" wins over "in"). A relative clause's filler words just before a
   relation are dropped ("the mug *that is sitting* on the box"), as are a trailing "<relation> it"
   ("the table with a vase on it": the vase is *on* the table, so that link takes "on"'s kind).
3. **Possessives** ``A's B`` are rewritten ``B of A`` ("the pitcher's handle" = "the handle of the
   pitcher"), chains of them too ("the car's door's handle").
4. **Noun phrases** lose articles and determiners (a, an, the, this, some, ...); the head noun (the
   last word) is singularised ("dried flowers" -> "dried flower"). An empty phrase is a `ParseError`.
5. The chain is the phrases in **reverse text order** with their relations: English puts the target
   first and its anchors after it, so ``p_0`` (the head of the whole phrase) is the chain's last
   object, the target, and the anchors come first, coarse to fine.

Relation kinds (the paper is silent beyond its examples; the decisions):

- ``hier`` (part-whole, parent <-> child): "of", "'s", "from", "part of", "belonging to",
  "attached to", "mounted on"; containment "in", "inside", "inside of", "within", "into" (the paper's
  "dried flowers in the flowerpot" is hier: the flowers are a child segment of the pot); and the
  possessive "with", "containing", "holding", "having", "that has", "full of", "filled with".
  "The pitcher with a handle" asks for the pitcher: by rule 5 the chain is [handle, pitcher] with
  hier, so the search enters at handles and steps up to their parent, and the target is the pitcher.
- ``adj`` (spatial adjacency, bounding spheres intersect): "on" (the paper's "mug on a cardboard
  box" is adj: a mug is not a part of the box), "on top of", "beside", "next to", "near", "by",
  "close to", "under", "below", "beneath", "above", "over", "behind", "in front of", "at",
  "against", "around", "left of", "right of", "opposite", "between", "among", ...

Directed types (beyond the paper; `RELATION_TYPES`, used by the beam search where the graph has
``rel`` edges, see `lego_graph.query`): ``on`` ("on", "onto", "upon", "on top of", "atop", and
"sitting on" / "resting on" by the filler rule), ``above`` ("above", "over"), ``under`` ("under",
"underneath", "beneath", "below"), ``beside`` ("beside", "next to", "alongside", "adjacent to",
"left of", "right of", ...) and ``inside`` (the containment words above, kind hier). "near", "by",
"close to", "nearby", "behind", "in front of", "against", ... stay untyped: plain adjacency, which
is what "near" means here (bounding spheres that meet). "... with a vase on it" gives the inverse
type: the table is *under* the vase.

Known limits: chains are linear, so "the mug on the box next to the bicycle" reads "box next to the
bicycle" (right-branching, the paper's reading); "and" is not a separator ("salt and pepper shaker"
stays one phrase); an "of" inside a name ("cup of coffee") becomes a hier step.
"""

from __future__ import annotations

import re
import unicodedata

from lego_graph.errors import ParseError, echoed
from lego_graph.parsers.base import Chain

__all__ = ["RulesParser", "HIER_PHRASES", "ADJ_PHRASES", "TYPED_PHRASES", "singularise", "parse_rules", "known_words"]

HIER_PHRASES: tuple[str, ...] = (
    "of", "from", "part of", "a part of", "belonging to", "that belongs to", "which belongs to",
    "attached to", "mounted on", "fixed to",
    "in", "inside", "inside of", "within", "into",
    "with", "containing", "that contains", "which contains", "holding", "that holds", "having",
    "that has", "which has", "full of", "filled with",
)
ADJ_PHRASES: tuple[str, ...] = (
    "on", "onto", "upon", "on top of", "atop", "beside", "next to", "near", "near to", "nearby",
    "by", "close to", "adjacent to", "alongside", "against", "under", "underneath", "beneath",
    "below", "above", "over", "behind", "in front of", "in back of", "at", "around", "left of",
    "right of", "to the left of", "to the right of", "on the left of", "on the right of",
    "opposite", "opposite to", "across from", "facing", "between", "among", "amid",
)
TYPED_PHRASES: dict[str, tuple[str, ...]] = {  # directed types (RELATION_TYPES) of some of the phrases
    "on": ("on", "onto", "upon", "on top of", "atop"),
    "above": ("above", "over"),
    "under": ("under", "underneath", "beneath", "below"),
    "beside": ("beside", "next to", "alongside", "adjacent to", "to the left of", "to the right of", "left of",
               "right of", "on the left of", "on the right of"),
    "inside": ("in", "inside", "inside of", "within", "into"),
}
_TYPE_OF = {tuple(p.split()): ty for ty, phrases in TYPED_PHRASES.items() for p in phrases}
_INVERSE = {"on": "under", "above": "under", "under": "above", "beside": "beside"}  # "the table with a vase on it"
_RELATIONS: dict[tuple[str, ...], str] = {
    **{tuple(p.split()): "hier" for p in HIER_PHRASES},
    **{tuple(p.split()): "adj" for p in ADJ_PHRASES},
}
_MAX_REL = max(len(k) for k in _RELATIONS)
_POSSESSIVE = "'s"

_REQUESTS = tuple(tuple(p.split()) for p in (
    "please", "kindly", "can you", "could you", "would you", "will you", "help me", "i want to",
    "i want", "i need to", "i need", "i'd like to", "i would like to", "i'd like", "i would like",
    "i am looking for", "i'm looking for", "looking for", "let's", "let us", "to", "me", "us",
    "find", "find me", "segment", "show me", "show", "where is", "where are", "where",
    "locate", "select", "highlight", "point to", "point at", "point out", "look for", "search for",
    "search", "get", "get me", "give me", "identify", "detect", "mark", "retrieve", "pick",
    "pick out", "grab", "what is", "which is", "is there", "are there", "there is", "display",
    "outline", "isolate", "fetch", "bring me", "tell me", "query",
))
_TRAILERS = tuple(tuple(p.split()) for p in (
    "please", "for me", "is", "are", "here", "there", "over there", "right there", "in the scene", "in this scene",
    "in the image", "in this image", "in the picture", "in this picture", "in the photo",
    "in this photo", "in the view", "in this view", "in the frame",
))
_DETERMINERS = frozenset(
    "a an the some this that these those its their his her my your our any each every all both "
    "which who whose".split()
)
_FILLERS = frozenset(
    "that which who is are was were be being sits sitting standing lies lying resting hangs hanging "
    "leaning leans placed located situated positioned found kept seen visible just right directly"
    .split()
)
_PRONOUNS = frozenset("it them itself themselves".split())

_INVARIANT = frozenset(
    "glasses scissors pants trousers jeans shorts tongs pliers binoculars headphones earphones "
    "goggles tweezers clothes news series species lens bus gas chassis christmas physics means "
    "sheep deer fish aircraft moose shrimp cactus octopus status canvas glass grass chess dress "
    "mattress bonus campus virus atlas iris tennis crossroads headquarters overalls "
    "sunglasses eyeglasses chopsticks".split()
)
_IRREGULAR = {
    "people": "person", "men": "man", "women": "woman", "children": "child", "mice": "mouse",
    "geese": "goose", "feet": "foot", "teeth": "tooth", "oxen": "ox", "dice": "die",
    "knives": "knife", "wives": "wife", "lives": "life", "leaves": "leaf", "loaves": "loaf",
    "shelves": "shelf", "halves": "half", "wolves": "wolf", "calves": "calf", "scarves": "scarf",
    "thieves": "thief", "selves": "self", "elves": "elf",
    "cacti": "cactus", "fungi": "fungus", "indices": "index", "matrices": "matrix",
    "vertices": "vertex", "radii": "radius", "appendices": "appendix",
    "potatoes": "potato", "tomatoes": "tomato", "heroes": "hero", "echoes": "echo",
    "mangoes": "mango", "volcanoes": "volcano", "dominoes": "domino", "buses": "bus",
    "lenses": "lens", "cookies": "cookie", "movies": "movie", "pies": "pie", "ties": "tie",
    "brownies": "brownie", "selfies": "selfie", "zombies": "zombie", "hoodies": "hoodie",
    "beanies": "beanie", "lies": "lie", "dies": "die", "species": "species",
}
_CONTRACTIONS = re.compile(r"\b(where|what|which|who|it|that|there|here)'s\b")
_WORD = re.compile(r"'s|[^\W_]+(?:['-][^\W_]+)*")


def known_words() -> frozenset[str]:
    """Every word the rules give a role (relations, request and meta words, determiners, fillers)."""
    phrases = [*HIER_PHRASES, *ADJ_PHRASES, *(" ".join(x) for x in _REQUESTS + _TRAILERS)]
    return frozenset(w for p in phrases for w in p.split()) | _DETERMINERS | _FILLERS | _PRONOUNS


def singularise(word: str) -> str:
    """The singular of an English noun (rules plus a table of irregulars; unknown forms kept)."""
    w = word
    if len(w) <= 3 or w in _INVARIANT or not w.isalpha():
        return w
    if w in _IRREGULAR:
        return _IRREGULAR[w]
    if w.endswith("ies"):
        return w[:-3] + "y"
    if w.endswith(("ches", "shes", "sses", "xes", "zzes")):
        return w[:-2]
    if w.endswith("s") and not w.endswith(("ss", "us", "is")):
        return w[:-1]
    return w


def _normalise(text: str) -> list[str]:
    text = unicodedata.normalize("NFKC", text).casefold()
    text = text.replace("\u2019", "'").replace("\u2018", "'").replace("`", "'")
    text = _CONTRACTIONS.sub(lambda m: m.group(1) + " is", text)  # where's -> where is
    text = re.sub(r"\blet's\b", "let us", text)
    text = re.sub(r"(?<=[^\W_])'s\b", " 's", text)  # pitcher's -> pitcher 's
    text = re.sub(r"(?<=[^\W_]s)'(?![^\W_])", " 's", text)  # pitchers' -> pitchers 's
    return _WORD.findall(text)


def _strip_affixes(tokens: list[str]) -> list[str]:
    changed = True
    while changed and tokens:
        changed = False
        for req in sorted(_REQUESTS, key=len, reverse=True):
            if tuple(tokens[: len(req)]) == req:
                tokens = tokens[len(req):]
                changed = True
                break
    changed = True
    while changed and tokens:
        changed = False
        for tr in sorted(_TRAILERS, key=len, reverse=True):
            if len(tokens) > len(tr) and tuple(tokens[-len(tr):]) == tr:
                tokens = tokens[: -len(tr)]
                changed = True
                break
    return tokens


def _split(tokens: list[str]) -> tuple[list[list[str]], list[str], list[str | None], list[str]]:
    """Noun phrases ``[n + 1]`` (token lists), relation kinds ``[n]``, their types ``[n]`` (None:
    untyped) and the words that made them."""
    phrases: list[list[str]] = [[]]
    kinds: list[str] = []
    types: list[str | None] = []
    words: list[str] = []
    i = 0
    while i < len(tokens):
        if tokens[i] == _POSSESSIVE:
            phrases.append([])
            kinds.append(_POSSESSIVE)
            types.append(None)
            words.append(_POSSESSIVE)
            i += 1
            continue
        for n in range(min(_MAX_REL, len(tokens) - i), 0, -1):
            key = tuple(tokens[i: i + n])
            if key in _RELATIONS:
                while phrases[-1] and phrases[-1][-1] in _FILLERS:
                    phrases[-1].pop()
                phrases.append([])
                kinds.append(_RELATIONS[key])
                types.append(_TYPE_OF.get(key))
                words.append(" ".join(key))
                i += n
                break
        else:
            phrases[-1].append(tokens[i])
            i += 1
    return phrases, kinds, types, words


def _noun_phrase(tokens: list[str]) -> str:
    kept = [t for t in tokens if t not in _DETERMINERS]
    if kept:
        kept[-1] = singularise(kept[-1])
    return " ".join(kept)


def parse_rules(text: str) -> Chain:
    """Parse `text` into a coarse-to-fine `Chain` (see the module docstring); `ParseError` if it cannot."""
    if not isinstance(text, str):
        raise ParseError(f"a query must be a string, got {type(text).__name__}")
    if not text.strip():
        raise ParseError("the query is empty: name an object, e.g. 'the handle of the pitcher'")
    tokens = _strip_affixes(_normalise(text))
    if not tokens:
        raise ParseError(f"the query {echoed(text)} names no object (only request words or punctuation)")
    raw, kinds, types, words = _split(tokens)
    phrases = [_noun_phrase(p) for p in raw]
    if len(phrases) > 1 and phrases[-1] in _PRONOUNS:  # "... with a vase on it": the table is under the vase
        phrases.pop()
        last, last_type = kinds.pop(), types.pop()
        words.pop()
        if kinds and kinds[-1] != _POSSESSIVE:
            kinds[-1], types[-1] = last, _INVERSE.get(last_type)
    if phrases == [""]:
        raise ParseError(f"the query {echoed(text)} names no object (only request words and articles)")
    for k, p in enumerate(phrases):
        if not p:
            if k == 0:
                raise ParseError(f"in {echoed(text)}, {words[0]!r} has no object before it: say what to find first")
            if k == len(phrases) - 1:
                raise ParseError(f"in {echoed(text)}, nothing follows {words[-1]!r}: name the object it refers to")
            raise ParseError(f"in {echoed(text)}, no object stands between {words[k - 1]!r} and {words[k]!r}")
    # "A 's B 's C" -> "C of B of A": reverse each run joined by possessives
    out_p: list[str] = [phrases[0]]
    out_k: list[str] = []
    out_t: list[str | None] = []
    run_start = 0
    for kind, ty, p in zip(kinds, types, phrases[1:]):
        if kind == _POSSESSIVE:
            out_p.insert(run_start, p)
            out_k.insert(run_start, "hier")
            out_t.insert(run_start, None)
        else:
            out_p.append(p)
            out_k.append(kind)
            out_t.append(ty)
            run_start = len(out_p) - 1
    return Chain(tuple(reversed(out_p)), tuple(reversed(out_k)), tuple(reversed(out_t)))


class RulesParser:
    """The offline English rules (`parse_rules`) as a `QueryParser`; takes no options."""

    name = "rules"

    def parse(self, text: str) -> Chain:
        return parse_rules(text)
