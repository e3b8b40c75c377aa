"""The top-down recursive HDBSCAN tree (lego.segment.build_tree, real hdbscan) and the Gaussians that
enter it (segmentable_gaussians), on features with known clusters."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from lego.errors import ConfigError
from lego.render.contributions import Contributions
from lego.config import TreeConfig
from lego.segment import TREE_FILE, SegmentTree, build_tree, segmentable_gaussians


def _directions(n: int, d: int, rng) -> np.ndarray:
    """n orthonormal-ish directions in d dims (a random rotation of the first n axes)."""
    q, _ = np.linalg.qr(rng.normal(size=(d, d)))
    return q[:n]


def hierarchical_features(rng, per_leaf: int = 60, noise: float = 0.05, d: int = 8):
    """Features [N, 3, d] of 3 objects with 2, 3 and 2 parts; level 3 repeats level 2 (no split).

    Returns (features, object [N], part [N]).
    """
    parts_per_object = [2, 3, 2]
    obj = np.concatenate([np.full(p * per_leaf, o) for o, p in enumerate(parts_per_object)])
    part = np.concatenate([np.repeat(np.arange(p), per_leaf) + sum(parts_per_object[:o])
                           for o, p in enumerate(parts_per_object)])
    level1 = _directions(3, d, rng)[obj]
    level2 = _directions(7, d, rng)[part]
    f = np.stack([level1, level2, level2], axis=1) + noise * rng.normal(size=(obj.size, 3, d))
    return f.astype(np.float32), obj, part


def _check_nested(tree: SegmentTree, include: np.ndarray) -> None:
    for node in tree.nodes[1:]:
        parent = tree.nodes[node.parent]
        assert np.isin(node.gaussians, parent.gaussians).all(), f"node {node.id} is not inside its parent"
        assert np.all(np.diff(node.gaussians) > 0)
    for node in tree.nodes:
        kids = [tree.nodes[c].gaussians for c in tree.children(node.id)]
        if kids:
            joined = np.concatenate(kids)
            assert np.unique(joined).size == joined.size, f"children of {node.id} overlap"
            expected = node.gaussians[include[node.gaussians]] if node.id == 0 else node.gaussians
            assert np.array_equal(np.sort(joined), expected), f"children of {node.id} do not partition it"


def _same_partition(labels: np.ndarray, truth: np.ndarray) -> bool:
    pairs = set(zip(labels.tolist(), truth.tolist()))
    return len(pairs) == len(set(labels.tolist())) == len(set(truth.tolist()))


def test_known_clusters_are_recovered_level_by_level():
    rng = np.random.default_rng(0)
    f, obj, part = hierarchical_features(rng)
    tree = build_tree(f, quiet=True)
    _check_nested(tree, np.ones(len(obj), bool))
    assert len(tree.at_level(1)) == 3 and len(tree.at_level(2)) == 7
    assert _same_partition(tree.labels(1), obj) and _same_partition(tree.labels(2), part)
    # level 3 repeats level 2: a part does not split, it stays a leaf
    assert tree.at_level(3) == [] and tree.depth == 2
    assert np.array_equal(tree.labels(3), tree.labels(2))
    # children are numbered breadth first and largest first
    sizes = [len(tree.nodes[c].gaussians) for c in tree.children(0)]
    assert sizes == sorted(sizes, reverse=True)
    assert all(tree.nodes[i].level <= tree.nodes[i + 1].level for i in range(len(tree) - 1))


def test_torch_input_and_max_level():
    f, obj, _ = hierarchical_features(np.random.default_rng(1))
    tree = build_tree(torch.from_numpy(f), max_level=1, quiet=True)
    assert tree.depth == 1 and _same_partition(tree.labels(1), obj)


def test_noise_joins_its_nearest_cluster():
    rng = np.random.default_rng(2)
    f, obj, _ = hierarchical_features(rng)
    # a few scattered points between the clusters: HDBSCAN calls them noise, they must still be placed
    stray = rng.normal(size=(6, 3, 8)).astype(np.float32)
    tree = build_tree(np.concatenate([f, stray]), max_level=1, quiet=True)
    _check_nested(tree, np.ones(len(f) + 6, bool))
    labels = tree.labels(1)
    assert (labels[len(f):] > 0).all()  # every stray point is in some level-1 node
    assert _same_partition(labels[: len(f)], obj)


def _stray_world(seed: int):
    """Features and means of the 3 objects of `hierarchical_features`, with 5 points (4 %) of object
    0 lying inside object 1 in space; object 0's members of lowest index."""
    rng = np.random.default_rng(seed)
    f, obj, _ = hierarchical_features(rng)
    means = np.array([[0.0, 0, 0], [5, 0, 0], [10, 0, 0]])[obj] + rng.uniform(-1, 1, size=(len(obj), 3))
    stray = np.flatnonzero(obj == 0)[:5]
    means[stray] = [5.0, 0, 0] + rng.uniform(-0.5, 0.5, size=(5, 3))
    return f, obj, means, stray


