"""`SegmentTree`: the nested segments of a scene, and `build_tree`, the top-down recursive HDBSCAN
that makes it ("Hierarchical Scene Segmentation", Sec 3.2).

Level convention (as in lego.levels and the database): level 0 is the root (the whole scene);
levels 1..L are the structural levels, 1 the coarsest. Every node holds the sorted ids of its
Gaussians; a child's Gaussians are a subset of its parent's, and siblings are disjoint.

`build_tree` follows the paper: starting from the root, the children of a level-(k-1) node are the
HDBSCAN clusters (the `hdbscan` package) of its Gaussians on their level-k features f_k, recursively
until level L. Where the paper is silent:

- **Features are L2-normalised** per level before clustering: Euclidean distance on the unit
  sphere is monotone in cosine, the similarity the contrastive loss shapes.
- **Who enters clustering**: the Gaussians in `include` (by default all; the pipeline passes
  `segmentable_gaussians`). The others are assigned after the tree (below): their features were
  learnt from few or no pixels of their own.
- **Noise joins its nearest cluster** (highest cosine to its normalised mean), so every level is a
  partition of the clustered Gaussians, as the graph stage and the metrics want. HDBSCAN often
  labels boundary Gaussians, whose features blend two entities, as noise.
- *Deviation* — **a node that does not split** on f_k is tried again on f_{k+1}, f_{k+2}, ...;
  its children come from the first split found, so a level-k node may come from f_{k+1} or deeper.
  The level stage grades levels per local region, so an object's parts may split only on a deeper
  level. ``carry_unsplit=False`` is the literal "until no split". The children of a split found on f_m sit at level ``max(j + 1, m -
  carry_lift)`` below a level-j node (``carry_lift`` = 1): a split found one level late is lifted
  to just below its node, one found further down keeps its depth less one, and the levels between
  report the node (a child may then be more than one level below its parent). The root's children
  are always level 1. ``carry_lift=None`` puts every carried split just below its node,
  which cuts level-2 leaves such as a pitcher's body into pieces at level 3.
- **Minimum cluster size** is relative to the parent (``min_cluster_fraction`` = 0.02), with
  ``root_cluster_fraction`` = 0.005 for the root and a floor ``min_cluster_size``. An object's share
  of the scene falls as the scene grows (in the room preset 2 % is 832 Gaussians, more than a
  mug).
- **HDBSCAN settings**: ``allow_single_cluster`` lets a node without parts stay whole instead of
  splitting into density fragments; ``cluster_selection_epsilon`` = 0.1 merges clusters closer
  than that on the unit sphere; ``min_samples`` = 25 keeps thin bridges of blended Gaussians from
  chaining touching objects.
- *Deviation* — **strays rejoin a sibling** (``stray_fragment`` = 0.05, with ``means``): after a
  split, a child's fragments outside its spatial body (`segment_body`) move to the sibling of the
  nearest body Gaussian, since feature clustering knows nothing of space. The paper's rule is
  ``stray_fragment=0``.
- *Deviation* — **typical strays stay** (``stray_typical`` = 0.25): a stray whose cosine to its
  child's body mean is at least the 0.25 quantile of the body's cosines stays, as a sparse strip
  of the object's own surface, not a blend.
- *Deviation* — **small parts get a node** (``small_part_min`` = 5, with ``means``): a part under
  the minimum cluster size (a teapot's knob is 18 Gaussians, 0.014 of its teapot) has no cluster of
  its own, and HDBSCAN gives it to a sibling. After a split, the members whose cosine to their
  cluster's mean is under ``small_part_cosine`` (0.5) are linked to their spatial neighbours
  (``link_factor`` = 2 times the parent's median spacing) whose features have a cosine of at least
  ``small_part_link`` (0.8) with theirs; each connected group of at least ``small_part_min`` members and
  fewer than the minimum cluster size, whose mean has a cosine under ``small_part_cosine`` with every
  cluster's mean, becomes a child of its own. Only a node that HDBSCAN split: one that did not is
  tried again deeper, as before. ``small_part_min=0`` is the paper's rule.
- *Deviation* — **a piece of the next level stays whole** (``deeper_share`` = 0.05, with
  ``means``; Supp A.1's recursive inclusion, "identity at a fine-grained level strictly
  necessitates identity at all coarser parent levels", applied to the tree). A split on f_k can cut
  through a part that f_{k+1} holds together (a leaf whose f_3 follows its stem on one side and its
  blossom on the other, while its f_4 is one), and a top-down tree never joins it again. After
  each split, the *pieces* are the connected components of the node's Gaussians linked to their
  ``neighbours`` (8) nearest whose f_{k+1} features have a cosine of at least
  ``deeper_cosine`` (0.9); the members of a piece that lie in a cluster other than the piece's
  majority move to it when they are under ``deeper_share`` of their cluster, so a cut-off fragment
  returns and no cluster is dissolved. ``deeper_share=0`` is the paper's rule.
- *Deviation* — **a late split must not interleave** (``carried_mixing`` = 0.4, with ``means``).
  A split found on a deeper level than the node's next (see the carry above) has no level between
  that agrees with it, and on the synthetic world it is often no part at all: f_5 cuts a box wall or
  a pitcher's body into clusters spread through one another, since the few views whose masks cut
  it disagree. After such a split, the *mixing* of two clusters is the share of the ``neighbours``-
  nearest links among their members that join one to the other, over the share random labels of
  the same sizes give (1: spread through one another; parts that only touch along a border stay
  near 0). Clusters of at least ``mixing_min_size`` (30) members that mix at least ``carried_mixing`` are
  one cluster; if one is left, the node has not split and is tried on the next level. A split on the
  node's next level is never touched. ``carried_mixing=0`` is the paper's rule.
- **Large parents**: HDBSCAN runs on a random sample of ``max_points`` Gaussians and the rest join
  the nearest cluster mean, so a million Gaussians finish in minutes.
- *Deviation* — **every Gaussian gets a segment** (``assign_rest``, with ``means``). The tree
  clusters only the Gaussians some view shows (`segmentable_gaussians`); the others (low opacity,
  hidden inside an object, behind its surface) would stay in the root, a third of a typical field, so
  extracting "the mug" would miss its inside. After the tree, each of them descends it (`assign_rest`):
  at every split node it joins the child that most of its ``neighbours`` nearest clustered members in
  3D belong to, each neighbour's vote weighted by how much its identity feature f_s (s the level the
  split was found on) agrees with the Gaussian's, and it stays where its branch ends. The rule is
  scale-free (neighbour counts, cosines and distances relative to the node's own spacing, no
  threshold) and leans on space first, because the features of exactly these Gaussians were learnt
  from few or no pixels of their own; the features break ties between touching entities. Its
  *confidence* in [0, 1] is the product over its steps of the vote margin (the winning share less the
  next) times ``min(1, spacing / distance to the nearest clustered member)``; clustered members have
  confidence 1. Clustering and the graph's geometry (spheres, adjacency) use the clustered members
  only; memberships, exports and the metrics over all Gaussians hold every one.
  ``assign_rest=False`` is the paper's tree.

``docs/tree.md`` explains these choices with their figures and the commands that measure them
(``lego eval segments``, ``bench/bench_tree.py``); ``docs/deviations.md`` gives each deviation's
figure.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Sequence

import numpy as np

from lego.config import TreeConfig
from lego.errors import ConfigError, RunDirError

if TYPE_CHECKING:
    from lego.render.contributions import Contributions

__all__ = ["SegmentNode", "SegmentTree", "build_tree", "segmentable_gaussians", "segment_body", "as_array",
           "assign_rest", "TREE_FILE"]

TREE_FILE = "segment_tree.npz"  # name of the tree in a run directory (with segment_tree.json beside it)

_FORMAT = "lego-segment-tree/2"  # /2 adds per-member confidences and the clustered mask
_FORMATS = ("lego-segment-tree/1", _FORMAT)  # /1 trees read with every member at confidence 1


@dataclass
class SegmentNode:
    id: int  # == index in SegmentTree.nodes
    level: int  # 0 = root, 1..L
    parent: int | None  # None only for the root
    gaussians: np.ndarray  # [n] int64, sorted unique Gaussian ids
    confidence: np.ndarray | None = None  # [n] float32 in [0, 1] per Gaussian (`assign_rest`); None = all 1

    def __post_init__(self) -> None:
        if self.confidence is None:
            self.confidence = np.ones(len(self.gaussians), np.float32)
        if len(self.confidence) != len(self.gaussians):
            raise RunDirError(f"SegmentTree node {self.id} has {len(self.gaussians)} Gaussians but "
                              f"{len(self.confidence)} confidences")


@dataclass
class SegmentTree:
    nodes: list[SegmentNode]  # nodes[0] is the root
    n_gaussians: int
    clustered: np.ndarray | None = None  # [N] bool, the Gaussians HDBSCAN saw; None = those of a level-1 node

    def __post_init__(self) -> None:
        if self.clustered is None:
            self.clustered = np.zeros(self.n_gaussians, bool)
            for node in self.nodes:
                if node.level == 1:
                    self.clustered[node.gaussians] = True
        self.clustered = np.asarray(self.clustered, bool)
        if self.clustered.shape != (self.n_gaussians,):
            raise RunDirError(f"SegmentTree.clustered must be [{self.n_gaussians}] bool, got shape {self.clustered.shape}")
        if not self.nodes or self.nodes[0].parent is not None or self.nodes[0].level != 0:
            raise RunDirError("a SegmentTree starts with its root: nodes[0] with level 0 and no parent")
        for i, node in enumerate(self.nodes):
            if node.id != i:
                raise RunDirError(f"SegmentTree node at index {i} has id {node.id}")
            if i and (node.parent is None or not 0 <= node.parent < i):
                raise RunDirError(f"SegmentTree node {i} must name an earlier node as parent, got {node.parent}")
            if i and node.level <= self.nodes[node.parent].level:
                raise RunDirError(
                    f"SegmentTree node {i} has level {node.level}, its parent {node.parent} level "
                    f"{self.nodes[node.parent].level}: a child is below its parent"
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
        """``[N]`` int64: for each Gaussian, the id of its node at `level`, or of its deepest node
        above `level` where the branch stopped splitting earlier or its next split lies deeper."""
        out = np.zeros(self.n_gaussians, dtype=np.int64)
        for node in sorted(self.nodes, key=lambda n: n.level):
            if node.level <= level:
                out[node.gaussians] = node.id
        return out

    def confidences(self, level: int) -> np.ndarray:
        """``[N]`` float32: for each Gaussian, the confidence of its membership in its `labels` node."""
        out = np.ones(self.n_gaussians, dtype=np.float32)
        for node in sorted(self.nodes, key=lambda n: n.level):
            if node.level <= level:
                out[node.gaussians] = node.confidence
        return out

    def coverage(self, opacities: np.ndarray | None = None) -> dict[str, float]:
        """The share of the Gaussians in a level-1 segment: ``{"gaussians": share}``, with
        ``"opacity"``: the opacity-weighted share, when `opacities` ``[N]`` are given."""
        inside = np.zeros(self.n_gaussians, bool)
        for node in self.at_level(1):
            inside[node.gaussians] = True
        out = {"gaussians": float(inside.mean()) if self.n_gaussians else 0.0}
        if opacities is not None:
            w = np.asarray(opacities, np.float64).reshape(-1)
            if w.shape != (self.n_gaussians,):
                raise ConfigError(f"opacities must be [{self.n_gaussians}], got shape {w.shape}")
            out["opacity"] = float(w[inside].sum() / w.sum()) if w.sum() > 0 else out["gaussians"]
        return out

    def save(self, path: str | Path) -> None:
        """``path`` is a ``.npz`` (Gaussian ids, confidences, the clustered mask) with a ``.json``
        beside it (structure)."""
        path = Path(path)
        ids = np.concatenate([n.gaussians for n in self.nodes]) if self.nodes else np.zeros(0, np.int64)
        conf = np.concatenate([n.confidence for n in self.nodes]) if self.nodes else np.zeros(0, np.float32)
        offsets = np.cumsum([0] + [len(n.gaussians) for n in self.nodes])
        np.savez_compressed(path, ids=ids.astype(np.int64), offsets=offsets.astype(np.int64),
                            confidence=conf.astype(np.float32), clustered=self.clustered)
        meta = {"format": _FORMAT, "n_gaussians": self.n_gaussians,
                "nodes": [{"id": n.id, "level": n.level, "parent": n.parent} for n in self.nodes]}
        path.with_suffix(".json").write_text(json.dumps(meta, indent=1))

    @classmethod
    def load(cls, path: str | Path) -> "SegmentTree":
        path = Path(path)
        try:
            meta = json.loads(path.with_suffix(".json").read_text())
            if meta.get("format") not in _FORMATS:
                raise RunDirError(f"{path} is not a segment tree (expected format {_FORMAT})")
            with np.load(path, allow_pickle=False) as z:
                ids, offsets = z["ids"], z["offsets"]
                conf = z["confidence"] if "confidence" in z.files else np.ones(len(ids), np.float32)
                clustered = z["clustered"] if "clustered" in z.files else None
            nodes = [
                SegmentNode(int(m["id"]), int(m["level"]), m["parent"], ids[offsets[i]:offsets[i + 1]],
                            conf[offsets[i]:offsets[i + 1]])
                for i, m in enumerate(meta["nodes"])
            ]
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise RunDirError(f"cannot read segment tree {path}: {exc}") from None
        return cls(nodes, int(meta["n_gaussians"]), clustered)


def segmentable_gaussians(
    opacities: np.ndarray,  # [N] in 0..1
    contributions: "Sequence[Contributions]",  # the training views
    min_opacity: float = 0.05,
    min_pixels: int = 1,
) -> np.ndarray:
    """``[N]`` bool: the Gaussians that enter clustering: the *heaviest* contributor of at least
    `min_pixels` pixels over the training views, with opacity >= `min_opacity`.

    A Gaussian that only ever contributes behind or beside the one a pixel shows gets a small share
    of a pixel whose label belongs to its occluder or neighbour; Adam normalises away the smallness
    of that gradient, so its feature drifts toward the wrong entity. Being what some pixel shows is
    the evidence that its feature was learnt from its own entity's masks (measured on the tiny test
    scene: of the Gaussians clustered into the wrong object, 94% were never a heaviest contributor,
    against 28% of the right ones).
    """
    opacities = np.asarray(opacities, dtype=np.float32).reshape(-1)
    N = opacities.shape[0]
    shown = np.zeros(N, dtype=np.int64)
    for c in contributions:
        top = c.ids[..., 0].reshape(-1)
        top = top[top >= 0].long().numpy()
        if top.size and top.max() >= N:
            raise ConfigError(f"contributions name Gaussian {top.max()} but the scene has {N}")
        shown += np.bincount(top, minlength=N)
    return (shown >= min_pixels) & (opacities >= min_opacity)


def segment_body(pts: np.ndarray, min_fragment: float, config: TreeConfig | None = None) -> np.ndarray:
    """``[n]`` bool: the members of a segment's *body* among its points ``[n, 3]``: the union of the
    spatially connected components that hold at least `min_fragment` of the points (all points when
    it is 0). A point links to those of its ``config.neighbours`` nearest closer than
    ``config.link_factor`` times the segment's median nearest-neighbour spacing (`TreeConfig`, default
    its defaults). What is left out are the small separate fragments
    that feature clustering absorbs from other objects (a few dozen Gaussians of a bear's arm in a
    mug segment)."""
    n = len(pts)
    if n <= 3 or min_fragment <= 0:
        return np.ones(n, bool)
    config = config or TreeConfig()

    def close(nb: np.ndarray, dist: np.ndarray) -> np.ndarray:
        return dist <= config.link_factor * float(np.median(dist[:, 0])) * (1 + 1e-9) + 1e-12

    _, label = _neighbour_components(_nearest(pts, config.neighbours), close)
    size = np.bincount(label)
    body = size[label] >= min_fragment * n
    return body if body.any() else label == np.argmax(size)


def _neighbour_components(near: tuple[np.ndarray, np.ndarray], link) -> tuple[int, np.ndarray]:
    """``(count, [n] component of each point)`` of the graph that links each point to those of its
    nearest (``near``: `_nearest` of the points) that ``link(nb [n, k], dist [n, k]) ->
    [n, k] bool`` admits."""
    from scipy.sparse import csr_matrix
    from scipy.sparse.csgraph import connected_components

    nb, dist = near
    n = nb.shape[0]
    keep = link(nb, dist).reshape(-1)
    rows = np.repeat(np.arange(n), nb.shape[1])
    graph = csr_matrix((np.ones(int(keep.sum())), (rows[keep], nb.reshape(-1)[keep])), shape=(n, n))
    return connected_components(graph, directed=False)


def _nearest(points: np.ndarray, neighbours: int) -> tuple[np.ndarray, np.ndarray]:
    """``(nb [n, k], dist [n, k])``: the `neighbours` nearest of each of ``points [n, 3]`` (n >= 2),
    without the point itself."""
    from scipy.spatial import cKDTree

    k = min(neighbours, len(points) - 1)
    dist, nb = cKDTree(points).query(points, k=k + 1)
    return nb[:, 1:], dist[:, 1:]


def as_array(x, dtype) -> np.ndarray:
    """A numpy array of `dtype` from a numpy array or a torch tensor (on any device)."""
    return np.asarray(x.detach().cpu().numpy() if hasattr(x, "detach") else x, dtype=dtype)


def _normalised(x: np.ndarray) -> np.ndarray:
    return x / np.maximum(np.linalg.norm(x, axis=1, keepdims=True), 1e-12)


def _split(x: np.ndarray, config: TreeConfig, rng: np.random.Generator, fraction: float) -> np.ndarray | None:
    """Cluster the unit rows ``x [n, d]``; ``[n]`` labels 0..C-1 (largest first) or None (no split)."""
    import hdbscan

    n = x.shape[0]
    sample = rng.choice(n, config.max_points, replace=False) if n > config.max_points else np.arange(n)
    m = sample.shape[0]
    size = _min_cluster_size(n, config, fraction)
    if m < 2 * size:
        return None
    clusterer = hdbscan.HDBSCAN(
        min_cluster_size=size, min_samples=min(config.min_samples or size, size),
        cluster_selection_epsilon=config.cluster_selection_epsilon,
        allow_single_cluster=config.allow_single_cluster, core_dist_n_jobs=1,
    )
    found = clusterer.fit(x[sample].astype(np.float64)).labels_
    clusters = np.unique(found[found >= 0])
    if clusters.shape[0] < 2:
        return None
    centroids = _normalised(np.stack([x[sample[found == c]].mean(axis=0) for c in clusters]))  # [C, d]
    labels = np.argmax(x @ centroids.T, axis=1)  # nearest cluster mean for every point ...
    kept = found >= 0
    labels[sample[kept]] = np.searchsorted(clusters, found[kept])  # ... HDBSCAN's own label where it has one
    if np.count_nonzero(np.bincount(labels, minlength=clusters.shape[0])) < 2:
        return None
    return _largest_first(labels)


def _min_cluster_size(n: int, config: TreeConfig, fraction: float) -> int:
    """HDBSCAN's minimum cluster size for a parent of `n` clustered points (of its sample when larger
    than ``max_points``)."""
    return max(config.min_cluster_size, math.ceil(fraction * min(n, config.max_points)))


def _small_parts(labels: np.ndarray, x: np.ndarray, points: np.ndarray, size: int, config: TreeConfig) -> np.ndarray:
    """``[n]`` labels with the small parts of a split as clusters of their own (module docstring).

    labels ``[n]`` 0..C-1 (HDBSCAN's clusters); x ``[n, d]`` unit features; points ``[n, 3]``; a part
    has ``config.small_part_min <= members < size`` (HDBSCAN's minimum cluster size)."""
    from scipy.sparse import csr_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    min_part, cosine = config.small_part_min, config.small_part_cosine
    n_clusters = int(labels.max()) + 1
    centroids = _normalised(np.stack([x[labels == c].mean(axis=0) for c in range(n_clusters)]))  # [C, d]
    outliers = np.flatnonzero(np.einsum("nd,nd->n", x, centroids[labels]) < cosine)
    if outliers.size < min_part:
        return labels
    spacing = float(np.median(cKDTree(points).query(points, k=2)[0][:, 1]))
    pairs = cKDTree(points[outliers]).query_pairs(config.link_factor * spacing, output_type="ndarray")  # [P, 2]
    pairs = pairs[np.einsum("pd,pd->p", x[outliers[pairs[:, 0]]], x[outliers[pairs[:, 1]]]) >= config.small_part_link]
    graph = csr_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(outliers.size,) * 2)
    _, group = connected_components(graph, directed=False)
    out, next_label = labels.copy(), n_clusters
    sizes = np.bincount(group)
    for g in np.flatnonzero((sizes >= min_part) & (sizes < size)):  # most outliers are singletons: skip them
        members = outliers[group == g]
        if (centroids @ _normalised(x[members].mean(axis=0, keepdims=True))[0]).max() >= cosine:
            continue  # its mean is near a cluster's: a blend of entities, not a part
        out[members] = next_label
        next_label += 1
    return labels if next_label == n_clusters else _largest_first(out)


def _deeper_pieces(labels: np.ndarray, x_next: np.ndarray, near: tuple[np.ndarray, np.ndarray], cosine: float,
                   share: float) -> np.ndarray:
    """``[n]`` labels with the cut-off fragments of each piece of the next level moved to the piece's
    majority cluster (module docstring). labels ``[n]`` 0..C-1; x_next ``[n, d]`` unit features of the
    next level; near: `_nearest` of the node's points."""
    C = int(labels.max()) + 1
    n_pieces, piece = _neighbour_components(
        near, lambda nb, dist: np.einsum("nd,nkd->nk", x_next, x_next[nb]) >= cosine)
    counts = np.bincount(piece * C + labels, minlength=n_pieces * C).reshape(n_pieces, C)  # [P, C] members
    majority = np.argmax(counts, axis=1)[piece]  # [n]
    move = (labels != majority) & (counts[piece, labels] < share * np.bincount(labels, minlength=C)[labels])
    if not move.any():
        return labels
    out = labels.copy()
    out[move] = majority[move]
    kept, out = np.unique(out, return_inverse=True)
    return labels if kept.shape[0] < 2 else _largest_first(out)


def _merge_mixed(labels: np.ndarray, nb: np.ndarray, mixing: float, min_size: int) -> np.ndarray | None:
    """``[n]`` labels with the clusters of at least `min_size` members that mix in space at least
    `mixing` merged, or None when one cluster is left (module docstring). labels ``[n]`` 0..C-1; nb
    ``[n, k]`` the nearest of each member in the node (`_nearest`).

    The mixing of clusters a and b: the links (each member to its nearest in the node)
    between a and b, as a share of all the links that start in a or b and end in a or b, over
    ``2 n_a n_b / (n_a + n_b)^2``, the share random labels of those sizes would give."""
    from scipy.sparse import csr_matrix
    from scipy.sparse.csgraph import connected_components

    C = int(labels.max()) + 1
    links = np.bincount((labels[:, None] * C + labels[nb]).reshape(-1), minlength=C * C).reshape(C, C)  # [C, C]
    within = np.diag(links)
    between = links + links.T  # [C, C] both directions
    n = np.bincount(labels, minlength=C).astype(np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        share = between / (within[:, None] + within[None, :] + between)
        ratio = share * (n[:, None] + n[None, :]) ** 2 / (2 * n[:, None] * n[None, :])
    big = n >= min_size
    mixed = (ratio >= mixing) & big[:, None] & big[None, :] & ~np.eye(C, dtype=bool)
    if not mixed.any():
        return labels
    count, group = connected_components(csr_matrix(mixed), directed=False)
    return None if count < 2 else _largest_first(group[labels])


def _largest_first(labels: np.ndarray) -> np.ndarray:
    """``[n]`` cluster labels renumbered 0..C-1 by decreasing cluster size (ties keep their order)."""
    counts = np.bincount(labels)
    rank = np.empty_like(counts)
    rank[np.argsort(-counts, kind="stable")] = np.arange(counts.shape[0])
    return rank[labels]


def _rejoin_strays(labels: np.ndarray, points: np.ndarray, x: np.ndarray, config: TreeConfig) -> np.ndarray:
    """``[n]`` labels with each cluster's strays (members outside its `segment_body`) moved to the
    cluster of their nearest body member among the siblings. labels ``[n]``; points ``[n, 3]``.

    With ``config.stray_typical > 0``, a stray whose cosine (on the unit features ``x [n, d]``) to its
    cluster's body mean is at least that quantile of the body members' cosines counts as body and
    stays (module docstring)."""
    from scipy.spatial import cKDTree

    typical = config.stray_typical
    body = np.zeros(labels.shape[0], dtype=bool)
    for c in range(int(labels.max()) + 1):
        idx = np.flatnonzero(labels == c)
        member = segment_body(points[idx], config.stray_fragment, config)
        if typical > 0 and not member.all():
            cos = x[idx] @ _normalised(x[idx[member]].mean(axis=0, keepdims=True))[0]
            member |= cos >= np.quantile(cos[member], typical)
        body[idx] = member
    if body.all():
        return labels
    _, nearest = cKDTree(points[body]).query(points[~body], k=1)
    out = labels.copy()
    out[~body] = labels[body][nearest]
    return _largest_first(out)


def build_tree(
    features,  # [N, L, d] identity features (numpy array or torch tensor)
    *,
    max_level: int | None = None,  # deepest level to build (the levels in use); default L
    include: np.ndarray | None = None,  # [N] bool Gaussians that enter clustering; default all
    means: np.ndarray | None = None,  # [N, 3] Gaussian centres: strays rejoin a sibling (module docstring)
    config: TreeConfig | None = None,
    quiet: bool = False,
) -> SegmentTree:
    """Top-down recursive HDBSCAN (Sec 3.2): root = all Gaussians (level 0); the children of each
    level-(k-1) node are the clusters of its Gaussians on normalised f_k (or on the first deeper
    level that splits it), until `max_level`; with `means`, each split's spatial strays rejoin a
    sibling (module docstring).

    Nodes are numbered breadth first (all level-k nodes before level k+1), children largest first.
    """
    config = config or TreeConfig()
    config.validate()
    features = as_array(features, np.float32)
    if features.ndim != 3 or features.shape[0] < 1:
        raise ConfigError(f"build_tree needs features [N, L, d] with N >= 1, got shape {features.shape}")
    N, L, _ = features.shape
    max_level = L if max_level is None else max_level
    if not 1 <= max_level <= L:
        raise ConfigError(f"max_level must be in 1..{L} (the feature field's levels), got {max_level}")
    if include is None:
        include = np.ones(N, dtype=bool)
    include = np.asarray(include, dtype=bool)
    if include.shape != (N,):
        raise ConfigError(f"include must be [{N}] bool, got shape {include.shape}")
    if means is not None:
        means = as_array(means, np.float64)
        if means.shape != (N, 3):
            raise ConfigError(f"means must be [{N}, 3] (one centre per Gaussian), got shape {means.shape}")

    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn

    rng = np.random.default_rng(config.seed)
    nodes = [SegmentNode(0, 0, None, np.arange(N, dtype=np.int64))]
    split_on: dict[int, int] = {}  # node -> the feature level its split was found on
    frontier = [(0, np.flatnonzero(include).astype(np.int64))]  # (node to split, its clustered Gaussians)
    progress = Progress(TextColumn("tree level {task.fields[level]}"), BarColumn(), MofNCompleteColumn(),
                        console=Console(stderr=True), disable=quiet)
    with progress:
        for level in range(1, max_level + 1):
            if not frontier:
                break
            task = progress.add_task("tree", total=len(frontier), level=level)
            following = []
            for node, members in frontier:
                fraction = config.root_cluster_fraction if node == 0 else config.min_cluster_fraction
                x = _normalised(features[members, level - 1])
                labels = _split(x, config, rng, fraction) if members.size else None
                mixing = level > nodes[node].level + 1 and config.carried_mixing > 0  # a late split, checked
                deeper = level < max_level and config.deeper_share > 0
                near = _nearest(means[members], config.neighbours) if labels is not None and means is not None and (mixing or deeper) else None
                if near is not None and mixing:
                    labels = _merge_mixed(labels, near[0], config.carried_mixing, config.mixing_min_size)
                if labels is not None and means is not None and config.small_part_min > 0:
                    labels = _small_parts(labels, x, means[members], _min_cluster_size(members.size, config, fraction),
                                          config)
                if labels is not None and near is not None and deeper:  # the node's neighbours, found once
                    labels = _deeper_pieces(labels, _normalised(features[members, level]), near,
                                            config.deeper_cosine, config.deeper_share)
                if labels is not None and means is not None and config.stray_fragment > 0:
                    labels = _rejoin_strays(labels, means[members], x, config)
                if labels is not None:
                    split_on[node] = level
                    child_level = nodes[node].level + 1
                    if node and config.carry_lift is not None:
                        child_level = max(child_level, level - config.carry_lift)
                    for c in range(int(labels.max()) + 1):
                        child = members[labels == c]
                        nodes.append(SegmentNode(len(nodes), child_level, node, child))
                        following.append((len(nodes) - 1, child))
                elif config.carry_unsplit and members.size and level < max_level:
                    following.append((node, members))  # tried again on f_{level+1}
                progress.advance(task)
            frontier = following
    if config.assign_rest and means is not None and not include.all():
        nodes = assign_rest(nodes, split_on, features, means, ~include, config.neighbours)
    return SegmentTree(_breadth_first(nodes), N, include)


def _breadth_first(nodes: list[SegmentNode]) -> list[SegmentNode]:
    """The nodes renumbered by (level, creation order): a node split on a deeper feature level than
    its own level + 1 is created after nodes of deeper levels."""
    order = sorted(range(len(nodes)), key=lambda i: (nodes[i].level, i))
    new_id = {old: new for new, old in enumerate(order)}
    return [SegmentNode(new_id[i], nodes[i].level, None if nodes[i].parent is None else new_id[nodes[i].parent],
                        nodes[i].gaussians, nodes[i].confidence) for i in order]


def assign_rest(nodes: list[SegmentNode], split_on: dict[int, int], features: np.ndarray, means: np.ndarray,
                rest: np.ndarray, neighbours: int = 8) -> list[SegmentNode]:
    """`nodes` (parents before children) with every Gaussian of ``rest [N] bool`` (those left out of
    clustering) assigned down the tree, each with a confidence (module docstring, "every Gaussian").

    split_on: node index -> the feature level (1-based) its children were split on; features
    ``[N, L, d]``; means ``[N, 3]``. A node's clustered members are those it holds on entry.

    At each split node, a Gaussian of the rest votes among the children with its `neighbours`
    nearest clustered members of the node in 3D, each neighbour's vote weighted by the cosine (floored
    at 0) of its f_s with the Gaussian's, s the level the split was found on (equal weights when no
    neighbour agrees). It joins the child of the largest vote share; the step's confidence is the margin
    of that share over the next one, times ``min(1, d_typ / d)``, d its distance to the nearest
    clustered member and d_typ the node's median nearest-neighbour spacing (so a Gaussian far from
    every clustered one is placed, but with low confidence). Its confidence at a node is the product of
    its steps' from the root. It then descends from that child in the same way, and stays in the
    deepest node it reaches.
    """
    from scipy.spatial import cKDTree

    children: dict[int, list[int]] = {}
    for node in nodes[1:]:
        children.setdefault(node.parent, []).append(node.id)
    pending = {0: (np.flatnonzero(rest).astype(np.int64), np.ones(int(rest.sum()), np.float32))}
    out = list(nodes)
    for node in nodes:
        ids, conf = pending.pop(node.id, (np.zeros(0, np.int64), np.zeros(0, np.float32)))
        if node.id and ids.size:
            order = np.argsort(np.concatenate([node.gaussians, ids]), kind="stable")
            out[node.id] = SegmentNode(node.id, node.level, node.parent,
                                       np.concatenate([node.gaussians, ids])[order],
                                       np.concatenate([node.confidence, conf])[order])
        kids = children.get(node.id, [])
        if not ids.size or not kids:
            continue
        member = np.concatenate([nodes[c].gaussians for c in kids])  # the node's clustered Gaussians
        label = np.repeat(np.arange(len(kids)), [len(nodes[c].gaussians) for c in kids])
        space = cKDTree(means[member])
        k = min(neighbours, len(member))
        dist, nb = space.query(means[ids], k=k)
        dist, nb = dist.reshape(len(ids), k), nb.reshape(len(ids), k)
        level = split_on[node.id] - 1
        f_rest = _normalised(features[ids, level])
        f_near = _normalised(features[member[nb.reshape(-1)], level]).reshape(len(ids), k, -1)
        weight = np.maximum(np.einsum("rd,rkd->rk", f_rest, f_near), 0.0)
        weight[weight.sum(1) == 0] = 1.0
        votes = np.zeros((len(ids), len(kids)))
        np.add.at(votes, (np.repeat(np.arange(len(ids)), k), label[nb].reshape(-1)), weight.reshape(-1))
        votes /= votes.sum(1, keepdims=True)
        best = np.argmax(votes, axis=1)
        ranked = np.sort(votes, axis=1)
        margin = ranked[:, -1] - (ranked[:, -2] if len(kids) > 1 else 0.0)
        spacing = float(np.median(space.query(means[member], k=2)[0][:, 1])) if len(member) > 1 else 0.0
        near = np.minimum(1.0, spacing / np.maximum(dist[:, 0], 1e-12)) if spacing > 0 else np.ones(len(ids))
        step = (margin * near).astype(np.float32)
        for c, kid in enumerate(kids):
            pick = best == c
            pending[kid] = (ids[pick], conf[pick] * step[pick])
    return out
