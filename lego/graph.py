"""From the segment tree to the level-wise language scene graph (Sec 3.3, Supp A.3).

Every non-root node of the `SegmentTree` becomes a `lego_graph.model` node (same id, same level;
level-1 nodes have no parent, the root being the whole scene) with its geometry from the Gaussian
means, its Gaussian membership, its optimal views and its embedding E_c (keyed by the encoder's
model id) from `lego.language.grounding`. Edges:

- **E_hier**: parent -> child, from the tree (derived by `SceneGraph` from the parents).
- **E_adj**: two nodes whose bounding spheres intersect, ``|c_i - c_j| <= r_i + r_j``, that are
  not ancestor and descendant. Computed across levels by default: Supp A.3 removes the E_adj that
  parent-child pairs "inherently trigger", which only happens when adjacency is tested between
  levels; "independent nodes" of Sec 3.3 are then the pairs without a hierarchical relation. We drop
  every ancestor-descendant pair (not only parent-child), since a grandparent always intersects its
  grandchild just as trivially. ``adjacency="same-level"`` keeps only pairs of one level.
  Found with a KD-tree: node i queries the ball of radius 2 r_i around its centroid, which holds
  every intersecting j with r_j <= r_i; the larger node of each intersecting pair finds it.
  *Deviation* — **a margin** (``sphere_margin``, default 0.2): the test grows both radii by that
  share, ``|c_i - c_j| <= 1.2 (r_i + r_j)``; the stored radii are the spheres themselves. The
  spheres enclose only the segment's clustered Gaussians (the surface some view shows, without stray
  fragments), so two objects standing a few centimetres apart, what a person calls "beside", have
  spheres that miss by a few per cent of their radii (a plush bear and a teapot 10 cm apart: by
  1.5 cm). ``sphere_margin=0`` is the paper's rule.

Memberships: every node holds all its Gaussians, those the tree clustered (confidence 1) and those
`lego.segment.assign_rest` placed after it, each with its confidence (``member_confidence``); the
graph's ``n_gaussians`` attribute is the field's size and ``coverage`` the share of the Gaussians in a
level-1 node (``gaussians``), opacity-weighted (``opacity``).

Geometry (the paper says "bounding spheres" and nothing more): computed from the clustered members
only (what some view shows), the sphere encloses the segment's
*body* (`lego.segment.segment_body`: its member Gaussians minus the small spatially separate
fragments, those holding less than ``min_fragment``, default 0.05, of the members); centroid = mean
of the body's means, radius = the largest distance of a body member to it (the enclosing sphere),
bbox = min/max over the body. ``min_fragment=0`` encloses every member.

**Directed relations** (beyond the paper's two edge kinds; `relation_edges`): each E_adj pair gets at
most one typed ``rel`` edge, from the two nodes' bounding boxes in the frame of the scene's up
direction (`up_direction`: the mean of the cameras' up vectors, or given; a box's extent along an
axis is that of its eight corners, so a box tilted against the up direction is read a little
larger). With h the heights along up, the footprints the boxes' projections on the ground plane
and every threshold a share of the objects' own sizes (never a length of one scene):

- ``a inside b``: at least ``REL_INSIDE`` (0.8) of a's box lies in b's, and a's box is smaller;
- ``a on b``: the footprints overlap by at least ``REL_FOOTPRINT`` (0.5) of the smaller one, a's
  centre is higher, and the gap between a's bottom and b's top is at most ``REL_CONTACT`` (0.25) of
  the smaller height (either sign: a noisy bottom may sink a little into b);
- ``a above b``: the same footprints, a's bottom higher than b's top by more than that;
- ``a beside b`` (stored once, a < b): none of those, footprints overlapping by less than
  ``REL_FOOTPRINT`` and heights by at least ``REL_BESIDE`` (0.5) of the smaller height (they stand
  side by side). "near" is E_adj itself.

The first rule that holds wins (inside, on, above, beside). ``up=None`` computes none (the paper's
graph); the up vector and its source go into the graph attributes (``relations``). ``docs/query.md``
says how queries follow them.

Optional zero-shot labels: with a vocabulary, each embedded node gets the vocabulary entry of
highest cosine with E_c as ``label`` and that cosine as ``score``.

``docs/graph.md`` explains these choices with their figures; ``docs/deviations.md`` gives each
deviation's figure.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Sequence

import numpy as np

from lego.config import ADJACENCY_MODES, TreeConfig
from lego.errors import ConfigError, RunDirError
from lego.language.grounding import Grounding
from lego.segment import SegmentTree, as_array, segment_body
from lego_graph.model import NodeTable, SceneGraph

__all__ = ["REL_INSIDE", "REL_FOOTPRINT", "REL_CONTACT", "REL_BESIDE", "node_geometry",
           "adjacency_pairs", "up_direction", "relation_edges", "load_vocabulary", "label_nodes", "build_graph"]

REL_INSIDE = 0.8  # share of the smaller box inside the larger one
REL_FOOTPRINT = 0.5  # share of the smaller footprint covered by the other for on / above
REL_CONTACT = 0.25  # on: bottom-to-top gap, as a share of the smaller height
REL_BESIDE = 0.5  # beside: shared height, as a share of the smaller height


def node_geometry(means: np.ndarray, members: Sequence[np.ndarray], min_fragment: float = 0.05,
                  body: TreeConfig | None = None):
    """Per node: ``(centroid [n, 3], radius [n], bbox_min [n, 3], bbox_max [n, 3])`` float64 of the
    sphere enclosing the node's body (`segment_body`, linked as the tree's `body` settings say).

    means: ``[N, 3]`` Gaussian centres; members[i]: the Gaussian ids of node i (non-empty).
    """
    if not 0 <= min_fragment < 1:
        raise ConfigError(f"min_fragment must be in [0, 1), got {min_fragment}")
    n = len(members)
    centroid, bmin, bmax = np.zeros((n, 3)), np.zeros((n, 3)), np.zeros((n, 3))
    radius = np.zeros(n)
    for i, ids in enumerate(members):
        pts = means[ids].astype(np.float64)
        if not len(pts):
            raise RunDirError(f"segment {i} has no Gaussians: a segment tree node must hold at least one")
        pts = pts[segment_body(pts, min_fragment, body)]
        centroid[i] = pts.mean(0)
        radius[i] = np.linalg.norm(pts - centroid[i], axis=1).max()
        bmin[i], bmax[i] = pts.min(0), pts.max(0)
    return centroid, radius, bmin, bmax


def _ancestor_table(parent_row: np.ndarray, level: np.ndarray) -> np.ndarray:
    """``[n, L + 1]`` int64: the row of each node's ancestor (or itself) at each level, -1 = none."""
    n, depth = len(level), int(level.max(initial=0))
    anc = np.full((n, depth + 1), -1, np.int64)
    cur = np.arange(n)
    while (cur >= 0).any():
        live = cur >= 0
        anc[np.flatnonzero(live), level[cur[live]]] = cur[live]
        cur = np.where(live, parent_row[np.maximum(cur, 0)], -1)
    return anc


