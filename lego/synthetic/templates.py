"""The object library of the synthetic world: procedural templates with ground-truth part trees.

A template builds one object, deterministically from a random generator, as a tree of `Part`s in
the object's frame (z up, base centred at the origin, metres). Every node has a text label; only
leaves carry geometry (primitives) and a `Material`, so every node is exactly the union of its
leaves and each tree depth partitions its object. Depth here is relative to the object: the object
itself is depth 1 (a child of the scene root), its parts depth 2, and so on.

Templates (levels = depth of the deepest leaf):

| template | levels | tree |
|---|---|---|
| flowerpot | 5 | pot, soil, bouquet -> flower* -> stem, leaf, blossom -> petal*, flower center |
| plush bear | 4 | head -> face, ear x2, eye x2, snout -> muzzle, nose, mouth; body; arm x2; leg x2 |
| cardboard box | 3 | walls -> wall x4; lid -> flap x2, tape; label |
| bicycle | 3 | wheel x2 -> tyre, rim, hub, spokes; frame; seat; handlebar -> bar, grip x2 |
| lamp | 3 | base, pole, head -> shade, bulb |
| pitcher, mug, teapot | 2 | body, handle (+ spout; + lid, knob) |
| rolling pin | 2 | roller, grip x2 |
| table, chair | 2 | top, leg x4; seat, backrest, leg x4 |

Part classes recur across templates on purpose ("handle" on the pitcher, the mug and the teapot;
"grip" on the rolling pin and the bicycle; "leg" on the table, the chair and the bear; "body" on
several), so a flat retrieval of "handle" is ambiguous where "handle of the pitcher" is not.
Flowers of one bouquet differ in size (Fig. 2b of the paper: intra-class scale variance) and every
template takes a global `size` factor.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Callable, Iterator

import numpy as np

from lego.errors import ConfigError
from lego.synthetic.primitives import (
    Box, Cylinder, Disc, Ellipsoid, Frustum, Primitive, Surfels, Torus, aim, frame, pose, segment,
)

__all__ = ["Material", "Part", "Template", "TEMPLATES", "validate_part_tree", "build_object", "sample_part"]

PATTERNS = ("solid", "stripes", "checker", "noise")


@dataclass(frozen=True)
class Material:
    """A leaf's colour: a base RGB (0..1) with an optional pattern in primitive-local coordinates.

    ``stripes``: bands of `rgb2` across local `axis` with `freq` bands per metre; ``checker``: a 3D
    checkerboard of cell 1/`freq`; ``noise``: none besides the per-Gaussian brightness jitter
    `noise` that every pattern gets (a fabric/soil look when large).
    """

    rgb: tuple[float, float, float]
    pattern: str = "solid"
    rgb2: tuple[float, float, float] | None = None
    freq: float = 0.0
    axis: int = 2
    noise: float = 0.03

    def __post_init__(self) -> None:
        if self.pattern not in PATTERNS:
            raise ConfigError(f"unknown material pattern {self.pattern!r}; expected one of {PATTERNS}")
        if self.pattern in ("stripes", "checker") and (self.rgb2 is None or not self.freq > 0):
            raise ConfigError(f"pattern {self.pattern!r} needs rgb2 and freq > 0")

    def colors(self, local: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Per-sample RGB ``[n, 3]`` for primitive-local coordinates ``local [n, 3]``."""
        n = len(local)
        rgb = np.tile(np.asarray(self.rgb, float), (n, 1))
        if self.pattern == "stripes":
            on = np.floor(local[:, self.axis] * self.freq).astype(int) % 2 == 1
            rgb[on] = self.rgb2
        elif self.pattern == "checker":
            on = np.floor(local * self.freq).astype(int).sum(1) % 2 == 1
            rgb[on] = self.rgb2
        rgb *= 1.0 + rng.uniform(-self.noise, self.noise, (n, 1))
        return np.clip(rgb, 0.0, 1.0)


