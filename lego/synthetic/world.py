"""The synthetic world generator: procedural scenes of Gaussian objects with a known part tree.

`generate(preset, seed)` lays objects from the template library (`lego.synthetic.templates`) out on
tables and on the floor, samples every part into flat Gaussians (`lego.synthetic.primitives`),
colours them (material pattern times a fixed, baked Lambertian shading, stored as degree-0 SH, so
renders are view independent), and records the ground truth: the node tree (root = the scene,
depth 1 = objects, deeper = parts), the leaf node of every Gaussian, and relation triples between
node ids:

- ``(part, "part_of", parent)`` for every node below an object;
- ``(object, "on", support)`` where an object stands on a table, a box or a chair;
- ``(a, "next_to", b)`` (a < b, listed once, symmetric) where two objects on the same support come
  closer than ``max(NEXT_TO_MIN_GAP, NEXT_TO_SHARE * (r_a + r_b))`` between their nearest surface
  points, r the footprint radii (so the gap that counts grows with the objects: centimetres between
  a mug and a pitcher, decimetres between a chair and a table).

Everything is a pure function of (preset, seed, overrides): one `numpy` generator per object is
spawned from the seed, so the scene is reproducible bit for bit. Presets:

- ``tabletop`` (the default, CI-sized): one table with 9 objects on it (two flowerpots of
  different sizes, a pitcher, two mugs of which one stands on a cardboard box, a rolling pin, a
  plush bear, a lamp or a teapot), ~27k Gaussians, 38-39 views at 128 px.
- ``room``: a 6 x 5 m room with three tables (each with a tabletop group), two chairs beside each, a
  bicycle, a floor lamp, a bear on a chair, a box on the floor; ~60k Gaussians, ~55 views at 160 px.
- ``tiny``: a small table with a flowerpot, a pitcher and a mug, for tests (~3k Gaussians,
  14 views at 48 px).

There is no floor or wall: the background is a flat colour and ground-truth id -1.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np
import torch

from lego.errors import ConfigError
from lego.scene.cameras import Cameras
from lego.scene.gaussians import Gaussians, rgb_to_sh_dc
from lego.synthetic.groundtruth import GroundTruth, GTNode, ancestor_table
from lego.synthetic.primitives import NORMAL_SCALE, TANGENT_SCALE, Surfels, pose
from lego.synthetic.templates import TEMPLATES, Part, build_object, sample_part

__all__ = ["Preset", "PRESETS", "Placement", "World", "generate", "LIGHT_DIR"]

LIGHT_DIR = np.array([0.35, -0.45, 0.82]) / np.linalg.norm([0.35, -0.45, 0.82])  # baked key light
AMBIENT = 0.55  # shading = AMBIENT + (1 - AMBIENT) * |n . LIGHT_DIR|
OPACITY = 0.97
NEXT_TO_MIN_GAP = 0.05  # metres
NEXT_TO_SHARE = 0.6  # of the sum of the two footprint radii


@dataclass(frozen=True)
class Placement:
    """One object of a layout: template, scale and pose in the world, and what it stands on."""

    template: str
    size: float
    position: tuple[float, float, float]  # world position of the object frame's origin (its base)
    yaw: float  # radians about +z
    support: int | None  # index of the supporting placement, None for the floor


@dataclass(frozen=True)
class Preset:
    """Settings of a scene family; `generate` accepts overrides of `resolution` and `budget_scale`."""

    name: str
    resolution: int  # image width = height, pixels
    budget_scale: float  # multiplies every template's Gaussian budget
    fov_deg: float  # horizontal field of view of every camera
    rings: tuple[tuple[float, float, int], ...]  # (distance / fit distance, elevation deg, views) per ring
    closeup_fill: float  # close-ups: the object's bounding radius / half the image width
    detail_fill: float  # detail views (objects with >= 3 levels): the same for their deepest part
    closeup_skip: tuple[str, ...] = ()  # templates without a close-up (furniture in a room)
    background: tuple[float, float, float] = (0.80, 0.82, 0.86)
    description: str = ""


PRESETS: dict[str, Preset] = {
    p.name: p
    for p in (
        Preset("tabletop", 128, 1.0, 55.0, ((1.15, 32.0, 7), (0.8, 48.0, 7), (0.5, 62.0, 7)), 0.85, 0.9,
               description="one table with 8-9 objects (CI-sized)"),
        Preset("room", 160, 0.75, 60.0, ((1.05, 35.0, 7), (0.7, 45.0, 7), (0.42, 55.0, 7)), 0.85, 0.9,
               closeup_skip=("chair", "table"),
               description="a room: three tables with tabletop groups, chairs, a bicycle, a floor lamp"),
        Preset("tiny", 48, 0.25, 55.0, ((1.1, 35.0, 3), (0.7, 50.0, 3), (0.45, 62.0, 2)), 0.85, 0.9,
               description="a small table with three objects (tests)"),
    )
}


@dataclass
class World:
    """A generated scene: Gaussians, the ground truth and the cameras (not yet rendered)."""

    preset: Preset
    seed: int
    gaussians: Gaussians  # [N]
    leaf: np.ndarray  # [N] int64 leaf node id of every Gaussian
    truth: GroundTruth  # nodes, relations, per-Gaussian ids (no view maps until rendered)
    cameras: Cameras  # [V]
    camera_kinds: list[str] = field(default_factory=list)  # [V] "far" | "mid" | "near" | "close-up" | "detail"


# -- layouts ---------------------------------------------------------------------------------------
def _footprint(part: Part, size_rng: np.random.Generator) -> np.ndarray:
    """Coarse surface points of an object in its own frame (layout and supports only)."""
    pts = [s.points for _, s in sample_part(part, 0.02, size_rng, min_samples=4)]
    return np.concatenate(pts)


def _obb(points_xy: np.ndarray, position, yaw: float) -> np.ndarray:
    """Corners ``[4, 2]`` of the object's axis-aligned local xy box, rotated and moved."""
    lo, hi = points_xy.min(0), points_xy.max(0)
    c = np.array([[lo[0], lo[1]], [hi[0], lo[1]], [hi[0], hi[1]], [lo[0], hi[1]]])
    R = np.array([[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]])
    return c @ R.T + np.asarray(position[:2])


