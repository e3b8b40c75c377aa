"""The object library and the surface primitives: valid trees, deterministic builds, honest sampling."""

from __future__ import annotations

import math

import numpy as np
import pytest

from lego.errors import ConfigError
from lego.synthetic.primitives import Box, Cylinder, Disc, Ellipsoid, Torus, segment
from lego.synthetic.templates import TEMPLATES, Material, Part, build_object, sample_part, validate_part_tree


@pytest.mark.parametrize("name", sorted(TEMPLATES))
def test_every_template_builds_a_valid_tree(name):
    part = build_object(name, np.random.default_rng(3))
    validate_part_tree(part)  # labels everywhere, geometry only on leaves, 2..5 levels
    assert part.label == name
    assert part.levels() == TEMPLATES[name].levels
    for node, depth in part.walk():
        assert node.label.strip()
        if node.is_leaf:
            surf = sample_part(node, 0.01, np.random.default_rng(0))[0][1]
            assert len(surf) >= 24 and np.isfinite(surf.points).all()


def test_library_covers_the_issue():
    assert len(TEMPLATES) >= 8
    levels = {t.levels for t in TEMPLATES.values()}
    assert min(levels) == 2 and max(levels) == 5
    labels: dict[str, set[str]] = {}
    for name in TEMPLATES:
        for node, depth in build_object(name, np.random.default_rng(0)).walk():
            if depth >= 2:
                labels.setdefault(node.label, set()).add(name)
    # part classes recur across objects, so flat retrieval of "handle" is ambiguous
    assert {"pitcher", "mug", "teapot"} <= labels["handle"]
    assert {"rolling pin", "bicycle"} <= labels["grip"]
    assert {"table", "chair", "plush bear"} <= labels["leg"]


def test_builds_are_deterministic_and_seed_dependent():
    def sig(seed):
        part = build_object("flowerpot", np.random.default_rng(seed))
        return np.concatenate([s.points for _, s in sample_part(part, 0.01, np.random.default_rng(seed))])

    assert np.array_equal(sig(5), sig(5))
    assert sig(5).shape != sig(6).shape or not np.allclose(sig(5), sig(6))


def test_flowers_of_one_bouquet_differ_in_size():
    pot = build_object("flowerpot", np.random.default_rng(0))
    bouquet = next(c for c in pot.children if c.label == "bouquet")
    sizes = []
    for flower in bouquet.children:
        blossom = next(c for c in flower.children if c.label == "blossom")
        petal = next(c for c in blossom.children if c.label == "petal")
        sizes.append(petal.prims[0].rx)
    assert len(sizes) >= 3 and max(sizes) / min(sizes) > 1.3  # intra-class scale variance (Fig. 2b)


@pytest.mark.parametrize("prim, area", [
    (Box((0.2, 0.1, 0.05)), 2 * (0.02 + 0.01 + 0.005)),
    (Cylinder(0.05, 0.2), 2 * math.pi * 0.05 * 0.2 + 2 * math.pi * 0.05**2),
    (Disc(0.04, 0.02), math.pi * 0.04 * 0.02),
    (Torus(0.1, 0.02), 4 * math.pi**2 * 0.1 * 0.02),
])
def test_sampling_density_matches_area(prim, area):
    assert prim.area() == pytest.approx(area, rel=1e-6)
    s = prim.sample(0.005, np.random.default_rng(0))
    assert len(s) == pytest.approx(area / 0.005**2, rel=0.35)
    assert np.allclose(np.linalg.norm(s.normals, axis=1), 1) and np.allclose(np.linalg.norm(s.tangents, axis=1), 1)
    assert np.abs((s.normals * s.tangents).sum(1)).max() < 1e-6
    assert (s.cells > 0).all() and (s.cells < 0.02).all()


def test_samples_lie_on_the_surface():
    e = Ellipsoid((0.1, 0.05, 0.02)).sample(0.004, np.random.default_rng(0))
    assert np.allclose(((e.points / [0.1, 0.05, 0.02]) ** 2).sum(1), 1.0)
    grad = e.points / np.array([0.1, 0.05, 0.02]) ** 2  # the outward normal direction
    assert np.allclose(e.normals, grad / np.linalg.norm(grad, axis=1, keepdims=True))
    tube = segment((0, 0, 0), (0, 0.3, 0), 0.01, caps=False).sample(0.005, np.random.default_rng(0))
    assert np.allclose(np.hypot(tube.points[:, 0], tube.points[:, 2]), 0.01)
    assert tube.points[:, 1].min() >= 0 and tube.points[:, 1].max() <= 0.3


def test_bad_templates_and_sizes_are_rejected():
    with pytest.raises(ConfigError, match="unknown object template"):
        build_object("spaceship", np.random.default_rng(0))
    with pytest.raises(ConfigError, match="size factor"):
        build_object("mug", np.random.default_rng(0), size=0)
    with pytest.raises(ConfigError, match="must be > 0"):
        Box((0.1, 0.0, 0.1))
    leafless = Part("thing", [Part("part")])
    with pytest.raises(ConfigError, match="needs primitives"):
        validate_part_tree(leafless)
    flat = Part("thing", prims=[Disc(0.1, 0.1)], material=Material((1, 0, 0)))
    with pytest.raises(ConfigError, match="levels"):
        validate_part_tree(flat)
    with pytest.raises(ConfigError, match="pattern"):
        Material((1, 0, 0), "stripes")