@dataclass
class Part:
    """A node of an object's ground-truth tree (geometry only on leaves)."""

    label: str
    children: list["Part"] = field(default_factory=list)
    prims: list[Primitive] = field(default_factory=list)
    material: Material | None = None

    @property
    def is_leaf(self) -> bool:
        return not self.children

    def walk(self, depth: int = 1) -> Iterator[tuple["Part", int]]:
        """Pre-order (node, depth) pairs, this node at `depth`."""
        yield self, depth
        for child in self.children:
            yield from child.walk(depth + 1)

    def levels(self) -> int:
        """Depth of the deepest leaf, this node counted as 1."""
        return 1 + max((c.levels() for c in self.children), default=0)

    def moved(self, T: np.ndarray) -> "Part":
        """A copy with every primitive re-posed by the 4x4 transform `T` (applied after their own)."""
        prims = [dataclasses.replace(p, T=T @ p.T) for p in self.prims]
        return Part(self.label, [c.moved(T) for c in self.children], prims, self.material)


def validate_part_tree(part: Part, max_levels: int = 5) -> None:
    """Raise `ConfigError` unless `part` is a valid object tree (labels, geometry only on leaves)."""
    for node, depth in part.walk():
        where = f"node {node.label!r} at depth {depth}"
        if not isinstance(node.label, str) or not node.label.strip():
            raise ConfigError(f"every node needs a non-empty text label ({where})")
        if node.is_leaf and (not node.prims or node.material is None):
            raise ConfigError(f"leaf {where} needs primitives and a material")
        if not node.is_leaf and (node.prims or node.material is not None):
            raise ConfigError(f"inner {where} must not carry geometry: put it in a leaf child")
    if not 2 <= part.levels() <= max_levels:
        raise ConfigError(f"object {part.label!r} has {part.levels()} levels; templates need 2..{max_levels}")


# -- colours ---------------------------------------------------------------------------------------
def _vary(rgb, rng: np.random.Generator, amount: float = 0.05) -> tuple[float, float, float]:
    return tuple(float(c) for c in np.clip(np.asarray(rgb) + rng.uniform(-amount, amount, 3), 0, 1))


def _pick(rng: np.random.Generator, palette) -> tuple[float, float, float]:
    return _vary(palette[int(rng.integers(len(palette)))], rng)


def _shade(rgb, factor: float) -> tuple[float, float, float]:
    return tuple(float(min(1.0, c * factor)) for c in rgb)


GLAZES = [(0.20, 0.35, 0.70), (0.85, 0.85, 0.80), (0.25, 0.55, 0.40), (0.75, 0.30, 0.25), (0.55, 0.40, 0.65)]
PETALS = [(0.90, 0.15, 0.20), (0.98, 0.80, 0.15), (0.95, 0.50, 0.70), (0.60, 0.30, 0.80), (0.97, 0.97, 0.95),
          (0.98, 0.55, 0.15)]
BRIGHT = [(0.85, 0.10, 0.10), (0.10, 0.35, 0.80), (0.10, 0.60, 0.30), (0.95, 0.75, 0.10), (0.10, 0.10, 0.12)]
WOOD = (0.62, 0.42, 0.24)


def _leaf(label: str, prims: list[Primitive], material: Material) -> Part:
    return Part(label, prims=prims, material=material)