def test_spatial_strays_rejoin_the_sibling_they_lie_in():
    f, obj, means, stray = _stray_world(10)
    # the strays' level-1 features blend object 0 with object 1 (a silhouette), nearer object 0
    f[stray, 0] = 0.65 * f[np.flatnonzero(obj == 0)[5:10], 0] + 0.35 * f[np.flatnonzero(obj == 1)[:5], 0]
    by_features = build_tree(f, max_level=1, quiet=True).labels(1)
    assert _same_partition(by_features, obj)  # features alone keep them with object 0
    tree = build_tree(f, max_level=1, means=means, quiet=True)
    _check_nested(tree, np.ones(len(obj), bool))
    labels = tree.labels(1)
    moved = obj.copy()
    moved[stray] = 1
    assert _same_partition(labels, moved)
    off = build_tree(f, max_level=1, means=means, config=TreeConfig(stray_fragment=0.0), quiet=True)
    assert np.array_equal(off.labels(1), by_features)
    with pytest.raises(ConfigError, match="means must be"):
        build_tree(f, means=means[:10], quiet=True)
    with pytest.raises(ConfigError, match="stray_fragment"):
        build_tree(f, means=means, config=TreeConfig(stray_fragment=1.0), quiet=True)


def test_strays_with_typical_features_stay():
    """A fragment whose features are as typical of its cluster as its body's (a sparsely sampled strip
    of the object's own surface) stays; with ``stray_typical=0`` every fragment moves."""
    f, obj, means, stray = _stray_world(10)
    f[stray, 0] = f[obj == 0, 0].mean(0)  # the most typical feature of object 0
    assert _same_partition(build_tree(f, max_level=1, means=means, quiet=True).labels(1), obj)
    every = build_tree(f, max_level=1, means=means, config=TreeConfig(stray_typical=0.0), quiet=True).labels(1)
    moved = obj.copy()
    moved[stray] = 1
    assert _same_partition(every, moved)
    with pytest.raises(ConfigError, match="stray_typical"):
        TreeConfig(stray_typical=1.5).validate()


def _small_part_world(seed: int, distinct: float = 1.0, spread: float = 0.05):
    """Features [N, 2, 8] and means of two objects of 2 parts (150 points each, in unit boxes) whose
    object 0 has a 6-point part: under the 10 of HDBSCAN's minimum cluster size, at the corner of part
    0, and `distinct` of the way from part 0's level-2 feature to a direction of its own. `spread`
    is the box the small part's points lie in (the parts' median spacing is about 0.2)."""
    rng = np.random.default_rng(seed)
    part = np.concatenate([np.repeat([0, 1, 2, 3], 150), np.full(6, 4)])
    obj = np.array([0, 0, 1, 1, 0])[part]
    level1 = _directions(2, 8, rng)[obj]
    d2 = _directions(6, 8, rng)
    level2 = d2[part]
    level2[part == 4] = (1 - distinct) * d2[0] + distinct * d2[5]
    f = np.stack([level1, level2], axis=1) + 0.05 * rng.normal(size=(part.size, 2, 8))
    means = np.array([[0.0, 0, 0], [2, 0, 0], [10, 0, 0], [12, 0, 0], [0, 0, 0]])[part] + rng.uniform(0, 1, (part.size, 3))
    means[part == 4] = rng.uniform(0, spread, (6, 3))
    return f.astype(np.float32), part, means


