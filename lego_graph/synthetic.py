"""Synthetic scene graphs and embeddings of realistic shape, for benchmarks and tests.

Nothing here is used on real data. `clustered_vectors` imitates CLIP embeddings of 3D segments:
unit vectors around a few thousand cluster centres, which themselves group around a few hundred
"concept" directions (segments of one kind of object look alike, and similar kinds of object are
close in CLIP space). `uniform_vectors` is the structureless worst case of approximate search.
`random_graph` builds a full tree of `n_levels` levels with about `n_nodes` nodes (level sizes grow
geometrically), nested Gaussian membership (a node holds the union of its children's Gaussians, the
finest level partitions them), embeddings that drift from parent to child, same-level adjacency
edges, best views and a few labels, columnar and fast (`SceneGraph.from_table`).
"""

from __future__ import annotations

import numpy as np

from lego_graph.model import NodeTable, SceneGraph

__all__ = ["clustered_vectors", "uniform_vectors", "random_graph"]


def _unit(x: np.ndarray) -> np.ndarray:
    return (x / np.linalg.norm(x, axis=1, keepdims=True)).astype(np.float32)


def uniform_vectors(n: int, dim: int = 512, seed: int = 0) -> np.ndarray:
    """``[n, dim]`` float32 unit vectors drawn uniformly on the sphere."""
    rng = np.random.default_rng(seed)
    return _unit(rng.standard_normal((n, dim), dtype=np.float32))