# -- templates ---------------------------------------------------------------------------------------
def flowerpot(rng: np.random.Generator, size: float = 1.0) -> Part:
    s = size
    h, r0, r1 = 0.12 * s, 0.045 * s, 0.065 * s
    pot_rgb = _vary((0.72, 0.36, 0.22), rng)
    pot = _leaf("pot", [Frustum(r0, r1, h, bottom=True), Torus(r1 + 0.003 * s, 0.008 * s, T=pose((0, 0, h)))],
                Material(pot_rgb, "stripes", _shade(pot_rgb, 0.8), freq=25 / s, axis=2))
    z_soil = 0.9 * h
    soil = _leaf("soil", [Disc(0.95 * (r0 + 0.9 * (r1 - r0)), 0.95 * (r0 + 0.9 * (r1 - r0)), T=pose((0, 0, z_soil)))],
                 Material(_vary((0.25, 0.16, 0.10), rng), "noise", noise=0.25))
    flowers = []
    n_flowers = int(rng.integers(3, 6))
    for i in range(n_flowers):
        f = float(rng.uniform(0.55, 1.2))  # this flower's size: intra-class scale variance
        az = 2 * math.pi * (i + rng.uniform(-0.2, 0.2)) / n_flowers
        rad = rng.uniform(0.15, 0.55) * r1
        base = np.array([rad * math.cos(az), rad * math.sin(az), z_soil])
        tilt = rng.uniform(0.05, 0.45)
        d = np.array([math.sin(tilt) * math.cos(az), math.sin(tilt) * math.sin(az), math.cos(tilt)])
        top = base + d * rng.uniform(0.10, 0.22) * s
        stem = _leaf("stem", [segment(base, top, 0.0035 * s)], Material(_vary((0.20, 0.50, 0.15), rng)))
        mid = base + 0.45 * (top - base)
        out = np.array([math.cos(az + 1.2), math.sin(az + 1.2), 0.6])  # sideways and up
        leaf_len = 0.022 * f * s
        leaf_T = frame(mid + out / np.linalg.norm(out) * leaf_len, out, np.cross(out, [-out[1], out[0], 0.0]))
        leaf = _leaf("leaf", [Disc(leaf_len, 0.008 * f * s, T=leaf_T)], Material(_vary((0.15, 0.45, 0.12), rng)))
        head = aim(top, d + np.array([0, 0, 0.5]))
        rc = 0.011 * f * s
        centre = _leaf("flower center", [Ellipsoid((rc, rc, 0.6 * rc), T=head)],
                       Material(_vary((0.95, 0.75, 0.10), rng, 0.08), "noise", noise=0.12))
        petal_rgb = _pick(rng, PETALS)
        n_petals = int(rng.integers(5, 8))
        petals = []
        for k in range(n_petals):
            length, width = 0.022 * f * s, 0.009 * f * s
            T = head @ pose(yaw=2 * math.pi * k / n_petals) @ pose((0.8 * rc, 0, 0)) @ pose(pitch=-0.35) @ pose((length, 0, 0))
            petals.append(_leaf("petal", [Disc(length, width, T=T)],
                                Material(_shade(petal_rgb, 1.0 if k % 2 else 0.88), noise=0.04)))
        blossom = Part("blossom", petals + [centre])
        flowers.append(Part("flower", [stem, leaf, blossom]))
    return Part("flowerpot", [pot, soil, Part("bouquet", flowers)])


def pitcher(rng: np.random.Generator, size: float = 1.0) -> Part:
    s = size
    h, r0, r1 = 0.22 * s, 0.062 * s, 0.05 * s
    glaze = _pick(rng, GLAZES)
    body = _leaf("body", [Frustum(r0, r1, h, bottom=True), Frustum(r0 * 0.9, r1 * 0.88, h, bottom=False)],
                 Material(glaze, "stripes", _shade(glaze, 0.75), freq=14 / s, axis=2))
    handle = _leaf("handle", [Torus(0.06 * s, 0.011 * s, (math.pi / 2, 3 * math.pi / 2),
                                    T=pose((-0.052 * s, 0, 0.12 * s), roll=math.pi / 2))],
                   Material(_shade(glaze, 0.6)))
    spout = _leaf("spout", [Frustum(0.022 * s, 0.009 * s, 0.06 * s, bottom=False,
                                    T=aim((0.042 * s, 0, 0.2 * s), (1.0, 0, 0.9)))],
                  Material(_vary(_shade(glaze, 1.25), rng)))
    return Part("pitcher", [body, handle, spout])


def mug(rng: np.random.Generator, size: float = 1.0) -> Part:
    s = size
    r, h = 0.04 * s, 0.095 * s
    rgb = _pick(rng, GLAZES + BRIGHT[:3])
    body = _leaf("body", [Cylinder(r, h, bottom=True, top=False), Cylinder(0.9 * r, 0.97 * h, bottom=False, top=False),
                          Disc(0.9 * r, 0.9 * r, T=pose((0, 0, 0.08 * h))), Torus(0.95 * r, 0.05 * r, T=pose((0, 0, h)))],
                 Material(rgb, "stripes", _shade(rgb, 0.7), freq=30 / s, axis=2))
    handle = _leaf("handle", [Torus(0.032 * s, 0.0075 * s, (math.pi / 2, 3 * math.pi / 2),
                                    T=pose((-0.036 * s, 0, 0.05 * s), roll=math.pi / 2))],
                   Material(_vary(_shade(rgb, 0.55), rng)))
    return Part("mug", [body, handle])