def test_a_small_distinct_part_gets_a_node_of_its_own():
    f, part, means = _small_part_world(12)
    small = np.flatnonzero(part == 4)
    tree = build_tree(f, means=means, quiet=True)
    _check_nested(tree, np.ones(len(part), bool))
    assert _same_partition(tree.labels(2), part)  # the 6 points are a level-2 node, a sibling of parts 0 and 1
    assert tree.nodes[tree.labels(2)[small[0]]].parent == tree.nodes[tree.labels(2)[0]].parent
    # the paper's rule (and a tree without means): HDBSCAN cannot make a cluster of 6, the siblings take them
    for off in (build_tree(f, means=means, config=TreeConfig(small_part_min=0), quiet=True), build_tree(f, quiet=True)):
        assert len(off.at_level(2)) == 4 and all(len(off.nodes[n].gaussians) > 150 for n in off.labels(2)[small])
    # fewer members than small_part_min: no node
    assert len(build_tree(f, means=means, config=TreeConfig(small_part_min=7), quiet=True).at_level(2)) == 4
    with pytest.raises(ConfigError, match="small_part_min"):
        TreeConfig(small_part_min=-1).validate()
    with pytest.raises(ConfigError, match="small_part_cosine"):
        TreeConfig(small_part_cosine=2.0).validate()


def test_a_small_group_near_its_cluster_or_scattered_gets_no_node():
    near, part, means = _small_part_world(12, distinct=0.3)  # its features lean to part 0's: a blend
    assert len(build_tree(near, means=means, quiet=True).at_level(2)) == 4
    far, part, means = _small_part_world(12, spread=10.0)  # distinct, but not one place: no part
    assert len(build_tree(far, means=means, quiet=True).at_level(2)) == 4


def _cut_leaf_world(seed: int):
    """Features [N, 3, 8] and means of two objects; object 0 has parts A and B (150 points each,
    interleaved in one unit box) and a leaf L of 20 points (in a small box at its corner) whose f_2
    follows A on 16 of its points and B on 4, while its f_3 is one: f_2 cuts the leaf, f_3 holds it
    together."""
    rng = np.random.default_rng(seed)
    part = np.concatenate([np.repeat([0, 1, 3], 150), np.full(20, 2)])  # 0 = A, 1 = B, 2 = L, 3 = object 1
    obj = (part == 3).astype(int)
    level1 = _directions(2, 8, rng)[obj]
    d = _directions(5, 8, rng)
    level2 = d[np.where(part == 2, 0, part)]
    leaf = np.flatnonzero(part == 2)
    level2[leaf[16:]] = d[1]  # 4 of the leaf's points look like B at level 2
    level3 = d[part]  # the leaf has a level-3 feature of its own
    f = np.stack([level1, level2, level3], axis=1) + 0.05 * rng.normal(size=(part.size, 3, 8))
    means = np.array([[0.0, 0, 0], [0, 0, 0], [0, 0, 0], [10, 0, 0]])[part] + rng.uniform(0, 1, (part.size, 3))
    means[leaf] = rng.uniform(0, 0.2, (20, 3))
    return f.astype(np.float32), part, means