def _overlap(a: np.ndarray, b: np.ndarray, gap: float) -> bool:
    """Whether two convex quads ``[4, 2]`` come closer than `gap` (separating axis test)."""
    for quad in (a, b):
        for i in range(4):
            e = quad[(i + 1) % 4] - quad[i]
            axis = np.array([-e[1], e[0]]) / (np.linalg.norm(e) + 1e-12)
            pa, pb = a @ axis, b @ axis
            if pa.max() + gap < pb.min() or pb.max() + gap < pa.min():
                return False
    return True


class _Layout:
    """Rejection-sampling placement of objects on rectangular supports without overlaps."""

    def __init__(self, rng: np.random.Generator, seed: int):
        self.rng, self.seed = rng, seed
        self.items: list[Placement] = []
        self.parts: list[Part] = []
        self.points: list[np.ndarray] = []  # coarse local points per item
        self.quads: dict[int | None, list[np.ndarray]] = {}  # support -> placed footprints

    def _object_rng(self, index: int) -> np.random.Generator:
        return np.random.default_rng(np.random.SeedSequence([self.seed, 1000 + index]))

    def add(self, template: str, size: float, region, support: int | None, yaw: float | None = None,
            gap: float = 0.02, z: float | None = None, tries: int = 400, **build) -> int | None:
        """Place `template` in `region` = (xmin, ymin, xmax, ymax) on `support`; None if it does not fit.
        `build` goes to the template (e.g. a table's ``top_size``)."""
        index = len(self.items)
        part = build_object(template, self._object_rng(index), size, **build)
        pts = _footprint(part, np.random.default_rng(0))
        if z is None:
            z = 0.0 if support is None else self.top_height(support)
        x0, y0, x1, y1 = region
        for _ in range(tries):
            th = float(self.rng.uniform(0, 2 * math.pi)) if yaw is None else yaw
            quad0 = _obb(pts[:, :2], (0.0, 0.0), th)
            lo, hi = quad0.min(0), quad0.max(0)
            if hi[0] - lo[0] > x1 - x0 or hi[1] - lo[1] > y1 - y0:
                continue
            px = float(self.rng.uniform(x0 - lo[0], x1 - hi[0]))
            py = float(self.rng.uniform(y0 - lo[1], y1 - hi[1]))
            quad = quad0 + [px, py]
            if any(_overlap(quad, q, gap) for q in self.quads.get(support, [])):
                continue
            self.quads.setdefault(support, []).append(quad)
            self.items.append(Placement(template, size, (px, py, z), th, support))
            self.parts.append(part)
            self.points.append(pts)
            return index
        return None

    def top_height(self, index: int) -> float:
        """World height of the top surface of placed item `index` (what stands on it stands there)."""
        p = self.items[index]
        return p.position[2] + float(self.points[index][:, 2].max())

    def centre_region(self, index: int) -> tuple[float, float, float, float]:
        """A square around the centre of item `index` (where a mug stands on a box), any yaw."""
        p = self.items[index]
        pts = self.points[index][:, :2]
        r = 0.25 * float(np.linalg.norm(pts.max(0) - pts.min(0)))
        return (p.position[0] - r, p.position[1] - r, p.position[0] + r, p.position[1] + r)

    def top_region(self, index: int, margin: float = 0.03) -> tuple[float, float, float, float]:
        """The world xy rectangle of a table-like item's top (its axis-aligned local box, yaw 0 only)."""
        p = self.items[index]
        if abs(p.yaw) > 1e-9:
            raise ConfigError("supports with a top region must be placed with yaw 0")
        lo, hi = self.points[index][:, :2].min(0), self.points[index][:, :2].max(0)
        return (p.position[0] + lo[0] + margin, p.position[1] + lo[1] + margin,
                p.position[0] + hi[0] - margin, p.position[1] + hi[1] - margin)