def teapot(rng: np.random.Generator, size: float = 1.0) -> Part:
    s = size
    rgb = _pick(rng, GLAZES)
    a, c = 0.085 * s, 0.065 * s
    body = _leaf("body", [Ellipsoid((a, a, c), zmin=-0.8, T=pose((0, 0, 0.8 * c)))],
                 Material(rgb, "checker", _shade(rgb, 0.8), freq=35 / s))
    lid = _leaf("lid", [Ellipsoid((0.45 * a, 0.45 * a, 0.25 * c), zmin=0.0, T=pose((0, 0, 1.72 * c)))],
                Material(_shade(rgb, 0.7)))
    knob = _leaf("knob", [Ellipsoid((0.012 * s, 0.012 * s, 0.012 * s), T=pose((0, 0, 1.98 * c)))],
                 Material(_vary((0.15, 0.12, 0.10), rng)))
    handle = _leaf("handle", [Torus(0.045 * s, 0.009 * s, (math.pi / 2, 3 * math.pi / 2),
                                    T=pose((-0.075 * s, 0, 0.85 * c), roll=math.pi / 2))],
                   Material(_shade(rgb, 0.55)))
    spout = _leaf("spout", [Frustum(0.018 * s, 0.008 * s, 0.085 * s, bottom=False, T=aim((0.07 * s, 0, 0.7 * c), (1.0, 0, 1.1)))],
                  Material(_vary(_shade(rgb, 1.25), rng)))
    return Part("teapot", [body, lid, knob, handle, spout])


def rolling_pin(rng: np.random.Generator, size: float = 1.0) -> Part:
    s = size
    r, half = 0.028 * s, 0.12 * s
    wood = _vary(WOOD, rng)
    roller = _leaf("roller", [segment((-half, 0, r), (half, 0, r), r)],
                   Material(_shade(wood, 1.2), "stripes", _shade(wood, 1.05), freq=60 / s, axis=2))
    grip_rgb = _vary(_shade(wood, 0.65), rng)
    grips = [
        _leaf("grip", [segment((sign * half, 0, r), (sign * (half + 0.075 * s), 0, r), 0.013 * s),
                       Ellipsoid((0.017 * s, 0.017 * s, 0.017 * s), T=pose((sign * (half + 0.08 * s), 0, r)))],
              Material(grip_rgb))
        for sign in (-1, 1)
    ]
    return Part("rolling pin", [roller, *grips])


def cardboard_box(rng: np.random.Generator, size: float = 1.0) -> Part:
    s = size
    W, D, H = 0.24 * s * rng.uniform(0.9, 1.1), 0.17 * s * rng.uniform(0.9, 1.1), 0.14 * s * rng.uniform(0.9, 1.1)
    t = 0.004 * s
    card = _vary((0.70, 0.52, 0.32), rng)
    walls = [
        _leaf("wall", [Box((W, t, H), T=pose((0, -D / 2, H / 2)))], Material(card, noise=0.06)),
        _leaf("wall", [Box((W, t, H), T=pose((0, D / 2, H / 2)))], Material(_shade(card, 0.93), noise=0.06)),
        _leaf("wall", [Box((t, D, H), T=pose((-W / 2, 0, H / 2)))], Material(_shade(card, 0.86), noise=0.06)),
        _leaf("wall", [Box((t, D, H), T=pose((W / 2, 0, H / 2)))], Material(_shade(card, 0.9), noise=0.06)),
    ]
    flaps = [_leaf("flap", [Box((W / 2 - 0.002 * s, D, t), T=pose((sign * W / 4, 0, H)))],
                   Material(_shade(card, 1.08 if sign > 0 else 1.0), noise=0.06)) for sign in (-1, 1)]
    tw = 0.05 * s
    tape = _leaf("tape", [Box((tw, D + 0.006 * s, 0.003 * s), T=pose((0, 0, H + 0.0035 * s))),
                          Box((tw, 0.003 * s, 0.05 * s), T=pose((0, -D / 2 - 0.003 * s, H - 0.025 * s))),
                          Box((tw, 0.003 * s, 0.05 * s), T=pose((0, D / 2 + 0.003 * s, H - 0.025 * s)))],
                 Material(_vary((0.85, 0.78, 0.60), rng)))
    label = _leaf("label", [Disc(0.045 * s, 0.028 * s, T=aim((W * 0.2, -D / 2 - 0.004 * s, H * 0.42), (0, -1, 0)))],
                  Material((0.96, 0.96, 0.94), "stripes", (0.2, 0.2, 0.2), freq=160 / s, axis=1))
    return Part("cardboard box", [Part("walls", walls), Part("lid", flaps + [tape]), label])


