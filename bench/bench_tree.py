"""Benchmark: top-down recursive HDBSCAN tree (lego.segment.build_tree) on a million Gaussians.

Features are synthetic with a known hierarchy: `branching` children per node per level (default
8 objects -> 4 parts -> 3 sub-parts, then no further split), each node a random unit direction
per level plus Gaussian noise, so the tree found can be checked against the truth (Rand-style: the
share of Gaussians whose level-k node holds a majority of their true level-k cluster). Each node
also has a place (objects on a grid, parts around their object, ...), so the tree runs with the
Gaussian means and its spatial stray step as the pipeline's does (``--no-means``: features only).

    python bench/bench_tree.py            # 1,000,000 Gaussians
    python bench/bench_tree.py --quick    # 100,000 Gaussians
"""

from __future__ import annotations

import argparse
import time

import numpy as np


def clustered_features(n: int, branching: list[int], levels: int = 8, dim: int = 8, noise: float = 0.08,
                       seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """``([n, levels, dim] float32 features, [n, len(branching)] int64 true node per depth)``."""
    rng = np.random.default_rng(seed)
    truth = np.zeros((n, len(branching)), dtype=np.int64)
    code = np.zeros(n, dtype=np.int64)
    for k, b in enumerate(branching):
        code = code * b + rng.integers(0, b, n)
        truth[:, k] = code
    f = np.empty((n, levels, dim), dtype=np.float32)
    for k in range(levels):
        ids = truth[:, min(k, len(branching) - 1)]
        dirs = rng.normal(size=(int(ids.max()) + 1, dim)).astype(np.float32)
        dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
        f[:, k] = dirs[ids] + noise * rng.normal(size=(n, dim)).astype(np.float32)
    return f, truth


def clustered_means(truth: np.ndarray, seed: int = 0) -> np.ndarray:
    """``[n, 3]`` positions: each node an offset from its parent (spread shrinking with depth) plus
    a little jitter, so every true node is a compact blob inside its parent's, apart from its siblings."""
    rng = np.random.default_rng(seed)
    x = np.zeros((truth.shape[0], 3))
    spread = 10.0
    for k in range(truth.shape[1]):
        offsets = rng.uniform(-spread, spread, size=(int(truth[:, k].max()) + 1, 3))
        x += offsets[truth[:, k]]
        spread /= 4.0
    return x + rng.normal(scale=spread / 4.0, size=x.shape)


def purity(labels: np.ndarray, truth: np.ndarray) -> float:
    """Share of items whose predicted cluster's majority true cluster is their own."""
    pairs = labels.astype(np.int64) * (int(truth.max()) + 1) + truth
    uniq, counts = np.unique(pairs, return_counts=True)
    best = {}
    for p, c in zip(uniq, counts):
        lab = int(p // (truth.max() + 1))
        best[lab] = max(best.get(lab, 0), int(c))
    return sum(best.values()) / labels.size


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="100k Gaussians instead of 1M")
    parser.add_argument("--n", type=int, default=None, help="number of Gaussians")
    parser.add_argument("--max-points", type=int, default=None, help="TreeConfig.max_points")
    parser.add_argument("--no-means", action="store_true", help="features only (no spatial stray step)")
    args = parser.parse_args()
    from lego.config import TreeConfig
    from lego.segment import build_tree

    n = args.n or (100_000 if args.quick else 1_000_000)
    branching = [8, 4, 3]
    t0 = time.perf_counter()
    f, truth = clustered_features(n, branching)
    means = None if args.no_means else clustered_means(truth)
    t1 = time.perf_counter()
    config = TreeConfig() if args.max_points is None else TreeConfig(max_points=args.max_points)
    tree = build_tree(f, means=means, config=config, quiet=True)
    t2 = time.perf_counter()
    print(f"build_tree: {n:,} Gaussians, L=8, d=8, true branching {branching}, max_points {config.max_points}, "
          f"{'no means' if means is None else 'with means (stray step)'}")
    print(f"  features generated in {t1 - t0:.1f} s; tree in {t2 - t1:.1f} s; {len(tree)} nodes, depth {tree.depth}")
    expected = np.cumprod(branching)
    for k in range(1, tree.depth + 1):
        found = len(tree.at_level(k))
        ref = expected[k - 1] if k <= len(branching) else 0
        print(f"  level {k}: {found} nodes (truth {ref}), purity {purity(tree.labels(k), truth[:, min(k, len(branching)) - 1]):.4f}")


if __name__ == "__main__":
    main()
