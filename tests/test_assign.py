"""Every Gaussian gets a segment: `lego.segment.assign_rest` through `build_tree` (real hdbscan), on a
world of three objects with parts, each part a blob in space, and Gaussians left out of clustering."""

from __future__ import annotations

import json

import numpy as np

from lego.segment import TREE_FILE, SegmentTree, TreeConfig, build_tree
from test_segment import _same_partition, hierarchical_features


def _world(seed: int = 0):
    """(features [N, 3, d], object [N], part [N], means [N, 3], include [N]): each part a blob of
    radius 0.3 around its own centre (objects 4 apart, parts 1 apart); every 5th Gaussian is left out
    of clustering with random (untrained) features."""
    rng = np.random.default_rng(seed)
    f, obj, part = hierarchical_features(rng)
    first_part = np.array([0, 2, 5])
    centre = np.stack([4.0 * obj + (part - first_part[obj]), np.zeros_like(obj), np.zeros_like(obj)], 1)
    means = centre + 0.3 * rng.uniform(-1, 1, size=(len(obj), 3))
    include = np.ones(len(obj), bool)
    include[::5] = False
    f[~include] = rng.normal(size=f[~include].shape)
    return f, obj, part, means, include


def test_every_gaussian_descends_the_tree_to_its_part():
    f, obj, part, means, include = _world()
    tree = build_tree(f, include=include, means=means, quiet=True)
    assert np.array_equal(tree.clustered, include)
    assert tree.coverage() == {"gaussians": 1.0}
    assert _same_partition(tree.labels(1), obj) and _same_partition(tree.labels(2), part)
    for node in tree.nodes[1:]:  # nested, and the children of a node partition all of it
        parent = tree.nodes[node.parent]
        assert np.isin(node.gaussians, parent.gaussians).all() and (np.diff(node.gaussians) > 0).all()
    for node in tree.nodes:
        kids = [tree.nodes[c].gaussians for c in tree.children(node.id)]
        if kids:
            assert np.array_equal(np.sort(np.concatenate(kids)), node.gaussians)
    conf = tree.confidences(2)
    assert (conf[include] == 1).all()
    assert ((conf >= 0) & (conf <= 1)).all() and conf[~include].mean() > 0.5  # inside their blob: sure
    # the paper's tree leaves them in the root
    paper = build_tree(f, include=include, means=means, config=TreeConfig(assign_rest=False), quiet=True)
    assert (paper.labels(2)[~include] == 0).all() and paper.coverage()["gaussians"] == include.mean()
    opacity = np.where(include, 1.0, 0.25)
    assert paper.coverage(opacity)["opacity"] == opacity[include].sum() / opacity.sum()


def test_features_break_a_spatial_tie_and_distance_lowers_the_confidence():
    f, obj, part, means, include = _world(1)
    tie, far = np.flatnonzero(~include)[:2]
    a, b = np.flatnonzero(include & (part == 1)), np.flatnonzero(include & (part == 2))  # object 0's right part, object 1's left
    means[tie] = 0.5 * (means[a].mean(0) + means[b].mean(0))  # halfway between two objects ...
    f[tie] = f[b[0]]  # ... with object 1's features
    means[far] = (0.0, 50.0, 0.0)  # far from everything
    tree = build_tree(f, include=include, means=means, quiet=True)
    level1 = tree.labels(1)
    assert level1[tie] == level1[b[0]]
    conf = tree.confidences(1)
    assert conf[far] < 0.05 and level1[far] != 0  # placed, but with a confidence that says how little is known
    assert conf[tie] < 1


def test_confidences_and_the_clustered_mask_round_trip(tmp_path):
    f, obj, part, means, include = _world(2)
    tree = build_tree(f, include=include, means=means, quiet=True)
    tree.save(tmp_path / TREE_FILE)
    back = SegmentTree.load(tmp_path / TREE_FILE)
    assert np.array_equal(back.clustered, tree.clustered)
    for a, b in zip(tree.nodes, back.nodes):
        assert np.array_equal(a.gaussians, b.gaussians) and np.array_equal(a.confidence, b.confidence)
    # a tree written before confidences existed (format /1) reads with every member at 1 and its
    # level-1 members as the clustered ones
    paper = build_tree(f, include=include, means=means, config=TreeConfig(assign_rest=False), quiet=True)
    paper.save(tmp_path / TREE_FILE)
    with np.load(tmp_path / TREE_FILE) as z:
        np.savez_compressed(tmp_path / TREE_FILE, ids=z["ids"], offsets=z["offsets"])
    meta = json.loads((tmp_path / "segment_tree.json").read_text())
    (tmp_path / "segment_tree.json").write_text(json.dumps({**meta, "format": "lego-segment-tree/1"}))
    old = SegmentTree.load(tmp_path / TREE_FILE)
    assert (old.confidences(2) == 1).all() and np.array_equal(old.clustered, include)
