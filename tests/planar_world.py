"""A hand-built planar world for the level-stage tests: everything about it is known in closed form.

The world is the plane z = 0 tiled by a grid of Gaussians; cameras look straight down, so each pixel
sees one known world point, its heaviest Gaussian is the nearest grid Gaussian (weight 1) and its
depth is the camera height. Objects are nested squares on the plane, with a ground truth
(`lego.synthetic.groundtruth.GroundTruth`) built from the same squares.
"""

from __future__ import annotations

import numpy as np
import torch

from lego.masks.maskset import MaskSet
from lego.render.contributions import Contributions
from lego.scene.cameras import Cameras, look_at
from lego.synthetic.groundtruth import GroundTruth, GTNode

SPACING = 0.04
EXTENT = 1.2
NX = int(round(2 * EXTENT / SPACING)) + 1


def plane_means() -> torch.Tensor:
    xs = -EXTENT + SPACING * np.arange(NX)
    gx, gy = np.meshgrid(xs, xs)  # id = iy * NX + ix
    return torch.tensor(np.stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)], 1), dtype=torch.float32)


def top_camera(cx: float, cy: float, height: float, half_width: float, res: int):
    viewmat = look_at(torch.tensor([cx, cy, height]), torch.tensor([cx, cy, 0.0]), torch.tensor([0.0, 1.0, 0.0]))
    f = (res / 2) / (half_width / height)
    K = torch.tensor([[f, 0, res / 2], [0, f, res / 2], [0, 0, 1]], dtype=torch.float32)
    return viewmat, K


def plane_view(viewmat: torch.Tensor, K: torch.Tensor, res: int):
    """World points [res, res, 2] on z = 0 and contributions (nearest Gaussian, weight 1)."""
    c2w = torch.linalg.inv(viewmat.double())
    v, u = np.mgrid[0:res, 0:res]
    Kd = K.double().numpy()
    d = np.stack([(u + 0.5 - Kd[0, 2]) / Kd[0, 0], (v + 0.5 - Kd[1, 2]) / Kd[1, 1], np.ones(u.shape)], -1)
    dw = d @ c2w[:3, :3].numpy().T
    C = c2w[:3, 3].numpy()
    t = -C[2] / dw[..., 2]  # ray parameter = camera depth (d has z = 1)
    X = C + t[..., None] * dw
    ix = np.clip(np.round((X[..., 0] + EXTENT) / SPACING), 0, NX - 1).astype(np.int64)
    iy = np.clip(np.round((X[..., 1] + EXTENT) / SPACING), 0, NX - 1).astype(np.int64)
    ids = torch.from_numpy((iy * NX + ix)[..., None].astype(np.int32))
    contrib = Contributions(ids, torch.ones(res, res, 1), torch.from_numpy(t).float(), torch.ones(res, res))
    return X[..., :2], contrib


def rect_mask(X: np.ndarray, x0, x1, y0, y1) -> np.ndarray:
    return (X[..., 0] >= x0) & (X[..., 0] < x1) & (X[..., 1] >= y0) & (X[..., 1] < y1)


# Object A (0.8 square) > part A1 (0.4) > subpart A11 (0.15); part A2 (0.25); object B (0.5) > part B1 (0.2)
RECTS = {
    "A": (-1.0, -0.2, -0.4, 0.4), "A1": (-0.95, -0.55, -0.35, 0.05), "A11": (-0.85, -0.7, -0.25, -0.1),
    "A2": (-0.5, -0.25, 0.05, 0.3), "B": (0.2, 0.7, -0.25, 0.25), "B1": (0.3, 0.5, -0.1, 0.1),
}


def square_scale(name: str) -> float:
    x0, x1, y0, y1 = RECTS[name]
    return 2 * np.sqrt(((x1 - x0) ** 2 + (y1 - y0) ** 2) / 12)