def test_a_piece_of_the_next_level_cut_by_a_split_is_made_whole():
    f, part, means = _cut_leaf_world(13)
    leaf = np.flatnonzero(part == 2)
    plain = TreeConfig(stray_fragment=0.0, small_part_min=0)  # the other rules that move members, off
    tree = build_tree(f, means=means, config=plain, quiet=True)
    _check_nested(tree, np.ones(len(part), bool))
    whole = part.copy()
    whole[leaf] = 0
    assert _same_partition(tree.labels(2), whole)  # the 4 points (0.026 of B's 154) rejoin the leaf's majority, A
    assert _same_partition(tree.labels(3), part)  # so that level 3 finds the whole leaf
    # the paper's rule: the 4 points stay with B, and the leaf is cut at every level
    cut = build_tree(f, means=means, config=dataclasses.replace(plain, deeper_share=0.0), quiet=True)
    assert len(np.unique(cut.labels(3)[leaf])) == 2
    # a share too small for the 4 of B's 154: nothing moves (no cluster loses more than that share)
    small = build_tree(f, means=means, config=dataclasses.replace(plain, deeper_share=0.02), quiet=True)
    assert len(np.unique(small.labels(2)[leaf])) == 2
    # linking any two neighbours makes one piece of A, B and the leaf; B's members are all of their
    # cluster, so none moves: no cluster is dissolved
    loose = build_tree(f, means=means, config=dataclasses.replace(plain, deeper_cosine=-1.0), quiet=True)
    assert _same_partition(loose.labels(2), cut.labels(2))
    with pytest.raises(ConfigError, match="deeper_share"):
        TreeConfig(deeper_share=1.5).validate()
    with pytest.raises(ConfigError, match="deeper_cosine"):
        TreeConfig(deeper_cosine=2.0).validate()


def test_a_late_split_whose_clusters_interleave_in_space_is_no_split():
    rng = np.random.default_rng(14)
    xy = np.stack(np.meshgrid(np.arange(16), np.arange(16)), -1).reshape(-1, 2)  # a flat grid of 256
    means = np.concatenate([xy, np.zeros((len(xy), 1))], 1).astype(np.float64)
    d = 8
    a, b, one = _directions(3, d, rng)
    spread = rng.permutation(len(xy)) % 2  # two halves spread through one another
    apart = (xy[:, 0] >= 8).astype(int)  # left and right
    plain = TreeConfig(stray_fragment=0.0, small_part_min=0, deeper_share=0.0)  # the other spatial rules, off

    def features(level1, level2):
        f = np.stack([level1, level2, level2], axis=1)
        return (f + 0.03 * rng.normal(size=f.shape)).astype(np.float32)

    def split(labels):
        return np.where(labels[:, None] == 1, b, a)

    uniform = np.repeat(one[None], len(xy), 0)
    # f_1 holds the scene whole, f_2 and f_3 split it: a late split, found on f_2 below the root
    mixed = build_tree(features(uniform, split(spread)), means=means, config=plain, quiet=True)
    assert len(mixed) == 1  # spread through one another on f_2 and f_3: never split
    off = build_tree(features(uniform, split(spread)), means=means,
                     config=dataclasses.replace(plain, carried_mixing=0.0), quiet=True)
    assert _same_partition(off.labels(1), spread)  # the rule off: the two halves become children
    kept = build_tree(features(uniform, split(apart)), means=means, config=plain, quiet=True)
    assert _same_partition(kept.labels(1), apart)  # two parts that only touch along a border stay
    direct = build_tree(features(split(spread), split(spread)), means=means, config=plain, quiet=True)
    assert _same_partition(direct.labels(1), spread)  # a split on the node's next level is not checked
    with pytest.raises(ConfigError, match="carried_mixing"):
        TreeConfig(carried_mixing=-0.1).validate()


def test_excluded_gaussians_stay_in_the_root_only():
    f, obj, part = hierarchical_features(np.random.default_rng(3))
    include = np.ones(len(obj), bool)
    include[::7] = False
    f[~include] = np.random.default_rng(4).normal(size=f[~include].shape)  # untrained: random
    tree = build_tree(f, include=include, quiet=True)
    _check_nested(tree, include)
    assert np.array_equal(tree.nodes[0].gaussians, np.arange(len(obj)))
    assert (tree.labels(2)[~include] == 0).all()
    assert _same_partition(tree.labels(2)[include], part[include])