def clustered_vectors(n: int, dim: int = 512, n_centres: int = 4000, spread: float = 0.6,
                      seed: int = 0, centres: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """``(vectors [n, dim], centres [n_centres, dim])`` float32 unit rows.

    Centres form groups of 20 around ``n_centres / 20`` concept directions (cosine ~0.85 to their
    concept); each vector is a random centre plus isotropic noise of norm `spread` (cosine ~0.86 to
    its centre at 0.6). Pass the `centres` of an earlier call to draw more vectors (queries) from
    the same clusters.
    """
    rng = np.random.default_rng(seed)
    if centres is None:
        concepts = _unit(rng.standard_normal((max(1, n_centres // 20), dim), dtype=np.float32))
        centres = _unit(concepts[np.arange(n_centres) % len(concepts)]
                        + rng.standard_normal((n_centres, dim), dtype=np.float32) * (0.6 / np.sqrt(dim)))
    which = rng.integers(0, len(centres), n)
    noise = rng.standard_normal((n, dim), dtype=np.float32) * np.float32(spread / np.sqrt(dim))
    return _unit(centres[which] + noise), centres


def _level_sizes(n_nodes: int, n_levels: int, branching: float) -> np.ndarray:
    weights = branching ** np.arange(n_levels, dtype=np.float64)
    sizes = np.maximum(1, np.round(weights / weights.sum() * n_nodes)).astype(np.int64)
    sizes = np.maximum.accumulate(sizes)  # a child level has at least as many nodes as its parent's
    sizes[-1] += max(0, n_nodes - int(sizes.sum()))
    return sizes


def random_graph(n_nodes: int = 100_000, n_levels: int = 8, dim: int = 512, *, gaussians_per_leaf: int = 16,
                 adj_per_node: float = 3.0, views_per_node: int = 3, model_id: str = "synthetic-clip",
                 branching: float = 3.0, seed: int = 0) -> SceneGraph:
    """A valid `SceneGraph` of about `n_nodes` nodes over `n_levels` levels (see the module docstring).

    Every node gets a `dim`-d embedding under `model_id` (none when ``dim == 0``); one node in ten a
    label and score.
    """
    rng = np.random.default_rng(seed)
    sizes = _level_sizes(n_nodes, n_levels, branching)
    n = int(sizes.sum())
    starts = np.concatenate([[0], np.cumsum(sizes)])
    level = np.repeat(np.arange(1, n_levels + 1), sizes)
    parent = np.full(n, -1, np.int64)
    for lv in range(1, n_levels):  # each node of level lv+1 picks a parent at level lv; every parent gets one
        lo, hi, m = starts[lv - 1], starts[lv], sizes[lv]
        pick = rng.integers(lo, hi, m)
        pick[: hi - lo] = np.arange(lo, hi)[: m]
        parent[starts[lv]:starts[lv + 1]] = np.sort(pick)
    # Gaussians: leaves partition them; an inner node (every one has a child, as level sizes never
    # shrink) holds the union of its subtree's leaves
    leaf_lo = starts[-2]
    counts = rng.integers(max(1, gaussians_per_leaf // 2), gaussians_per_leaf * 3 // 2 + 1, n - leaf_lo)
    leaf_first = np.concatenate([[0], np.cumsum(counts)])
    first = np.zeros(n, np.int64)
    last = np.zeros(n, np.int64)
    first[leaf_lo:], last[leaf_lo:] = leaf_first[:-1], leaf_first[1:]
    first[:leaf_lo], last[:leaf_lo] = np.iinfo(np.int64).max, 0
    for lv in range(n_levels, 1, -1):  # children are sorted by parent, so a subtree's leaves are contiguous
        rows = np.arange(starts[lv - 1], starts[lv])
        np.minimum.at(first, parent[rows], first[rows])
        np.maximum.at(last, parent[rows], last[rows])
    n_g = last - first
    offsets = np.concatenate([[0], np.cumsum(n_g)])
    members = (np.repeat(first - offsets[:-1], n_g) + np.arange(offsets[-1])).astype(np.uint32)
    # geometry: leaves scattered in a 10 m box; a node's sphere holds its children's
    centroid = np.zeros((n, 3))
    radius = np.zeros(n)
    centroid[leaf_lo:] = rng.uniform(0, 10, (n - leaf_lo, 3))
    radius[leaf_lo:] = rng.uniform(0.01, 0.05, n - leaf_lo)
    for lv in range(n_levels - 1, 0, -1):
        rows = np.arange(starts[lv - 1], starts[lv])
        kids = np.arange(starts[lv], starts[lv + 1])
        cnt = np.bincount(parent[kids] - starts[lv - 1], minlength=len(rows)).astype(np.float64)
        for ax in range(3):
            s = np.bincount(parent[kids] - starts[lv - 1], weights=centroid[kids, ax], minlength=len(rows))
            centroid[rows, ax] = np.where(cnt > 0, s / np.maximum(cnt, 1), rng.uniform(0, 10, len(rows)))
        reach = np.linalg.norm(centroid[kids] - centroid[parent[kids]], axis=1) + radius[kids]
        r = np.zeros(len(rows))
        np.maximum.at(r, parent[kids] - starts[lv - 1], reach)
        radius[rows] = np.maximum(r, 0.05)
    # embeddings drift from parent to child
    embeddings = {}
    if dim:
        emb = np.zeros((n, dim), np.float32)
        emb[: sizes[0]] = uniform_vectors(int(sizes[0]), dim, seed + 1)
        for lv in range(2, n_levels + 1):
            rows = np.arange(starts[lv - 1], starts[lv])
            noise = rng.standard_normal((len(rows), dim), dtype=np.float32) * np.float32(0.5 / np.sqrt(dim))
            emb[rows] = _unit(emb[parent[rows]] + noise)
        embeddings[model_id] = (np.arange(n, dtype=np.int64), emb)
    # adjacency: random same-level pairs (never ancestor and descendant)
    m = int(adj_per_node * n)
    a = rng.integers(0, n, m)
    lvl_a = level[a] - 1
    b = starts[lvl_a] + rng.integers(0, 1 << 62, m) % sizes[lvl_a]
    keep = a != b
    lo, hi = np.minimum(a[keep], b[keep]), np.maximum(a[keep], b[keep])
    code = np.unique(lo * n + hi)
    adj = np.stack([code // n, code % n], 1)
    labelled = rng.random(n) < 0.1
    view_offsets = np.arange(n + 1, dtype=np.int64) * views_per_node
    table = NodeTable(
        ids=np.arange(n, dtype=np.int64), level=level.astype(np.int64),
        parent=parent, centroid=centroid, radius=radius,
        bbox_min=centroid - radius[:, None], bbox_max=centroid + radius[:, None],
        n_gaussians=n_g.astype(np.int64), member_offsets=offsets.astype(np.int64), members=members,
        embeddings=embeddings, view_offsets=view_offsets,
        view_ids=rng.integers(0, 200, n * views_per_node), view_scores=rng.random(n * views_per_node),
        view_names=[f"frame_{v:05d}.png" for v in rng.integers(0, 200, n * views_per_node)],
        label=[f"object {i}" if lab else None for i, lab in enumerate(labelled)],
        caption=[None] * n, score=np.where(labelled, rng.random(n), np.nan),
        attrs=[{} for _ in range(n)],
    )
    return SceneGraph.from_table(table, adj)