def plush_bear(rng: np.random.Generator, size: float = 1.0) -> Part:
    s = size
    fur = _pick(rng, [(0.55, 0.35, 0.20), (0.80, 0.65, 0.45), (0.35, 0.25, 0.20), (0.85, 0.85, 0.82)])
    furm = Material(fur, "noise", noise=0.12)
    light = Material(_vary(_shade(fur, 1.35), rng), "noise", noise=0.08)
    black = Material((0.06, 0.05, 0.05), noise=0.02)
    zb, zh = 0.09 * s, 0.215 * s
    body = _leaf("body", [Ellipsoid((0.065 * s, 0.058 * s, 0.08 * s), T=pose((0, 0, zb)))], furm)
    arms = [_leaf("arm", [Ellipsoid((0.022 * s, 0.022 * s, 0.05 * s), T=pose((0.01 * s, sign * 0.07 * s, 0.11 * s), roll=sign * 0.5))],
                  Material(_shade(fur, 0.9), "noise", noise=0.12)) for sign in (-1, 1)]
    legs = [_leaf("leg", [Ellipsoid((0.05 * s, 0.026 * s, 0.026 * s), T=pose((0.05 * s, sign * 0.035 * s, 0.026 * s)))],
                  Material(_shade(fur, 0.85), "noise", noise=0.12)) for sign in (-1, 1)]
    face = _leaf("face", [Ellipsoid((0.058 * s, 0.06 * s, 0.055 * s), T=pose((0, 0, zh)))], furm)
    ears = [_leaf("ear", [Ellipsoid((0.012 * s, 0.022 * s, 0.022 * s), T=pose((-0.005 * s, sign * 0.042 * s, zh + 0.045 * s), roll=sign * 0.6))],
                  Material(_shade(fur, 0.7), "noise", noise=0.1)) for sign in (-1, 1)]
    eyes = [_leaf("eye", [Ellipsoid((0.008 * s, 0.008 * s, 0.008 * s), T=pose((0.05 * s, sign * 0.022 * s, zh + 0.014 * s)))], black)
            for sign in (-1, 1)]
    muzzle = _leaf("muzzle", [Ellipsoid((0.022 * s, 0.03 * s, 0.022 * s), T=pose((0.048 * s, 0, zh - 0.015 * s)))], light)
    nose = _leaf("nose", [Ellipsoid((0.009 * s, 0.013 * s, 0.008 * s), T=pose((0.069 * s, 0, zh - 0.006 * s)))], black)
    mouth = _leaf("mouth", [Torus(0.009 * s, 0.0022 * s, (math.pi * 1.15, math.pi * 1.85),
                                  T=pose((0.07 * s, 0, zh - 0.02 * s), yaw=math.pi / 2) @ pose(roll=math.pi / 2 - 0.5))],
                  Material((0.35, 0.08, 0.08)))
    head = Part("head", [face, *ears, *eyes, Part("snout", [muzzle, nose, mouth])])
    return Part("plush bear", [head, body, *arms, *legs])