def adjacency_pairs(centroid: np.ndarray, radius: np.ndarray, level: np.ndarray, parent_row: np.ndarray,
                    adjacency: str = "all-levels") -> np.ndarray:
    """E_adj as ``[E, 2]`` int64 row pairs (i < j), sorted: bounding spheres intersect, not ancestor and
    descendant (Supp A.3), and of one level when ``adjacency == "same-level"``.

    centroid ``[n, 3]``, radius ``[n]``, level ``[n]``, parent_row ``[n]`` (row of the parent, -1 = none).
    """
    if adjacency not in ADJACENCY_MODES:
        raise ConfigError(f"adjacency must be one of {ADJACENCY_MODES}, got {adjacency!r}")
    n = len(radius)
    if n < 2:
        return np.zeros((0, 2), np.int64)
    from scipy.spatial import cKDTree

    found = cKDTree(centroid).query_ball_point(centroid, 2.0 * radius)
    lengths = np.fromiter((len(f) for f in found), np.int64, n)
    i = np.repeat(np.arange(n), lengths)
    j = np.fromiter((x for f in found for x in f), np.int64, int(lengths.sum()))
    keep = (i != j) & (np.linalg.norm(centroid[i] - centroid[j], axis=1) <= radius[i] + radius[j])
    if adjacency == "same-level":
        keep &= level[i] == level[j]
    pairs = np.unique(np.sort(np.stack([i[keep], j[keep]], 1), axis=1), axis=0).reshape(-1, 2)
    anc = _ancestor_table(parent_row, level)
    a, b = pairs[:, 0], pairs[:, 1]
    shallow, deep = np.where(level[a] <= level[b], a, b), np.where(level[a] <= level[b], b, a)
    related = anc[deep, level[shallow]] == shallow
    return pairs[~related]