def test_large_parents_cluster_a_sample_and_assign_the_rest():
    f, obj, part = hierarchical_features(np.random.default_rng(5), per_leaf=150)
    tree = build_tree(f, config=TreeConfig(max_points=300), quiet=True)  # 1050 points, samples of 300
    _check_nested(tree, np.ones(len(obj), bool))
    assert _same_partition(tree.labels(1), obj) and _same_partition(tree.labels(2), part)


def test_a_single_blob_does_not_split():
    f = np.random.default_rng(6).normal(size=(1, 2, 8)) + 0.03 * np.random.default_rng(7).normal(size=(300, 2, 8))
    tree = build_tree(f, quiet=True)
    assert len(tree) == 1 and tree.depth == 0
    assert (tree.labels(1) == 0).all()


def test_minimum_cluster_size_is_relative_to_the_parent():
    rng = np.random.default_rng(8)
    f, obj, _ = hierarchical_features(rng, per_leaf=60)
    # object 2 (120 points of 420) is below a 30% minimum: it cannot be a cluster of its own
    tree = build_tree(f, max_level=1, config=TreeConfig(root_cluster_fraction=0.3), quiet=True)
    assert len(tree.at_level(1)) < 3


def test_the_root_has_its_own_minimum_cluster_size():
    rng = np.random.default_rng(11)
    centres = _directions(3, 8, rng)
    obj = np.repeat([0, 1, 2], [300, 300, 20])  # a small object: 3 % of the scene
    f = (centres[obj] + 0.05 * rng.normal(size=(obj.size, 8)))[:, None, :].astype(np.float32)
    strict = TreeConfig(min_cluster_fraction=0.05, root_cluster_fraction=0.05)
    assert len(build_tree(f, config=strict, quiet=True).at_level(1)) == 2  # 20 < 5 % of 620
    tree = build_tree(f, config=TreeConfig(min_cluster_fraction=0.05, root_cluster_fraction=0.02), quiet=True)
    assert _same_partition(tree.labels(1), obj)
    with pytest.raises(ConfigError, match="root_cluster_fraction"):
        TreeConfig(root_cluster_fraction=0.5).validate()


def test_tree_round_trip_in_a_run_dir(tmp_path):
    f, _, _ = hierarchical_features(np.random.default_rng(9))
    tree = build_tree(f, quiet=True)
    tree.save(tmp_path / TREE_FILE)
    back = SegmentTree.load(tmp_path / TREE_FILE)
    assert len(back) == len(tree) and back.n_gaussians == tree.n_gaussians
    for a, b in zip(tree.nodes, back.nodes):
        assert (a.level, a.parent) == (b.level, b.parent) and np.array_equal(a.gaussians, b.gaussians)


def test_bad_inputs_are_rejected():
    f = np.zeros((10, 2, 4), np.float32)
    with pytest.raises(ConfigError, match="features"):
        build_tree(np.zeros((10, 4)), quiet=True)
    with pytest.raises(ConfigError, match="max_level"):
        build_tree(f, max_level=3, quiet=True)
    with pytest.raises(ConfigError, match="include"):
        build_tree(f, include=np.ones(3, bool), quiet=True)
    with pytest.raises(ConfigError, match="min_cluster_fraction"):
        TreeConfig(min_cluster_fraction=0.7).validate()


def _contrib(ids, weights, H, W):
    ids = torch.tensor(ids, dtype=torch.int32).reshape(H, W, -1)
    weights = torch.tensor(weights, dtype=torch.float32).reshape(H, W, -1)
    return Contributions(ids, weights, torch.ones(H, W), weights.sum(-1))