def table(rng: np.random.Generator, size: float = 1.0, top_size: tuple[float, float] = (1.1, 0.75),
          height: float = 0.75) -> Part:
    s = size
    W, D, H = top_size[0] * s, top_size[1] * s, height * s
    th = 0.04 * s
    wood = _vary(WOOD, rng)
    top = _leaf("top", [Box((W, D, th), skip=("-z",), T=pose((0, 0, H - th / 2)))],
                Material(wood, "stripes", _shade(wood, 0.85), freq=18 / s, axis=1))
    leg_rgb = _shade(wood, 0.7)
    legs = [_leaf("leg", [Box((0.05 * s, 0.05 * s, H - th), skip=("-z", "+z"), T=pose((sx * (W / 2 - 0.06 * s), sy * (D / 2 - 0.06 * s), (H - th) / 2)))],
                  Material(_vary(leg_rgb, rng, 0.03))) for sx in (-1, 1) for sy in (-1, 1)]
    return Part("table", [top, *legs])


def chair(rng: np.random.Generator, size: float = 1.0) -> Part:
    s = size
    W, H = 0.45 * s, 0.45 * s
    rgb = _pick(rng, [WOOD, (0.30, 0.30, 0.32), (0.55, 0.15, 0.12), (0.20, 0.35, 0.30)])
    seat = _leaf("seat", [Box((W, W, 0.04 * s), T=pose((0, 0, H)))], Material(_shade(rgb, 1.15), "noise", noise=0.08))
    back = _leaf("backrest", [Box((0.03 * s, W, 0.45 * s), T=pose((-W / 2 + 0.015 * s, 0, H + 0.25 * s)))],
                 Material(rgb, "stripes", _shade(rgb, 0.8), freq=20 / s, axis=2))
    legs = [_leaf("leg", [Box((0.035 * s, 0.035 * s, H - 0.02 * s), skip=("-z",), T=pose((sx * (W / 2 - 0.03 * s), sy * (W / 2 - 0.03 * s), (H - 0.02 * s) / 2)))],
                  Material(_shade(rgb, 0.65))) for sx in (-1, 1) for sy in (-1, 1)]
    return Part("chair", [seat, back, *legs])


def lamp(rng: np.random.Generator, size: float = 1.0) -> Part:
    s = size
    metal = _pick(rng, [(0.15, 0.15, 0.17), (0.75, 0.75, 0.78), (0.70, 0.55, 0.20)])
    base = _leaf("base", [Cylinder(0.07 * s, 0.02 * s, bottom=False, top=True)], Material(metal, noise=0.02))
    pole = _leaf("pole", [segment((0, 0, 0.02 * s), (0, 0, 0.34 * s), 0.007 * s)], Material(_shade(metal, 1.2), noise=0.02))
    shade_rgb = _pick(rng, [(0.95, 0.90, 0.75), (0.20, 0.45, 0.35), (0.80, 0.25, 0.20), (0.95, 0.95, 0.95)])
    shade_part = _leaf("shade", [Frustum(0.09 * s, 0.045 * s, 0.11 * s, bottom=False, T=pose((0, 0, 0.27 * s)))],
                       Material(shade_rgb, "stripes", _shade(shade_rgb, 0.85), freq=60 / s, axis=2))
    bulb = _leaf("bulb", [Ellipsoid((0.025 * s, 0.025 * s, 0.03 * s), T=pose((0, 0, 0.3 * s)))],
                 Material((1.0, 0.97, 0.75), noise=0.01))
    return Part("lamp", [base, pole, Part("head", [shade_part, bulb])])