def _tabletop_group(lay: _Layout, table: int, rng: np.random.Generator, items: list[tuple[str, float]]) -> None:
    region = lay.top_region(table)
    placed_box = None
    for name, size in sorted(items, key=lambda it: -TEMPLATES[it[0]].budget * it[1]):
        idx = lay.add(name, size * float(rng.uniform(0.92, 1.08)), region, table)
        if name == "cardboard box" and idx is not None:
            placed_box = idx
    if placed_box is not None:  # a mug on the box
        lay.add("mug", float(rng.uniform(0.85, 1.0)), lay.centre_region(placed_box), placed_box)


def _layout_tabletop(rng: np.random.Generator, seed: int) -> _Layout:
    lay = _Layout(rng, seed)
    table = lay.add("table", 1.0, (-2, -2, 2, 2), None, yaw=0.0, top_size=(1.3, 0.85))
    extra = "lamp" if rng.random() < 0.5 else "teapot"
    _tabletop_group(lay, table, rng, [
        ("flowerpot", 1.25), ("flowerpot", 0.8), ("pitcher", 1.0), ("mug", 1.1), ("cardboard box", 1.0),
        ("rolling pin", 1.0), ("plush bear", 1.0), (extra, 1.0),
    ])
    return lay


def _layout_tiny(rng: np.random.Generator, seed: int) -> _Layout:
    lay = _Layout(rng, seed)
    table = lay.add("table", 0.6, (-2, -2, 2, 2), None, yaw=0.0)
    _tabletop_group(lay, table, rng, [("flowerpot", 1.2), ("pitcher", 1.0), ("mug", 1.1)])
    return lay