def near_far_scene():
    """A far view seeing everything (SAM tags A whole, A1 part, A11 subpart) and a near view over
    A1 (SAM tags A1 whole, A11 part): the view dependence of Fig. 2a."""
    res = 96
    far = top_camera(0.0, 0.0, 3.0, 1.5, res)
    near = top_camera(-0.75, -0.15, 1.0, 0.5, res)
    views = []
    for (vm, K), names, tags in (
        (far, ["A", "A1", "A11", "A2", "B", "B1"], [0, 1, 2, 1, 0, 1]),
        (near, ["A1", "A11"], [0, 1]),
    ):
        X, contrib = plane_view(vm, K, res)
        masks = MaskSet(np.stack([rect_mask(X, *RECTS[n]) for n in names]), np.array(tags), np.ones(len(names)))
        views.append((vm, K, names, masks, contrib))
    cams = Cameras(torch.stack([v[0] for v in views]), torch.stack([v[1] for v in views]),
                   torch.full((2,), res), torch.full((2,), res), ["far", "near"])
    return cams, [v[2] for v in views], [v[3] for v in views], [v[4] for v in views], plane_means()


# ground truth: root 0; A 1 > (A1 2 > A11 3), A2 4; B 5 > B1 6
NODES = [("root", 0, None), ("A", 1, 0), ("A1", 2, 1), ("A11", 3, 2), ("A2", 2, 1), ("B", 1, 0), ("B1", 2, 5)]


def planar_truth(cameras: Cameras) -> GroundTruth:
    """Ground truth of the planar world: per-Gaussian ids and per-view maps from the squares."""
    obj = {0: -1}
    nodes = []
    for i, (label, depth, parent) in enumerate(NODES):
        obj[i] = i if depth == 1 else obj.get(parent, -1)
        nodes.append(GTNode(i, label, depth, parent, None if i == 0 else "square", obj[i]))
    id_of = {label: i for i, (label, _, _) in enumerate(NODES)}

    def paint(points: np.ndarray) -> np.ndarray:  # [..., 2] -> [D+1, ...] node at each depth
        out = np.zeros((4, *points.shape[:-1]), np.int64)
        for label, (x0, x1, y0, y1) in RECTS.items():
            inside = (points[..., 0] >= x0) & (points[..., 0] < x1) & (points[..., 1] >= y0) & (points[..., 1] < y1)
            d = NODES[id_of[label]][1]
            out[d:, inside] = id_of[label]
        return out

    means = plane_means().numpy()
    gids = paint(means[:, :2]).T  # [N, D+1]
    truth = GroundTruth(nodes, [], [], gids, list(cameras.names))
    for v in range(len(cameras)):
        X, _ = plane_view(cameras.viewmats[v], cameras.Ks[v], int(cameras.widths[v]))
        maps = paint(X).astype(np.int32)
        maps[:, maps[1] == 0] = -1  # off the objects: background at every depth
        truth.maps[v] = maps
    return truth


def write_planar_scene(out) -> None:
    """Write the near/far planar world as a `lego synth`-style scene directory: transforms.json
    (OpenGL c2w), images/, gaussians.ply, masks/, gt.json + gt/, and contributions/ (so nothing
    has to be rasterised)."""
    import json
    from pathlib import Path

    from PIL import Image

    from lego.scene.gaussians import Gaussians
    from lego.scene.ply import write_ply

    out = Path(out)
    cams, names, masks, contribs, means = near_far_scene()
    for sub in ("images", "masks", "contributions"):
        (out / sub).mkdir(parents=True, exist_ok=True)
    gl = torch.diag(torch.tensor([1.0, -1.0, -1.0, 1.0], dtype=torch.float64))
    frames = []
    for v, name in enumerate(cams.names):
        w, h = cams.size(v)
        K = cams.Ks[v].double()
        Image.fromarray(np.full((h, w, 3), 128, np.uint8)).save(out / "images" / f"{name}.png")
        masks[v].save(out / "masks" / f"{name}.npz")
        contribs[v].save(out / "contributions" / f"{name}.npz")
        c2w = torch.linalg.inv(cams.viewmats[v].double()) @ gl
        frames.append({"file_path": f"images/{name}.png", "transform_matrix": c2w.tolist(),
                       "fl_x": float(K[0, 0]), "fl_y": float(K[1, 1]), "cx": float(K[0, 2]), "cy": float(K[1, 2]),
                       "w": w, "h": h})
    (out / "transforms.json").write_text(json.dumps({"frames": frames}))
    N = means.shape[0]
    quats = torch.zeros(N, 4)
    quats[:, 0] = 1.0
    write_ply(out / "gaussians.ply", Gaussians(means, quats, torch.full((N, 3), SPACING / 2), torch.ones(N),
                                               torch.zeros(N, 1, 3)))
    planar_truth(cams).save(out)