def bicycle(rng: np.random.Generator, size: float = 1.0) -> Part:
    s = size
    Rw, base = 0.33 * s, 0.52 * s
    paint = _pick(rng, BRIGHT)
    wheels = []
    for x in (-base, base):
        c = np.array([x, 0.0, Rw])
        T = pose(c, roll=math.pi / 2)  # wheel plane = xz
        tyre = _leaf("tyre", [Torus(Rw - 0.02 * s, 0.02 * s, T=T)], Material((0.08, 0.08, 0.08), noise=0.05))
        rim = _leaf("rim", [Torus(Rw - 0.05 * s, 0.01 * s, T=T)], Material((0.72, 0.72, 0.75), noise=0.02))
        hub = _leaf("hub", [segment(c - [0, 0.045 * s, 0], c + [0, 0.045 * s, 0], 0.022 * s)], Material((0.55, 0.55, 0.6)))
        spokes = []
        for k in range(8):
            a = 2 * math.pi * k / 8 + 0.2
            d = np.array([math.cos(a), 0.0, math.sin(a)])
            spokes.append(segment(c + d * 0.02 * s, c + d * (Rw - 0.055 * s), 0.003 * s, caps=False))
        wheels.append(Part("wheel", [tyre, rim, hub, _leaf("spokes", spokes, Material((0.85, 0.85, 0.88), noise=0.02))]))
    rear, front = np.array([-base, 0, Rw]), np.array([base, 0, Rw])
    crank = np.array([-0.05 * s, 0, Rw])
    seat_top = np.array([-0.2 * s, 0, 0.82 * s])
    head_top, head_low = np.array([0.38 * s, 0, 0.85 * s]), np.array([0.42 * s, 0, 0.68 * s])
    tubes = [(crank, seat_top), (crank, head_low), (seat_top - [0.01 * s, 0, 0.05 * s], head_top), (head_low, head_top),
             (crank, rear), (seat_top - [0.01 * s, 0, 0.05 * s], rear), (head_low, front), (head_top, head_top + [-0.03 * s, 0, 0.12 * s])]
    frame_part = _leaf("frame", [segment(a, b, 0.018 * s) for a, b in tubes], Material(paint, noise=0.02))
    seat = _leaf("seat", [Ellipsoid((0.11 * s, 0.06 * s, 0.025 * s), T=pose(seat_top + [0, 0, 0.04 * s]))],
                 Material((0.12, 0.10, 0.10), noise=0.05))
    bar_c = head_top + np.array([-0.03 * s, 0, 0.13 * s])
    bar = _leaf("bar", [segment(bar_c - [0, 0.2 * s, 0], bar_c + [0, 0.2 * s, 0], 0.012 * s)], Material((0.7, 0.7, 0.72), noise=0.02))
    grips = [_leaf("grip", [segment(bar_c + [0, sign * 0.2 * s, 0], bar_c + [0, sign * 0.3 * s, 0], 0.017 * s)],
                   Material((0.15, 0.12, 0.10), noise=0.05)) for sign in (-1, 1)]
    return Part("bicycle", [*wheels, frame_part, seat, Part("handlebar", [bar, *grips])])


@dataclass(frozen=True)
class Template:
    """One entry of the object library."""

    name: str  # registry key, also the object's label
    build: Callable[..., Part]  # (rng, size=1.0) -> Part tree in the object frame
    levels: int  # depth of the deepest leaf (object = 1)
    budget: int  # Gaussians the object gets at the reference density (presets scale it)


TEMPLATES: dict[str, Template] = {
    t.name: t
    for t in (
        Template("flowerpot", flowerpot, 5, 4500),
        Template("plush bear", plush_bear, 4, 3000),
        Template("cardboard box", cardboard_box, 3, 2200),
        Template("bicycle", bicycle, 3, 6000),
        Template("lamp", lamp, 3, 1800),
        Template("pitcher", pitcher, 2, 2000),
        Template("mug", mug, 2, 1200),
        Template("teapot", teapot, 2, 2000),
        Template("rolling pin", rolling_pin, 2, 1200),
        Template("table", table, 2, 4000),
        Template("chair", chair, 2, 2500),
    )
}


def build_object(name: str, rng: np.random.Generator, size: float = 1.0, **kwargs) -> Part:
    """Build template `name` at scale `size` and validate its tree."""
    if name not in TEMPLATES:
        raise ConfigError(f"unknown object template {name!r}; known: {', '.join(sorted(TEMPLATES))}")
    if not size > 0:
        raise ConfigError(f"object size factor must be > 0, got {size}")
    part = TEMPLATES[name].build(rng, size, **kwargs)
    validate_part_tree(part)
    return part


def sample_part(part: Part, spacing: float, rng: np.random.Generator, min_samples: int = 24) -> list[tuple[Part, Surfels]]:
    """Sample every leaf of `part` at `spacing`, refining a leaf's spacing until it gets at least
    `min_samples` surfels (small parts such as eyes and petals stay visible and segmentable)."""
    out = []
    for node, _ in part.walk():
        if not node.is_leaf:
            continue
        area = sum(p.area() for p in node.prims)
        h = min(spacing, math.sqrt(area / min_samples))
        out.append((node, Surfels.concat([p.sample(h, rng) for p in node.prims])))
    return out