def _layout_room(rng: np.random.Generator, seed: int) -> _Layout:
    lay = _Layout(rng, seed)
    groups = [
        [("flowerpot", 1.2), ("pitcher", 1.0), ("mug", 1.0), ("rolling pin", 1.0), ("teapot", 1.0)],
        [("cardboard box", 1.0), ("lamp", 1.0), ("flowerpot", 0.85), ("mug", 1.1)],
        [("plush bear", 1.0), ("flowerpot", 1.0), ("pitcher", 0.9), ("lamp", 0.9)],
    ]
    tables = []
    for (x, y) in ((-1.6, -1.0), (1.4, -1.1), (0.0, 1.3)):
        tables.append(lay.add("table", float(rng.uniform(0.9, 1.05)), (x - 0.8, y - 0.6, x + 0.8, y + 0.6), None, yaw=0.0))
    for t, items in zip(tables, groups):
        _tabletop_group(lay, t, rng, items)
    for t in tables:  # chairs beside each table
        x0, y0, x1, y1 = lay.top_region(t, margin=-0.15)
        cx = 0.5 * (x0 + x1)
        for side in (-1, 1):
            y = y0 - 0.3 if side < 0 else y1 + 0.3
            lay.add("chair", 1.0, (cx - 0.5, y - 0.3, cx + 0.5, y + 0.3), None,
                    yaw=(math.pi / 2 if side < 0 else -math.pi / 2) + float(rng.uniform(-0.3, 0.3)), gap=0.05)
    lay.add("bicycle", 1.0, (-3.0, 1.0, -1.0, 2.5), None, yaw=float(rng.uniform(-0.4, 0.4)), gap=0.1)
    lay.add("lamp", 4.2, (1.8, 0.8, 2.8, 2.4), None, gap=0.1)
    lay.add("cardboard box", 1.6, (-0.8, -2.4, 0.8, -1.7), None, gap=0.1)
    chairs = [i for i, p in enumerate(lay.items) if p.template == "chair"]
    if chairs:  # a bear sitting on a chair
        c = chairs[int(rng.integers(len(chairs)))]
        p = lay.items[c]
        seat_z = p.position[2] + 0.47
        lay.add("plush bear", 1.1, (p.position[0] - 0.25, p.position[1] - 0.25, p.position[0] + 0.25, p.position[1] + 0.25),
                c, z=seat_z)
    return lay


_LAYOUTS = {"tabletop": _layout_tabletop, "room": _layout_room, "tiny": _layout_tiny}


# -- assembly --------------------------------------------------------------------------------------
def _quat_from_frames(t: np.ndarray, n: np.ndarray) -> np.ndarray:
    """Unit quaternions (w, x, y, z) ``[n, 4]`` of the rotations with columns (t, n x t, n)."""
    from scipy.spatial.transform import Rotation

    R = np.stack([t, np.cross(n, t), n], axis=2)
    xyzw = Rotation.from_matrix(R).as_quat()
    return np.concatenate([xyzw[:, 3:], xyzw[:, :3]], axis=1)


def _sample_object(part: Part, budget: float, rng: np.random.Generator, min_samples: int) -> list[tuple[Part, Surfels]]:
    area = sum(p.area() for node, _ in part.walk() for p in node.prims)
    spacing = math.sqrt(area / budget)
    for _ in range(3):  # grid minima add samples: refine the spacing until the count is near budget
        count = sum(len(s) for _, s in sample_part(part, spacing, np.random.default_rng(0), min_samples))
        if count <= 1.1 * budget:
            break
        spacing *= math.sqrt(count / budget)
    return sample_part(part, spacing, rng, min_samples)