def up_direction(viewmats: np.ndarray) -> tuple[np.ndarray, float]:
    """``(up [3] unit, agreement)``: the mean of the cameras' up vectors and its length (1 = all
    cameras upright alike). viewmats ``[V, 4, 4]`` world-to-camera, OpenCV convention: a camera's up
    is its -y axis, row 1 of the rotation negated."""
    ups = -np.asarray(viewmats, np.float64)[:, 1, :3]  # [V, 3]
    mean = ups.mean(0)
    norm = float(np.linalg.norm(mean))
    if not np.isfinite(norm) or norm < 1e-6:
        raise ConfigError("the cameras' up vectors cancel out, so the scene has no up direction: give one (up=...)")
    return mean / norm, norm


def _frame_boxes(bmin: np.ndarray, bmax: np.ndarray, up: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(lo [n, 3], hi [n, 3])``: the boxes in a frame (x, y horizontal, z = up) from their corners."""
    u = up / np.linalg.norm(up)
    a = np.eye(3)[int(np.argmin(np.abs(u)))]
    e1 = np.cross(u, a)
    e1 /= np.linalg.norm(e1)
    frame = np.stack([e1, np.cross(u, e1), u])  # [3, 3] rows
    corners = np.stack([np.where(np.array([(k >> d) & 1 for d in range(3)], bool), bmax, bmin)
                        for k in range(8)], 1)  # [n, 8, 3]
    proj = corners @ frame.T
    return proj.min(1), proj.max(1)


def relation_edges(bmin: np.ndarray, bmax: np.ndarray, pairs: np.ndarray,
                   up: np.ndarray) -> tuple[np.ndarray, list[str]]:
    """Typed rel edges among the candidate `pairs` (module docstring): ``(rows [E, 2] (src, dst),
    types [E])``. bmin, bmax ``[n, 3]`` the nodes' boxes; pairs ``[P, 2]`` rows (E_adj); up ``[3]``."""
    pairs = np.asarray(pairs, np.int64).reshape(-1, 2)
    if not len(pairs):
        return np.zeros((0, 2), np.int64), []
    lo, hi = _frame_boxes(np.asarray(bmin, np.float64), np.asarray(bmax, np.float64), np.asarray(up, np.float64))
    size = np.maximum(hi - lo, 1e-12 * max(float(np.abs(hi).max()), 1.0))
    a, b = pairs[:, 0], pairs[:, 1]
    inter = np.clip(np.minimum(hi[a], hi[b]) - np.maximum(lo[a], lo[b]), 0, None)  # [P, 3]
    area, height = size[:, 0] * size[:, 1], size[:, 2]
    vol = area * height
    footprint = inter[:, 0] * inter[:, 1] / np.minimum(area[a], area[b])
    shared_height = inter[:, 2] / np.minimum(height[a], height[b])
    contact = REL_CONTACT * np.minimum(height[a], height[b])
    stacked = footprint >= REL_FOOTPRINT
    centre = (lo[:, 2] + hi[:, 2]) / 2
    out_rows: list[np.ndarray] = []
    types: list[str] = []
    taken = np.zeros(len(pairs), bool)

    def emit(mask: np.ndarray, src: np.ndarray, dst: np.ndarray, name: str) -> None:
        mask = mask & ~taken
        taken[mask] = True
        out_rows.append(np.stack([src[mask], dst[mask]], 1))
        types.extend([name] * int(mask.sum()))

    shared = inter.prod(1)
    for x, y in ((a, b), (b, a)):
        emit((shared / vol[x] >= REL_INSIDE) & (vol[x] < vol[y]), x, y, "inside")
    for x, y in ((a, b), (b, a)):
        gap = lo[x, 2] - hi[y, 2]
        emit(stacked & (centre[x] > centre[y]) & (np.abs(gap) <= contact), x, y, "on")
    for x, y in ((a, b), (b, a)):
        emit(stacked & (lo[x, 2] - hi[y, 2] > contact), x, y, "above")
    emit(~stacked & (shared_height >= REL_BESIDE), np.minimum(a, b), np.maximum(a, b), "beside")
    return np.concatenate(out_rows).astype(np.int64), types


def load_vocabulary(vocabulary: str | Path | Sequence[str]) -> list[str]:
    """Labels from a list, or from a text file with one label a line ('#' comments, blanks skipped).
    Duplicates are dropped, order kept."""
    if isinstance(vocabulary, (str, Path)):
        path = Path(vocabulary)
        try:
            lines = path.read_text(encoding="utf-8").splitlines()
        except OSError as exc:
            raise ConfigError(f"cannot read vocabulary file {path}: {exc.strerror or exc}") from None
        items = [ln.strip() for ln in lines if ln.strip() and not ln.strip().startswith("#")]
        where = str(path)
    else:
        items = [str(x).strip() for x in vocabulary if str(x).strip()]
        where = "the vocabulary list"
    if not items:
        raise ConfigError(f"{where} holds no labels")
    return list(dict.fromkeys(items))


def label_nodes(embeddings: np.ndarray, vocabulary: Sequence[str], encoder, prompt: str = "{}"):
    """Zero-shot labels: ``(labels [m] list[str], scores [m] float64 cosines)`` for unit rows
    ``embeddings [m, d]``. encoder: a trainer `Encoder` (``encode_texts``) or a lego_graph text
    encoder (``encode``) of the same space; each label is embedded as ``prompt.format(label)``."""
    if "{}" not in prompt:
        raise ConfigError(f"the label prompt must contain '{{}}' where the label goes, got {prompt!r}")
    texts = [prompt.format(v) for v in vocabulary]
    encode = getattr(encoder, "encode_texts", None) or encoder.encode
    text = np.asarray(encode(texts), np.float32)
    if text.shape != (len(texts), embeddings.shape[1]):
        raise ConfigError(f"the text encoder gave {list(text.shape)} for {len(texts)} labels; "
                          f"node embeddings have {embeddings.shape[1]} dimensions")
    sims = embeddings @ text.T  # [m, n_labels]
    best = sims.argmax(1) if len(vocabulary) else np.zeros(0, np.int64)
    return [vocabulary[b] for b in best], sims[np.arange(len(best)), best].astype(np.float64)


def build_graph(tree: SegmentTree, means: np.ndarray, grounding: Grounding | None = None, *,
                opacities: np.ndarray | None = None, view_names: Sequence[str] | None = None, min_fragment: float = 0.05,
                adjacency: str = "all-levels", sphere_margin: float = 0.2,
                vocabulary: str | Path | Sequence[str] | None = None, encoder=None, prompt: str = "{}",
                attrs: dict[str, Any] | None = None, body: TreeConfig | None = None,
                up: Sequence[float] | None = None, up_source: str = "given") -> SceneGraph:
    """The scene graph of `tree` (Sec 3.3, Supp A.3). See the module docstring for the rules.

    means: ``[N, 3]`` Gaussian centres (``Gaussians.means``); grounding: embeddings and optimal views
    (nodes it did not embed have no embedding); opacities: ``[N]``, for the opacity-weighted coverage
    in the graph's ``coverage`` attribute; view_names: image name per view, for `ViewRef.name`;
    vocabulary + encoder: zero-shot labels (the encoder must be the grounding's model); body: the
    `TreeConfig` whose ``link_factor`` and ``neighbours`` find a segment's body (default its defaults);
    up: the scene's up direction ``[3]`` for the rel edges (None: none), `up_source` how it was found.
    """
    if not 0 <= sphere_margin <= 1:
        raise ConfigError(f"sphere_margin must be in 0..1 (a share of the radius), got {sphere_margin}")
    means = as_array(means, np.float64)
    if means.ndim != 2 or means.shape[1] != 3 or len(means) != tree.n_gaussians:
        raise ConfigError(f"means must be [{tree.n_gaussians}, 3] (one per Gaussian of the tree), got {list(means.shape)}")
    nodes = tree.nodes[1:]
    n = len(nodes)
    ids = np.array([x.id for x in nodes], np.int64)
    level = np.array([x.level for x in nodes], np.int64)
    parent = np.array([-1 if x.parent == 0 else x.parent for x in nodes], np.int64)
    clustered = tree.clustered
    centroid, radius, bmin, bmax = node_geometry(means, [x.gaussians[clustered[x.gaussians]] for x in nodes],
                                                 min_fragment, body)
    parent_row = np.where(parent >= 0, parent - 1, -1)  # tree ids are rows + 1 here (root left out)
    adj_rows = adjacency_pairs(centroid, radius * (1 + sphere_margin), level, parent_row, adjacency)
    adj = ids[adj_rows]
    rel = None
    if up is not None:
        up = np.asarray(up, np.float64).reshape(-1)
        if up.shape != (3,) or not np.isfinite(up).all() or np.linalg.norm(up) == 0:
            raise ConfigError(f"the up direction must be 3 finite numbers, not all zero, got {up.tolist()}")
        rel_rows, rel_types = relation_edges(bmin, bmax, adj_rows, up)
        rel = (ids[rel_rows], rel_types)

    if grounding is not None and len(grounding.node_ids) and not (
            (grounding.node_ids >= 1) & (grounding.node_ids <= n)).all():
        raise ConfigError(f"the grounding names nodes outside this tree's 1..{n}: was it made for another tree?")
    views = grounding.views if grounding is not None else {}
    choices = [views.get(int(i), ()) for i in ids]
    flat = [c for cs in choices for c in cs]
    if view_names is not None and flat and max(c.view for c in flat) >= len(view_names):
        raise ConfigError(f"view {max(c.view for c in flat)} is grounded but only {len(view_names)} view names are given")
    node_attrs = [{"views": [{"view": c.view, "mask": c.mask, "box": list(c.box), "visibility": c.visibility,
                              "coverage": c.coverage, "iou": c.iou} for c in cs]} if cs else {} for cs in choices]
    embeddings, labels, scores = {}, [None] * n, np.full(n, np.nan)
    if grounding is not None and len(grounding.node_ids):
        embeddings[grounding.model_id] = (grounding.node_ids.copy(), grounding.embeddings.copy())
    if vocabulary is not None:
        if encoder is None or grounding is None:
            raise ConfigError("labels from a vocabulary need the grounding and its encoder")
        if encoder.model_id != grounding.model_id:
            raise ConfigError(f"the label encoder is {encoder.model_id!r} but nodes are embedded with {grounding.model_id!r}")
        if len(grounding.node_ids):
            names, best = label_nodes(grounding.embeddings, load_vocabulary(vocabulary), encoder, prompt)
            rows = grounding.node_ids - 1
            for r, name in zip(rows, names):
                labels[r] = name
            scores[rows] = best
    members = [x.gaussians.astype(np.uint32) for x in nodes]
    table = NodeTable(
        ids=ids, level=level, parent=parent, centroid=centroid, radius=radius, bbox_min=bmin, bbox_max=bmax,
        n_gaussians=np.array([len(m) for m in members], np.int64),
        member_offsets=np.concatenate([[0], np.cumsum([len(m) for m in members])]).astype(np.int64),
        members=np.concatenate(members) if n else np.zeros(0, np.uint32),
        member_confidence=np.concatenate([x.confidence for x in nodes]).astype(np.float32) if n else None,
        embeddings=embeddings,
        view_offsets=np.concatenate([[0], np.cumsum([len(cs) for cs in choices])]).astype(np.int64),
        view_ids=np.array([c.view for c in flat], np.int64),
        view_scores=np.array([c.score for c in flat], np.float64),
        view_names=[view_names[c.view] if view_names is not None else "" for c in flat],
        label=labels, caption=[None] * n, score=scores, attrs=node_attrs,
    )
    if opacities is not None:
        opacities = as_array(opacities, np.float64).reshape(-1)
    graph_attrs = {"min_fragment": min_fragment, "adjacency": adjacency, "sphere_margin": sphere_margin,
                   "n_gaussians": tree.n_gaussians, "coverage": tree.coverage(opacities), **(attrs or {})}
    if rel is not None:
        graph_attrs["relations"] = {"up": [round(float(x), 6) for x in up / np.linalg.norm(up)], "up_source": up_source}
    return SceneGraph.from_table(table, adj, attrs=graph_attrs, rel=rel)
