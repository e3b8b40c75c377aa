"""The scene generator, the camera rigs and the GT maps from contributions."""

from __future__ import annotations

import collections

import numpy as np
import pytest
import torch

from lego.errors import ConfigError
from lego.synthetic.render import gt_maps_from_contributions
from lego.synthetic.world import PRESETS, generate


@pytest.fixture(scope="module")
def tiny():
    return generate("tiny", 0)


def test_generation_is_deterministic_from_the_seed(tiny):
    again = generate("tiny", 0)
    for name in ("means", "quats", "scales", "opacities", "sh"):
        assert torch.equal(getattr(tiny.gaussians, name), getattr(again.gaussians, name))
    assert tiny.truth.nodes == again.truth.nodes and tiny.truth.relations == again.truth.relations
    assert np.array_equal(tiny.truth.gaussian_ids, again.truth.gaussian_ids)
    assert torch.equal(tiny.cameras.viewmats, again.cameras.viewmats)
    other = generate("tiny", 1)
    assert other.gaussians.means.shape != tiny.gaussians.means.shape or not torch.equal(other.gaussians.means, tiny.gaussians.means)


def test_ground_truth_tree_and_relations_are_consistent(tiny):
    t = tiny.truth
    assert t.nodes[0].depth == 0 and t.nodes[0].parent is None
    for n in t.nodes[1:]:
        assert n.depth == t.nodes[n.parent].depth + 1 and n.label.strip()
        assert t.nodes[n.object].depth == 1 and t.path[n.id, 1] == n.object
    # every Gaussian's node at depth d is an ancestor (or itself) of its node at depth d + 1
    ids = t.gaussian_ids
    for d in range(1, t.max_depth):
        assert np.array_equal(t.path[ids[:, d + 1], d], ids[:, d])
    # leaves are the finest parts: every Gaussian's deepest node is a leaf
    leaves = {n.id for n in t.nodes if not t.children(n.id)}
    assert set(np.unique(ids[:, -1]).tolist()) == leaves
    kinds = collections.Counter(r for _, r, _ in t.relations)
    assert kinds["part_of"] == sum(1 for n in t.nodes if n.depth >= 2) and kinds["on"] >= 3
    for a, r, b in t.relations:
        if r == "part_of":
            assert t.nodes[a].parent == b
        else:
            assert t.nodes[a].depth == t.nodes[b].depth == 1 and a != b
        if r == "next_to":
            assert a < b
    table = next(o for o in t.objects if o["template"] == "table")
    assert all(o["support"] == table["id"] for o in t.objects if o is not table)


def test_tabletop_preset_has_the_issue_s_ingredients():
    w = generate("tabletop", 0)
    t = w.truth
    templates = collections.Counter(o["template"] for o in t.objects)
    assert templates["flowerpot"] >= 2 and templates["mug"] >= 2 and templates["pitcher"] >= 1
    handles = [n for n in t.nodes if n.label == "handle"]
    assert len({n.object for n in handles}) >= 3  # "handle" is ambiguous, "handle of the pitcher" is not
    labels = {n.id: n.label for n in t.nodes}
    on = {(labels[a], labels[b]) for a, r, b in t.relations if r == "on"}
    assert ("mug", "cardboard box") in on and ("pitcher", "table") in on
    assert any(r == "next_to" for _, r, _ in t.relations)
    assert 20_000 <= len(w.gaussians) <= 40_000 and 24 <= len(w.cameras) <= 40
    assert t.max_depth == 5 and w.preset.resolution == 128


def test_cameras_cover_near_and_far(tiny):
    cams, kinds = tiny.cameras, tiny.camera_kinds
    assert {"far", "mid", "near", "close-up", "detail"} <= set(kinds)
    target = tiny.gaussians.means.median(0).values
    dist = (cams.centers - target).norm(dim=1)
    by_kind = {k: dist[[i for i, x in enumerate(kinds) if x == k]].mean() for k in set(kinds)}
    assert by_kind["far"] > by_kind["mid"] > by_kind["near"] > by_kind["close-up"]
    R = cams.viewmats[:, :3, :3]
    assert torch.allclose(R @ R.transpose(1, 2), torch.eye(3).expand_as(R), atol=1e-5)
    # every camera looks at something: the scene centre is in front of it
    z = (cams.viewmats[:, :3, :3] @ target + cams.viewmats[:, :3, 3])[:, 2]
    assert (z > 0).all()


def test_gt_maps_nested_vote_is_a_refinement():
    # one pixel, three contributors; Gaussian 0, 1 belong to part A1 / A2 of object A (node 1: A, 2: A1,
    # 3: A2), Gaussian 2 to part B1 (node 5) of object B (node 4). An argmax per depth would give object
    # A (0.3 + 0.3) at depth 1 but part B1 (0.4) at depth 2; the nested vote stays inside A.
    path = np.array([[0, 1, 2], [0, 1, 3], [0, 4, 5]])
    ids = np.array([[[2, 0, 1]]])
    weights = np.array([[[0.4, 0.3, 0.29]]])
    maps = gt_maps_from_contributions(ids, weights, np.array([[0.99]]), path)
    assert maps[:, 0, 0].tolist() == [0, 1, 2]
    background = gt_maps_from_contributions(ids, weights, np.array([[0.3]]), path)
    assert background[:, 0, 0].tolist() == [-1, -1, -1]
    empty = gt_maps_from_contributions(np.full((1, 1, 3), -1), np.zeros((1, 1, 3)), np.array([[0.9]]), path)
    assert empty[:, 0, 0].tolist() == [-1, -1, -1]


def test_bad_generate_arguments_are_rejected():
    with pytest.raises(ConfigError, match="unknown synthetic preset"):
        generate("castle")
    with pytest.raises(ConfigError, match="seed"):
        generate("tiny", -1)
    with pytest.raises(ConfigError, match="resolution"):
        generate("tiny", 0, resolution=3)
    assert set(PRESETS) >= {"tabletop", "room"}