def generate(preset: str = "tabletop", seed: int = 0, *, resolution: int | None = None,
             budget_scale: float | None = None) -> World:
    """Generate the scene of `preset` from `seed` (see the module docstring for the presets)."""
    from lego.synthetic.cameras import make_rig

    if preset not in PRESETS:
        raise ConfigError(f"unknown synthetic preset {preset!r}; choose one of {', '.join(PRESETS)}")
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ConfigError(f"seed must be an int >= 0, got {seed!r}")
    p = PRESETS[preset]
    if resolution is not None:
        if isinstance(resolution, bool) or not isinstance(resolution, int) or not 16 <= resolution <= 4096:
            raise ConfigError(f"resolution must be an int in 16..4096, got {resolution!r}")
        p = replace(p, resolution=resolution)
    if budget_scale is not None:
        if not 0 < budget_scale <= 20:
            raise ConfigError(f"budget_scale must be in (0, 20], got {budget_scale!r}")
        p = replace(p, budget_scale=float(budget_scale))
    rng = np.random.default_rng(np.random.SeedSequence([seed, 1]))
    lay = _LAYOUTS[preset](rng, seed)

    nodes = [GTNode(0, "scene", 0, None, None, -1)]
    relations: list[tuple[int, str, int]] = []
    objects: list[dict] = []
    chunks: dict[str, list[np.ndarray]] = {k: [] for k in ("means", "normals", "tangents", "cells", "rgb", "leaf")}
    object_ids: list[int] = []
    for index, (place, part) in enumerate(zip(lay.items, lay.parts)):
        obj_rng = np.random.default_rng(np.random.SeedSequence([seed, 2000 + index]))
        T = pose(place.position, yaw=place.yaw)
        budget = TEMPLATES[place.template].budget * p.budget_scale * max(place.size, 0.5) ** 0.5
        samples = {id(node): s.transformed(T) for node, s in _sample_object(part, budget, obj_rng, max(12, int(24 * p.budget_scale ** 0.5)))}
        obj_id = len(nodes)
        object_ids.append(obj_id)

        def add(node: Part, parent: int, depth: int) -> None:
            nid = len(nodes)
            nodes.append(GTNode(nid, node.label, depth, parent, place.template, obj_id))
            if depth >= 2:
                relations.append((nid, "part_of", parent))
            if node.is_leaf:
                s = samples[id(node)]
                chunks["means"].append(s.points)
                chunks["normals"].append(s.normals)
                chunks["tangents"].append(s.tangents)
                chunks["cells"].append(s.cells)
                chunks["rgb"].append(node.material.colors(s.local, obj_rng))
                chunks["leaf"].append(np.full(len(s), nid, dtype=np.int64))
            for child in node.children:
                add(child, nid, depth + 1)

        add(part, 0, 1)
        pts = np.concatenate([samples[id(n)].points for n, _ in part.walk() if n.is_leaf])
        objects.append({
            "id": obj_id, "template": place.template, "label": part.label, "size": round(place.size, 4),
            "position": [round(float(x), 4) for x in place.position], "yaw": round(place.yaw, 4),
            "support": None if place.support is None else object_ids[place.support],
            "levels": part.levels(), "bbox_min": pts.min(0).round(4).tolist(), "bbox_max": pts.max(0).round(4).tolist(),
        })
        if place.support is not None:
            relations.append((obj_id, "on", object_ids[place.support]))

    leaf = np.concatenate(chunks["leaf"])
    means = np.concatenate(chunks["means"])
    normals = np.concatenate(chunks["normals"])
    relations += _next_to(objects, means, leaf, nodes)

    cells = np.concatenate(chunks["cells"])
    scales = np.column_stack([TANGENT_SCALE * cells[:, 0], TANGENT_SCALE * cells[:, 1], NORMAL_SCALE * cells.min(1)])
    shading = AMBIENT + (1 - AMBIENT) * np.abs(normals @ LIGHT_DIR)
    rgb = np.clip(np.concatenate(chunks["rgb"]) * shading[:, None], 0, 1)
    quats = _quat_from_frames(np.concatenate(chunks["tangents"]), normals)
    f32 = lambda a: torch.from_numpy(np.ascontiguousarray(a, dtype=np.float32))  # noqa: E731
    gaussians = Gaussians(f32(means), f32(quats), f32(scales), torch.full((len(means),), OPACITY),
                          rgb_to_sh_dc(f32(rgb))[:, None, :])
    truth = GroundTruth(nodes, relations, objects, ancestor_table(nodes)[leaf], [], meta={"preset": p.name, "seed": seed})
    cameras, kinds = make_rig(truth, means, leaf, p, seed)
    truth.view_names = list(cameras.names)
    truth.meta["camera_kinds"] = kinds
    return World(p, seed, gaussians, leaf, truth, cameras, kinds)


def _next_to(objects: list[dict], means: np.ndarray, leaf: np.ndarray, nodes: list[GTNode]) -> list:
    """``(a, "next_to", b)`` for objects on the same support whose surfaces come close (module doc)."""
    from scipy.spatial import cKDTree

    owner = np.array([n.object for n in nodes])[leaf]
    trees, radii = {}, {}
    for o in objects:
        pts = means[owner == o["id"]]
        trees[o["id"]] = cKDTree(pts[:: max(1, len(pts) // 1500)])
        xy = pts[:, :2] - pts[:, :2].mean(0)
        radii[o["id"]] = float(np.linalg.norm(xy, axis=1).max())
    out = []
    for i, a in enumerate(objects):
        for b in objects[i + 1:]:
            if a["support"] != b["support"]:
                continue
            gap = max(NEXT_TO_MIN_GAP, NEXT_TO_SHARE * (radii[a["id"]] + radii[b["id"]]))
            d, _ = trees[b["id"]].query(trees[a["id"]].data, k=1, distance_upper_bound=gap)
            if np.isfinite(d).any():
                out.append((a["id"], "next_to", b["id"]))
    return out
