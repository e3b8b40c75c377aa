"""Benchmark: optimal view scores (Sec 3.3) per view, and E_adj construction, on random data.

    python bench/bench_grounding.py [--quick]

A tree of 8 x 8 x 8 segments (584 nodes) over N Gaussians; each view is H x W pixels with K
contributors drawn mostly (90 %) from the segment laid out under the pixel, so most pixels are
single-segment and boundaries are mixed, as in a real render; per-pixel opacity a in 0.2..0.7 with
weights a (1 - a)^k; 60 SAM-like masks per view. Prints
seconds per view for `view_scores` and seconds for `adjacency_pairs` on 584 and 20,000 spheres.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from lego.graph import adjacency_pairs
from lego.language.grounding import view_scores
from lego.masks.maskset import MaskSet
from lego.render.contributions import Contributions
from lego.segment import SegmentNode, SegmentTree


def make_tree(n_gaussians: int, branching: int = 8, depth: int = 3) -> tuple[SegmentTree, np.ndarray]:
    leaves = branching ** depth
    leaf_of = np.sort(np.random.default_rng(0).integers(0, leaves, n_gaussians))
    nodes = [SegmentNode(0, 0, None, np.arange(n_gaussians))]
    parents = [0]
    for level in range(1, depth + 1):
        span = branching ** (depth - level)  # leaves per node at this level
        new = []
        for k in range(branching ** level):
            members = np.flatnonzero((leaf_of // span) == k)
            nodes.append(SegmentNode(len(nodes), level, parents[k // branching], members))
            new.append(len(nodes) - 1)
        parents = new
    return SegmentTree(nodes, n_gaussians), leaf_of


def make_view(tree: SegmentTree, leaf_of: np.ndarray, H: int, W: int, K: int, rng) -> tuple[Contributions, MaskSet]:
    leaves = int(leaf_of.max()) + 1
    members = [np.flatnonzero(leaf_of == i) for i in range(leaves)]
    grid = rng.permutation(leaves)[: 16 * 32].reshape(16, 32)
    cell = grid[np.arange(H)[:, None] * 16 // H, np.arange(W)[None, :] * 32 // W]  # [H, W] leaf under pixel
    pick = np.array([rng.choice(members[c], K) if len(members[c]) else np.zeros(K, int) for c in cell.reshape(-1)])
    stray = rng.random(pick.shape) < 0.1
    pick[stray] = rng.integers(0, len(leaf_of), stray.sum())
    a = rng.uniform(0.2, 0.7, (H * W, 1))  # per-pixel opacity: w_k = a (1 - a)^k, heaviest first
    w = (a * (1 - a) ** np.arange(K)).astype(np.float32)
    ids = torch.from_numpy(pick.reshape(H, W, K).astype(np.int32))
    weights = torch.from_numpy(w.reshape(H, W, K))
    contrib = Contributions(ids, weights, torch.ones(H, W), weights.sum(-1))
    masks = np.zeros((60, H, W), bool)
    for m in range(60):
        y0, x0 = rng.integers(0, H - 8), rng.integers(0, W - 8)
        masks[m, y0:y0 + rng.integers(8, H // 2), x0:x0 + rng.integers(8, W // 2)] = True
    return contrib, MaskSet(masks, np.zeros(60, np.int8), np.ones(60, np.float32))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="small sizes, a few seconds")
    args = ap.parse_args()
    N, H, W, K, V = (50_000, 128, 128, 8, 3) if args.quick else (500_000, 256, 256, 16, 10)
    rng = np.random.default_rng(0)
    tree, leaf_of = make_tree(N)
    views = [make_view(tree, leaf_of, H, W, K, rng) for _ in range(V)]
    t = time.perf_counter()
    s = view_scores(tree, [c for c, _ in views], [m for _, m in views])
    dt = time.perf_counter() - t
    print(f"view_scores: {len(tree)} nodes, {V} views of {H}x{W}, K={K}, N={N}: "
          f"{dt / V * 1000:.0f} ms per view ({(s.score > 0).sum()} (node, view) pairs scored > 0)")
    adjacency_pairs(np.zeros((2, 3)), np.ones(2), np.ones(2, int), np.full(2, -1))  # warm-up (imports scipy)
    for n in (584, 20_000):
        c = rng.random((n, 3)) * 10
        r = rng.random(n) * 10 / n ** (1 / 3)
        level = np.ones(n, int)
        t = time.perf_counter()
        pairs = adjacency_pairs(c, r, level, np.full(n, -1))
        print(f"adjacency_pairs: {n} spheres -> {len(pairs)} edges in {(time.perf_counter() - t) * 1000:.1f} ms")


if __name__ == "__main__":
    main()
