"""The words of the synthetic world: how the simulated image encoder names a node, how people ask.

A real vision-language encoder was never trained on this world's template labels: a crop of a mug
lands near "mug" and "coffee mug", while a person asks for "the cup" or "the coffee cup". The
simulated encoder (`lego.synthetic.encoder`) embeds a node from `encoder_names(label)`; query
generators phrase queries with `query_names(label)`, a disjoint set of other words for the same
thing, so that retrieval is tested on synonyms rather than on the encoder's own word.

Every node label of the templates (`lego.synthetic.templates`) has an entry, and so have the
regions that are not template nodes but that SAM's automatic generator still cuts out of an image:
`STUFF_LABELS` (the background, the floor and the back wall the background stands for, shadows).
Labels are shared between templates ("handle" of the pitcher and of the mug, "seat" of the chair
and of the bicycle), so the words of a label suit all its templates; where no natural synonym
does, `query_names` is empty.
"""

from __future__ import annotations

from lego.errors import ConfigError

__all__ = ["STUFF_LABELS", "encoder_names", "query_names", "labels"]

STUFF_LABELS = ("background", "floor", "back wall", "shadow")

# label -> (encoder words, label first; query words, disjoint from them)
_WORDS: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {
    # flowerpot
    "flowerpot": (("flowerpot", "potted plant"), ("planter", "plant pot", "houseplant")),
    "pot": (("pot", "clay pot"), ("terracotta pot", "plant container")),
    "soil": (("soil", "dirt"), ("earth", "potting compost")),
    "bouquet": (("bouquet", "bunch of flowers"), ("posy", "flower arrangement")),
    "flower": (("flower", "flowering stem"), ("daisy", "single bloom")),
    "stem": (("stem",), ("stalk",)),
    "leaf": (("leaf",), ("foliage", "green leaflet")),
    "blossom": (("blossom", "flower head"), ("bloom", "floret")),
    "petal": (("petal",), ("petals",)),
    "flower center": (("flower center", "flower centre"), ("pistil", "stamens")),
    # plush bear
    "plush bear": (("plush bear", "stuffed bear"), ("teddy", "teddy bear", "soft toy")),
    "head": (("head",), ()),
    "face": (("face",), ("visage",)),
    "ear": (("ear",), ()),
    "eye": (("eye",), ("button eye",)),
    "snout": (("snout",), ()),
    "muzzle": (("muzzle",), ()),
    "nose": (("nose",), ("button nose",)),
    "mouth": (("mouth",), ("lips", "smile")),
    "body": (("body",), ("belly",)),
    "arm": (("arm",), ("paw",)),
    "leg": (("leg",), ("limb",)),
    # cardboard box
    "cardboard box": (("cardboard box", "box"), ("carton", "package", "parcel")),
    "walls": (("walls", "box sides"), ("side panels",)),
    "wall": (("wall", "box side"), ("panel",)),
    "lid": (("lid",), ("cover",)),
    "flap": (("flap",), ("tab",)),
    "tape": (("tape", "packing tape"), ("sellotape", "adhesive strip")),
    "label": (("label", "printed label"), ("sticker", "tag")),
    # bicycle
    "bicycle": (("bicycle",), ("bike", "cycle")),
    "wheel": (("wheel",), ()),
    "tyre": (("tyre",), ("tire",)),
    "rim": (("rim",), ("hoop",)),
    "hub": (("hub",), ("axle",)),
    "spokes": (("spokes",), ("spoke",)),
    "frame": (("frame", "bike frame"), ("chassis",)),
    "seat": (("seat",), ()),
    "handlebar": (("handlebar", "handlebars"), ("steering bar",)),
    "bar": (("bar",), ("crossbar",)),
    "grip": (("grip",), ("handgrip",)),
    # lamp
    "lamp": (("lamp",), ("light", "lantern")),
    "base": (("base",), ("stand", "foot")),
    "pole": (("pole",), ("post", "column")),
    "shade": (("shade",), ("lampshade",)),
    "bulb": (("bulb", "light bulb"), ("globe",)),
    # pitcher, mug, teapot
    "pitcher": (("pitcher",), ("jug", "ewer")),
    "mug": (("mug", "coffee mug"), ("cup", "coffee cup")),
    "teapot": (("teapot",), ("kettle", "tea kettle")),
    "handle": (("handle",), ("handhold",)),
    "spout": (("spout",), ("nozzle",)),
    "knob": (("knob",), ("finial",)),
    # rolling pin
    "rolling pin": (("rolling pin",), ("dough roller", "pastry pin")),
    "roller": (("roller",), ("barrel", "cylinder")),
    # furniture
    "table": (("table",), ("desk",)),
    "top": (("top", "tabletop"), ("surface", "worktop")),
    "chair": (("chair",), ()),
    "backrest": (("backrest",), ("back", "chair back")),
    # stuff
    "background": (("background",), ("backdrop", "scenery")),
    "floor": (("floor",), ("ground", "flooring")),
    "back wall": (("back wall", "room wall"), ("partition",)),
    "shadow": (("shadow",), ("dark patch", "shadowed area")),
}


def _entry(label: str) -> tuple[tuple[str, ...], tuple[str, ...]]:
    try:
        return _WORDS[label]
    except KeyError:
        raise ConfigError(f"no vocabulary for label {label!r}; add it to lego.synthetic.vocabulary") from None


def encoder_names(label: str) -> tuple[str, ...]:
    """The words the simulated image encoder embeds a node of `label` as (the label itself first)."""
    return _entry(label)[0]


def query_names(label: str) -> tuple[str, ...]:
    """Other words a person would use for `label` in a query (disjoint from `encoder_names`; may be
    empty where no natural synonym suits every template that uses the label)."""
    return _entry(label)[1]


def labels() -> tuple[str, ...]:
    """Every label with a vocabulary entry (template node labels and `STUFF_LABELS`)."""
    return tuple(_WORDS)