def test_segmentable_gaussians_are_shown_somewhere_and_opaque():
    # 1 x 3 view, K = 2: Gaussian 0 is the heaviest twice, 1 once (in a second view), 2 only behind,
    # 3 is the heaviest but nearly transparent, 4 never appears
    a = _contrib([[0, 2], [0, 2], [3, -1]], [[0.6, 0.3], [0.7, 0.2], [0.5, 0.0]], 1, 3)
    b = _contrib([[1, 2], [-1, -1], [-1, -1]], [[0.9, 0.1], [0.0, 0.0], [0.0, 0.0]], 1, 3)
    opacities = np.array([0.9, 0.9, 0.9, 0.01, 0.9])
    assert segmentable_gaussians(opacities, [a, b]).tolist() == [True, True, False, False, False]
    assert segmentable_gaussians(opacities, [a, b], min_pixels=2).tolist() == [True, False, False, False, False]
    with pytest.raises(ConfigError, match="Gaussian 3"):
        segmentable_gaussians(opacities[:3], [a])


def test_an_unsplit_node_is_tried_again_one_level_deeper():
    rng = np.random.default_rng(10)
    f, obj, part = hierarchical_features(rng)
    # level 2 carries no split (it repeats level 1), level 3 holds the parts
    f = np.stack([f[:, 0], f[:, 0] + 0.01 * rng.normal(size=f[:, 0].shape), f[:, 1]], axis=1).astype(np.float32)
    tree = build_tree(f, quiet=True)
    _check_nested(tree, np.ones(len(obj), bool))
    # the parts, found on f_3, are the objects' children: one level below them, no copy between
    assert tree.depth == 2 and len(tree.at_level(2)) == 7 and _same_partition(tree.labels(2), part)
    assert all(tree.nodes[n.parent].level == 1 for n in tree.at_level(2))
    assert all(n.id == i for i, n in enumerate(tree.nodes))
    assert [n.level for n in tree.nodes] == sorted(n.level for n in tree.nodes)  # breadth first
    literal = build_tree(f, config=TreeConfig(carry_unsplit=False), quiet=True)
    assert literal.depth == 1 and _same_partition(literal.labels(3), obj)


def test_a_split_found_two_levels_late_keeps_its_depth_less_one(tmp_path):
    rng = np.random.default_rng(11)
    f, obj, part = hierarchical_features(rng)
    # levels 2 and 3 repeat level 1, level 4 holds the parts
    same = [f[:, 0] + 0.01 * rng.normal(size=f[:, 0].shape) for _ in range(2)]
    f = np.stack([f[:, 0], *same, f[:, 1]], axis=1).astype(np.float32)
    tree = build_tree(f, quiet=True)  # carry_lift = 1
    _check_nested(tree, np.ones(len(obj), bool))
    assert tree.depth == 3 and len(tree.at_level(2)) == 0 and len(tree.at_level(3)) == 7
    assert all(tree.nodes[n.parent].level == 1 for n in tree.at_level(3))  # two levels below their parent
    assert _same_partition(tree.labels(2), obj) and _same_partition(tree.labels(3), part)
    tree.save(tmp_path / TREE_FILE)  # the gap survives a save and a load
    back = SegmentTree.load(tmp_path / TREE_FILE)
    assert [(n.level, n.parent) for n in back.nodes] == [(n.level, n.parent) for n in tree.nodes]
    for lift, depth in ((None, 2), (0, 4)):  # just below the node; at the level that split it
        other = build_tree(f, config=TreeConfig(carry_lift=lift), quiet=True)
        assert other.depth == depth and _same_partition(other.labels(depth), part)
        assert _same_partition(other.labels(depth - 1), obj)
    # the root's children stay at level 1 even when the root splits late
    blob = _directions(1, f.shape[2], rng)[np.zeros(len(obj), int)] + 0.05 * rng.normal(size=f[:, 0].shape)
    late = build_tree(np.stack([blob, blob, f[:, 0]], axis=1).astype(np.float32), config=TreeConfig(carry_lift=0),
                      quiet=True)
    assert late.depth == 1 and _same_partition(late.labels(1), obj)
    with pytest.raises(ConfigError, match="carry_lift"):
        TreeConfig(carry_lift=-1).validate()
