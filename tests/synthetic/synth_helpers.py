"""Hand-made ground truth for the synthetic-world tests (a uniquely named module: `conftest` is
ambiguous across test folders)."""

from __future__ import annotations

import numpy as np

from lego.synthetic.groundtruth import GroundTruth, GTNode


def hand_truth(views: list[np.ndarray], nodes: list[tuple[str, int | None]]) -> GroundTruth:
    """A GroundTruth from per-view maps ``[D+1, H, W]`` and (label, parent) per node (node 0 is the
    root, pre-order); objects are the children of the root, their template is their label."""
    gt_nodes: list[GTNode] = []
    for i, (label, parent) in enumerate(nodes):
        depth = 0 if parent is None else gt_nodes[parent].depth + 1
        obj = -1 if parent is None else (i if parent == 0 else gt_nodes[parent].object)
        gt_nodes.append(GTNode(i, label, depth, parent, None if obj < 0 else nodes[obj][0], obj))
    D = max(n.depth for n in gt_nodes)
    names = [f"view_{v:04d}" for v in range(len(views))]
    truth = GroundTruth(gt_nodes, [], [], np.zeros((0, D + 1), np.int64), names)
    truth.objects = [{"id": n.id, "template": n.label, "levels": truth.subtree_depth(n.id)} for n in gt_nodes if n.depth == 1]
    for v, maps in enumerate(views):
        truth.maps[v] = np.asarray(maps, np.int32)
    return truth


def paint(shape: tuple[int, int], regions: list[tuple[list[int], tuple[int, int, int, int]]]) -> np.ndarray:
    """Per-depth maps ``[D+1, H, W]`` from (root-to-leaf node path, (y0, y1, x0, x1)) rectangles,
    painted in order; paths shorter than the deepest repeat their leaf (the deepest-ancestor rule)."""
    D = max(len(p) for p, _ in regions) - 1
    maps = np.full((D + 1, *shape), -1, np.int32)
    for path, (y0, y1, x0, x1) in regions:
        full = list(path) + [path[-1]] * (D + 1 - len(path))
        for d, node in enumerate(full):
            maps[d, y0:y1, x0:x1] = node
    return maps
