"""`SegmentTree`: the nested segments of a scene (output of the segmentation stage, Sec 3.2).

Level convention (as in lego.levels and the database): level 0 is the root (the whole scene);
levels 1..L are the structural levels, 1 the coarsest. Every node holds the sorted ids of its
Gaussians; a child's Gaussians are a subset of its parent's, and siblings are disjoint.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lego.errors import RunDirError

__all__ = ["SegmentNode", "SegmentTree"]

_FORMAT = "lego-segment-tree/1"


@dataclass
class SegmentNode:
    id: int  # == index in SegmentTree.nodes
    level: int  # 0 = root, 1..L
    parent: int | None  # None only for the root
    gaussians: np.ndarray  # [n] int64, sorted unique Gaussian ids


@dataclass
class SegmentTree:
    nodes: list[SegmentNode]  # nodes[0] is the root
    n_gaussians: int

    def __post_init__(self) -> None:
        if not self.nodes or self.nodes[0].parent is not None or self.nodes[0].level != 0:
            raise RunDirError("a SegmentTree starts with its root: nodes[0] with level 0 and no parent")
        for i, node in enumerate(self.nodes):
            if node.id != i:
                raise RunDirError(f"SegmentTree node at index {i} has id {node.id}")
            if i and (node.parent is None or not 0 <= node.parent < i):
                raise RunDirError(f"SegmentTree node {i} must name an earlier node as parent, got {node.parent}")
            if i and node.level != self.nodes[node.parent].level + 1:
                raise RunDirError(
                    f"SegmentTree node {i} has level {node.level}, its parent {node.parent} level "
                    f"{self.nodes[node.parent].level}: a child is exactly one level below its parent"
                )

    def __len__(self) -> int:
        return len(self.nodes)

    @property
    def depth(self) -> int:
        """The deepest level present (0 for a root alone)."""
        return max(n.level for n in self.nodes)

    def children(self, node_id: int) -> list[int]:
        return [n.id for n in self.nodes if n.parent == node_id]

    def at_level(self, level: int) -> list[SegmentNode]:
        return [n for n in self.nodes if n.level == level]

    def labels(self, level: int) -> np.ndarray:
        """``[N]`` int64: for each Gaussian, the id of its node at `level`, or of its deepest ancestor
        above `level` where the branch stopped splitting earlier."""
        out = np.zeros(self.n_gaussians, dtype=np.int64)
        for node in sorted(self.nodes, key=lambda n: n.level):
            if node.level <= level:
                out[node.gaussians] = node.id
        return out

    def save(self, path: str | Path) -> None:
        """``path`` is a ``.npz`` (Gaussian ids) with a ``.json`` beside it (structure)."""
        path = Path(path)
        ids = np.concatenate([n.gaussians for n in self.nodes]) if self.nodes else np.zeros(0, np.int64)
        offsets = np.cumsum([0] + [len(n.gaussians) for n in self.nodes])
        np.savez_compressed(path, ids=ids.astype(np.int64), offsets=offsets.astype(np.int64))
        meta = {"format": _FORMAT, "n_gaussians": self.n_gaussians,
                "nodes": [{"id": n.id, "level": n.level, "parent": n.parent} for n in self.nodes]}
        path.with_suffix(".json").write_text(json.dumps(meta, indent=1))

    @classmethod
    def load(cls, path: str | Path) -> "SegmentTree":
        path = Path(path)
        try:
            meta = json.loads(path.with_suffix(".json").read_text())
            if meta.get("format") != _FORMAT:
                raise RunDirError(f"{path} is not a segment tree (expected format {_FORMAT})")
            with np.load(path, allow_pickle=False) as z:
                ids, offsets = z["ids"], z["offsets"]
            nodes = [
                SegmentNode(int(m["id"]), int(m["level"]), m["parent"], ids[offsets[i]:offsets[i + 1]])
                for i, m in enumerate(meta["nodes"])
            ]
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise RunDirError(f"cannot read segment tree {path}: {exc}") from None
        return cls(nodes, int(meta["n_gaussians"]))
