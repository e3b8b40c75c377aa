"""What the viewer shows, as plain arrays: the splats, the capture's cameras, the graph's levels.

`load_view_data` reads either a database version (its graph, and the field and cameras of the scene
it was built from) or a scene folder before any build (its field and cameras alone). Everything the
browser needs is computed here once, so the viewer only sends arrays.

- Splats: means, covariances ``R diag(s^2) R^T`` (the 3DGS covariance of Kerbl et al. Eq. 6), the
  degree-0 colour of the spherical harmonics, opacities. A field larger than `POINTS_ABOVE`
  Gaussians is drawn as points (one per Gaussian, its colour), which a browser holds for millions.
- Levels: `labels[k]` gives each Gaussian its node at level k: the node of level k whose members
  hold it, or, where its branch of the hierarchy stops above k, its deepest node above k; -1 where it
  is in no node. A node's colour is `lego.viz.node_colors` of its id: the same as in the segment
  PNGs and the labelled PLY.
- Cameras: the poses of the capture (OpenCV axes, as viser's frustums), their vertical field of view
  and a thumbnail of each photo.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from lego.errors import SceneError

__all__ = ["POINTS_ABOVE", "ViewCamera", "ViewData", "load_view_data", "level_labels", "rotmat_to_wxyz"]

POINTS_ABOVE = 400_000  # larger fields are drawn as points
THUMBNAIL = 192  # long side of the photo thumbnails, pixels


@dataclass
class ViewCamera:
    name: str
    position: np.ndarray  # [3] camera centre in world coordinates
    wxyz: np.ndarray  # [4] camera-to-world rotation (OpenCV axes: x right, y down, z forward)
    fov_y: float  # vertical field of view, radians
    aspect: float  # width / height
    image: np.ndarray | None = None  # [h, w, 3] uint8 thumbnail of the photo


@dataclass
class ViewData:
    title: str
    means: np.ndarray  # [N, 3] float32
    covariances: np.ndarray  # [N, 3, 3] float32
    rgbs: np.ndarray  # [N, 3] float32 in 0..1 (the photo colours)
    opacities: np.ndarray  # [N, 1] float32 in 0..1
    cameras: list[ViewCamera] = field(default_factory=list)
    graph: Any = None  # lego_graph.SceneGraph, or None before a build
    labels: dict[int, np.ndarray] = field(default_factory=dict)  # level -> [N] node id (-1: none)
    up: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, 1.0]))  # [3] the scene's up

    @property
    def n(self) -> int:
        return int(self.means.shape[0])

    @property
    def points_mode(self) -> bool:
        return self.n > POINTS_ABOVE

    @property
    def levels(self) -> list[int]:
        return sorted(self.labels)

    def colours(self, level: int, highlight: set[int] | None = None) -> np.ndarray:
        """``[N, 3]`` float32: the photo colours at level 0, else each Gaussian's node colour at
        `level` (dark grey where it is in no node). With `highlight`, the Gaussians of those nodes
        (at any level) keep their colour and every other one is dimmed to a pale grey."""
        from lego.viz import node_colors

        if level == 0 or not self.labels:
            rgb = self.rgbs.copy()
        else:
            lab = self.labels[min(max(level, self.levels[0]), self.levels[-1])]
            palette = node_colors(int(max(lab.max(), 0)) + 2)
            rgb = np.where((lab >= 0)[:, None], palette[np.maximum(lab, 0)], palette[0]).astype(np.float32)
        if highlight:
            keep = self.members_of(highlight)
            dim = 0.35 * rgb.mean(axis=1, keepdims=True) + 0.55
            rgb = np.where(keep[:, None], rgb, dim).astype(np.float32)
        return rgb

    def members_of(self, node_ids: set[int]) -> np.ndarray:
        """``[N]`` bool: the Gaussians of any of `node_ids`."""
        keep = np.zeros(self.n, bool)
        for nid in node_ids:
            keep[self.graph.node(int(nid)).members.astype(np.int64)] = True
        return keep

    def pick(self, origin: np.ndarray, direction: np.ndarray) -> int | None:
        """The Gaussian a click ray hits: of the Gaussians within a few of their own radii of the ray
        (at least 1 % of the scene's extent), the nearest along it; None when none is."""
        d = np.asarray(direction, np.float64)
        d = d / max(np.linalg.norm(d), 1e-12)
        rel = self.means.astype(np.float64) - np.asarray(origin, np.float64)
        t = rel @ d
        dist = np.linalg.norm(rel - t[:, None] * d, axis=1)
        extent = float(np.linalg.norm(self.means.max(0) - self.means.min(0))) or 1.0
        radius = np.sqrt(np.trace(self.covariances, axis1=1, axis2=2) / 3.0)
        near = (t > 0) & (dist <= np.maximum(3.0 * radius, 0.01 * extent)) & (self.opacities[:, 0] > 0.1)
        if not near.any():
            return None
        idx = np.flatnonzero(near)
        return int(idx[np.argmin(t[idx])])

    def node_at(self, gaussian: int, level: int) -> int | None:
        if not self.labels:
            return None
        lab = self.labels[min(max(level, self.levels[0]), self.levels[-1])]
        nid = int(lab[gaussian])
        return nid if nid >= 0 else None


def rotmat_to_wxyz(R: np.ndarray) -> np.ndarray:
    """``[4]`` unit quaternion (w, x, y, z) of a 3x3 rotation matrix."""
    R = np.asarray(R, np.float64)
    w = math.sqrt(max(0.0, 1.0 + R[0, 0] + R[1, 1] + R[2, 2])) / 2
    x = math.copysign(math.sqrt(max(0.0, 1.0 + R[0, 0] - R[1, 1] - R[2, 2])) / 2, R[2, 1] - R[1, 2])
    y = math.copysign(math.sqrt(max(0.0, 1.0 - R[0, 0] + R[1, 1] - R[2, 2])) / 2, R[0, 2] - R[2, 0])
    z = math.copysign(math.sqrt(max(0.0, 1.0 - R[0, 0] - R[1, 1] + R[2, 2])) / 2, R[1, 0] - R[0, 1])
    q = np.array([w, x, y, z])
    return q / np.linalg.norm(q)


def level_labels(graph, n: int) -> dict[int, np.ndarray]:
    """Level -> ``[n]`` int64 node id of each Gaussian at that level (see the module docstring)."""
    from lego.labelled_ply import level_labels as per_level

    levels, ids, _ = per_level(graph, n)
    return {level: ids[j] for j, level in enumerate(levels)}


def _field_arrays(gaussians) -> tuple[np.ndarray, ...]:
    from lego.scene.gaussians import quat_to_rotmat
    from lego.scene.gaussians import SH_C0

    R = quat_to_rotmat(gaussians.quats).double()
    S = gaussians.scales.double()
    cov = (R * (S * S)[:, None, :]) @ R.transpose(1, 2)
    rgb = (SH_C0 * gaussians.sh[:, 0, :] + 0.5).clamp(0, 1)
    return (gaussians.means.numpy().astype(np.float32), cov.numpy().astype(np.float32),
            rgb.numpy().astype(np.float32), gaussians.opacities.numpy().astype(np.float32)[:, None])


def _cameras(record) -> list[ViewCamera]:
    from PIL import Image

    cams = record.cameras
    out = []
    for v in range(len(cams)):
        c2w = np.linalg.inv(cams.viewmats[v].double().numpy())
        w, h = int(cams.widths[v]), int(cams.heights[v])
        fy = float(cams.Ks[v, 1, 1])
        image = None
        try:
            img = (np.clip(record.image(v), 0, 1) * 255).astype(np.uint8)
            scale = THUMBNAIL / max(img.shape[:2])
            if scale < 1:
                img = np.asarray(Image.fromarray(img).resize((max(1, round(img.shape[1] * scale)),
                                                              max(1, round(img.shape[0] * scale)))))
            image = img
        except (OSError, ValueError):
            image = None  # a photo that cannot be read is shown as a frustum alone
        out.append(ViewCamera(cams.names[v], c2w[:3, 3].copy(), rotmat_to_wxyz(c2w[:3, :3]),
                              2 * math.atan(h / (2 * fy)), w / h, image))
    return out


def _up(cameras: list[ViewCamera]) -> np.ndarray:
    """The scene's up: opposite the mean of the cameras' image-down axes (+y in OpenCV)."""
    if not cameras:
        return np.array([0.0, 0.0, 1.0])
    from lego.scene.gaussians import quat_to_rotmat
    import torch

    R = quat_to_rotmat(torch.tensor(np.stack([c.wxyz for c in cameras]))).numpy()
    up = -R[:, :, 1].mean(0)
    n = np.linalg.norm(up)
    return up / n if n > 1e-6 else np.array([0.0, 0.0, 1.0])


def _scene_of(params: dict, scene: Path | None) -> Path:
    if scene is not None:
        return scene
    recorded = params.get("scene_dir")
    if recorded and Path(recorded).is_dir():
        return Path(recorded)
    raise SceneError("this version does not say where its scene folder is (or the folder has moved): pass "
                     "--scene DIR (the folder it was built from)")


def load_view_data(source: str | Path, ref: str | None = None, *, scene: str | Path | None = None,
                   gaussians: str | Path | None = None) -> ViewData:
    """The viewer's data for a database (``source`` a ``.db`` file, `ref` a version, default the latest
    of its only scene) or a scene folder (no graph). `scene`/`gaussians` override where the scene
    folder and the field are found."""
    from lego.scene.loaders import load_scene
    from lego.scene.ply import read_ply

    source = Path(source)
    graph = None
    params: dict = {}
    title = source.name
    if source.is_file():
        from lego_graph import store

        with store.open(source) as st:
            version = st.resolve(ref if ref is not None else _only_scene_latest(st))
            graph = st.checkout(version.id)
            params = dict(version.params)
        title = f"{version.scene} v{version.id}"
        scene_dir = _scene_of(params, Path(scene) if scene is not None else None)
    elif source.is_dir():
        scene_dir = Path(scene) if scene is not None else source
    else:
        raise SceneError(f"{source} is neither a database file nor a scene folder")
    record = load_scene(scene_dir)
    ply = gaussians or (params.get("build") or {}).get("gaussians") or record.gaussians_path
    if ply is None:
        raise SceneError(f"{scene_dir} holds no Gaussian field: pass --gaussians PLY (or `lego fit` one)")
    field_ = read_ply(ply) if record.gaussians is None or gaussians or ply != record.gaussians_path \
        else record.gaussians
    means, cov, rgb, opa = _field_arrays(field_)
    labels: dict[int, np.ndarray] = {}
    if graph is not None:
        biggest = max((int(graph.node(int(i)).members.max(initial=0)) for i in graph.ids), default=-1)
        if biggest >= len(means):
            raise SceneError(f"the graph names Gaussian {biggest} but the field {ply} has {len(means)}: pass the "
                             "field it was built from (--gaussians PLY)")
        labels = level_labels(graph, len(means))
    cameras = _cameras(record)
    return ViewData(title, means, cov, rgb, opa, cameras, graph, labels, _up(cameras))


def _only_scene_latest(st) -> str:
    scenes = st.scenes()
    if len(scenes) != 1:
        raise SceneError(f"the database holds {len(scenes)} scenes ({', '.join(scenes[:8]) or 'none'}): name a "
                         "version, e.g. SCENE@latest")
    return f"{scenes[0]}@latest"
