"""`GroundTruth`: the known part hierarchy of a synthetic scene, per Gaussian and per pixel.

Depth convention (the project's level convention): depth 0 is the scene root (node 0, the whole
scene, never a database node), depth 1 the objects, depth 2 their parts, and so on; node ids are
pre-order, so a parent's id is smaller than its children's.

Where a branch stops above a depth (the pot is a leaf at depth 2 while the bouquet goes down to
petals at depth 5), the tables and maps at the deeper depths hold the deepest existing ancestor,
exactly as `lego.segment.SegmentTree.labels` does: every depth is a partition of the foreground,
and a node's region is ``map[node.depth] == node.id`` whatever its depth. Background pixels are -1
at every depth (column 0 of the per-pixel maps is 0 on the foreground).

`match_mask` finds the node that best explains a 2D mask (highest IoU over all nodes at any depth);
the simulated encoder and the granularity statistics use it, and so can any metric.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from lego.errors import SceneError

__all__ = ["GTNode", "GroundTruth", "MaskMatch", "ancestor_table", "FORMAT", "BACKGROUND"]

FORMAT = "lego-synth-gt/1"
BACKGROUND = -1  # id of background pixels in every per-pixel map


@dataclass(frozen=True)
class GTNode:
    id: int
    label: str  # text label ("handle", "pitcher", "petal")
    depth: int  # 0 = scene root, 1 = object, 2 = part, ...
    parent: int | None  # None only for the root
    template: str | None  # template of the object this node belongs to (None for the root)
    object: int  # id of its depth-1 ancestor (itself for an object, -1 for the root)


def ancestor_table(nodes: list[GTNode]) -> np.ndarray:
    """``[n_nodes, D+1]`` int64: the ancestor of every node at every depth (itself at its own depth
    and below: the deepest-ancestor rule). Nodes must be in pre-order (parents first)."""
    depth = max(n.depth for n in nodes)
    path = np.zeros((len(nodes), depth + 1), dtype=np.int64)
    for n in nodes:
        if n.parent is not None:
            path[n.id] = path[n.parent]
        path[n.id, n.depth:] = n.id
    return path


@dataclass(frozen=True)
class MaskMatch:
    """The ground-truth node that best explains a mask."""

    node: int  # node id, -1 when the mask covers no foreground
    iou: float  # IoU of the mask with that node's visible region
    shares: dict[int, float]  # node at the matched depth -> share of the mask's pixels (-1 = background)


@dataclass(eq=False)
class GroundTruth:
    """Nodes, relations, per-Gaussian node ids and per-view node maps of one synthetic scene."""

    nodes: list[GTNode]  # nodes[i].id == i, nodes[0] is the root
    relations: list[tuple[int, str, int]]  # (a, "part_of" | "on" | "next_to", b)
    objects: list[dict]  # per object: id, template, size, position, yaw, support, levels
    gaussian_ids: np.ndarray  # [N, D+1] int64: node of each Gaussian at each depth (column 0 = root)
    view_names: list[str]  # [V] image stems
    scene_dir: Path | None = None  # where per-view maps are read from (gt/<stem>.npz)
    maps: dict[int, np.ndarray] = field(default_factory=dict)  # view -> [D+1, H, W] int32 (cache)
    meta: dict = field(default_factory=dict)  # preset, seed, map method, camera kinds, ...
    downscale: int = 1  # maps read from files are subsampled to match images loaded with this factor
    path: np.ndarray = field(init=False, repr=False)  # [n_nodes, D+1] ancestor at each depth
    _areas: dict = field(init=False, repr=False)  # view -> [n_nodes] visible pixels (cache)

    def __post_init__(self) -> None:
        for i, n in enumerate(self.nodes):
            if n.id != i or (i == 0) != (n.parent is None) or (i and not 0 <= n.parent < i):
                raise SceneError(f"ground-truth node {i} is malformed: {n} (ids must be pre-order, root first)")
        depth = self.max_depth
        self.path = ancestor_table(self.nodes)
        self._areas = {}
        if self.gaussian_ids.ndim != 2 or self.gaussian_ids.shape[1] != depth + 1:
            raise SceneError(f"per-Gaussian ground truth must be [N, {depth + 1}], got {self.gaussian_ids.shape}")

    # -- structure -------------------------------------------------------------------------------
    @property
    def max_depth(self) -> int:
        return max(n.depth for n in self.nodes)

    @property
    def n_gaussians(self) -> int:
        return self.gaussian_ids.shape[0]

    def __len__(self) -> int:
        return len(self.nodes)

    @property
    def labels(self) -> list[str]:
        return [n.label for n in self.nodes]

    def children(self, node: int) -> list[int]:
        return [n.id for n in self.nodes if n.parent == node]

    def ancestors(self, node: int) -> list[int]:
        """Ids from the object (depth 1) down to `node` itself; empty for the root."""
        return [int(a) for a in self.path[node, 1 : self.nodes[node].depth + 1]]

    def subtree_depth(self, node: int) -> int:
        """Depth of the deepest node under `node` (its own depth for a leaf)."""
        below = self.path[:, self.nodes[node].depth] == node
        return max(self.nodes[i].depth for i in np.flatnonzero(below))

    def gaussians_at(self, depth: int) -> np.ndarray:
        """``[N]`` node id of every Gaussian at `depth` (deepest-ancestor rule)."""
        return self.gaussian_ids[:, min(depth, self.max_depth)]

    def nodes_at(self, depth: int) -> list[GTNode]:
        return [n for n in self.nodes if n.depth == depth]

    # -- per-view maps -----------------------------------------------------------------------------
    def view_maps(self, v: int) -> np.ndarray:
        """``[D+1, H, W]`` int32 node ids of view `v` at every depth, -1 on the background."""
        if v not in self.maps:
            if self.scene_dir is None or not 0 <= v < len(self.view_names):
                raise SceneError(f"no ground-truth maps for view {v} ({len(self.view_names)} views)")
            path = self.scene_dir / "gt" / f"{self.view_names[v]}.npz"
            try:
                with np.load(path, allow_pickle=False) as z:
                    maps = z["maps"].astype(np.int32)
            except (OSError, KeyError, ValueError) as exc:
                raise SceneError(f"cannot read ground-truth maps {path}: {exc}") from None
            k = self.downscale
            if k > 1:  # the pixel nearest each downscaled pixel's centre; sizes floor-divided like Cameras
                H, W = maps.shape[1] // k, maps.shape[2] // k
                maps = np.ascontiguousarray(maps[:, k // 2 :: k, k // 2 :: k][:, :H, :W])
            self.maps[v] = maps
        return self.maps[v]

    def view_map(self, v: int, depth: int) -> np.ndarray:
        """``[H, W]`` node ids of view `v` at `depth` (deeper than the tree: the deepest level)."""
        return self.view_maps(v)[min(depth, self.max_depth)]

    def node_areas(self, v: int) -> np.ndarray:
        """``[n_nodes]`` visible pixel count of every node's region in view `v`."""
        if v not in self._areas:
            maps = self.view_maps(v)
            areas = np.zeros(len(self.nodes), dtype=np.int64)
            for d in range(1, maps.shape[0]):
                m = maps[d][maps[d] >= 0]
                counts = np.bincount(m, minlength=len(self.nodes))
                at_d = np.array([n.depth == d for n in self.nodes])
                areas[at_d] = counts[at_d]
            areas[0] = int((maps[0] >= 0).sum())
            self._areas[v] = areas
        return self._areas[v]

    def node_mask(self, v: int, node: int) -> np.ndarray:
        """``[H, W]`` bool visible region of `node` in view `v`."""
        return self.view_maps(v)[self.nodes[node].depth] == node

    def match_mask(self, v: int, mask: np.ndarray) -> MaskMatch:
        """The node (any depth >= 1) whose visible region in view `v` has the highest IoU with
        `mask` ``[H, W]`` bool, and the pixel shares of the nodes the mask covers at that depth.
        Ties (a node whose only child has the same region) go to the shallower node."""
        maps = self.view_maps(v)
        if mask.shape != maps.shape[1:]:
            raise SceneError(f"mask is {mask.shape}, view {v} is {maps.shape[1:]}")
        area = int(mask.sum())
        if area == 0:
            return MaskMatch(BACKGROUND, 0.0, {})
        areas = self.node_areas(v)
        best, best_iou, best_depth = BACKGROUND, 0.0, 1
        for d in range(1, maps.shape[0]):
            vals = maps[d][mask]
            inter = np.bincount(vals[vals >= 0], minlength=len(self.nodes))
            cand = np.flatnonzero(inter)
            cand = cand[[self.nodes[c].depth == d for c in cand]]
            if not len(cand):
                continue
            iou = inter[cand] / (area + areas[cand] - inter[cand])
            k = int(np.argmax(iou))
            if iou[k] > best_iou:
                best, best_iou, best_depth = int(cand[k]), float(iou[k]), d
        vals = maps[best_depth][mask]
        ids, counts = np.unique(vals, return_counts=True)
        return MaskMatch(best, best_iou, {int(i): c / area for i, c in zip(ids, counts)})

    # -- files -------------------------------------------------------------------------------------
    def to_json(self) -> dict:
        return {
            "format": FORMAT,
            "max_depth": self.max_depth,
            "background": BACKGROUND,
            "nodes": [
                {"id": n.id, "label": n.label, "depth": n.depth, "parent": n.parent, "template": n.template,
                 "object": n.object}
                for n in self.nodes
            ],
            "relations": [list(r) for r in self.relations],
            "objects": self.objects,
            "views": self.view_names,
            "gaussians_file": "gt/gaussians.npz",
            "maps_files": "gt/<view>.npz",
            **self.meta,
        }

    def save(self, scene_dir: Path) -> None:
        """Write gt.json, gt/gaussians.npz and gt/<view>.npz for every view held in memory."""
        (scene_dir / "gt").mkdir(parents=True, exist_ok=True)
        (scene_dir / "gt.json").write_text(json.dumps(self.to_json(), indent=1))
        np.savez_compressed(scene_dir / "gt" / "gaussians.npz", format=np.array(FORMAT),
                            ids=self.gaussian_ids.astype(np.int32))
        for v, maps in sorted(self.maps.items()):
            np.savez_compressed(scene_dir / "gt" / f"{self.view_names[v]}.npz", format=np.array(FORMAT),
                                maps=maps.astype(np.int32))

    @classmethod
    def load(cls, scene_dir: str | Path, downscale: int = 1) -> "GroundTruth":
        """Read the ground truth of a scene directory written by `lego synth` (maps load lazily;
        `downscale` matches them to images loaded with ``load_scene(..., downscale=k)``)."""
        scene_dir = Path(scene_dir)
        if isinstance(downscale, bool) or not isinstance(downscale, int) or downscale < 1:
            raise SceneError(f"downscale must be an int >= 1, got {downscale!r}")
        path = scene_dir / "gt.json"
        try:
            meta = json.loads(path.read_text())
        except FileNotFoundError:
            raise SceneError(f"{scene_dir} has no gt.json: is it a scene written by `lego synth`?") from None
        except (OSError, json.JSONDecodeError) as exc:
            raise SceneError(f"cannot read {path}: {exc}") from None
        if meta.get("format") != FORMAT:
            raise SceneError(f"{path} has format {meta.get('format')!r}, expected {FORMAT!r}")
        try:
            nodes = [GTNode(int(n["id"]), str(n["label"]), int(n["depth"]), None if n["parent"] is None else int(n["parent"]),
                            n["template"], int(n["object"])) for n in meta["nodes"]]
            relations = [(int(a), str(r), int(b)) for a, r, b in meta["relations"]]
            with np.load(scene_dir / "gt" / "gaussians.npz", allow_pickle=False) as z:
                ids = z["ids"].astype(np.int64)
        except (KeyError, TypeError, ValueError, OSError) as exc:
            raise SceneError(f"malformed ground truth in {scene_dir}: {exc}") from None
        known = {"format", "max_depth", "background", "nodes", "relations", "objects", "views", "gaussians_file",
                 "maps_files"}
        return cls(nodes, relations, meta.get("objects", []), ids, list(meta.get("views", [])), scene_dir,
                   meta={k: v for k, v in meta.items() if k not in known}, downscale=downscale)
