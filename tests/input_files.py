"""Small valid files of every format the project reads, written by the tests (importable as
`input_files`): a transforms.json scene with its images and field, COLMAP text and binary models,
per-view masks in each imported format, a graph JSON and a database. The bad-input and fuzz tests
start from these and break them."""

from __future__ import annotations

import json
import struct
from pathlib import Path

import numpy as np
import torch
from PIL import Image

from lego.masks.maskset import MaskSet
from lego.scene.cameras import look_at
from lego.scene.gaussians import Gaussians
from lego.scene.ply import write_ply

GL = np.diag([1.0, -1.0, -1.0, 1.0])
EYES = [(0.0, -3.0, 1.0), (3.0, 0.5, 1.2)]
SIZE = (16, 12)  # (W, H) of the scene's images

# COLMAP model -> (model id, params for a 64x48 image)
COLMAP_MODELS = {
    "SIMPLE_PINHOLE": (0, [50.0, 32.0, 24.0]),
    "PINHOLE": (1, [50.0, 52.0, 31.5, 24.5]),
    "SIMPLE_RADIAL": (2, [50.0, 32.0, 24.0, 0.05]),
    "RADIAL": (3, [50.0, 32.0, 24.0, 0.05, -0.01]),
    "OPENCV": (4, [50.0, 52.0, 31.5, 24.5, 0.05, -0.01, 0.001, -0.002]),
}
COLMAP_EYES = [(2.0, -3.0, 1.0), (-2.5, -2.0, 1.5), (0.5, 3.0, 2.0)]
POINTS = np.array([[0.1, 0.2, 0.3], [-0.5, 0.0, 0.2], [0.3, -0.4, -0.1]])
COLORS = np.array([[255, 0, 0], [0, 128, 255], [10, 20, 30]])


def gaussians(n: int = 30, seed: int = 0) -> Gaussians:
    gen = torch.Generator().manual_seed(seed)
    return Gaussians(torch.rand(n, 3, generator=gen) - 0.5, torch.tensor([[1.0, 0, 0, 0]] * n),
                     torch.full((n, 3), 0.1), torch.full((n,), 0.5), torch.zeros(n, 1, 3))


def _c2w_gl(eye) -> list:
    vm = look_at(torch.tensor(eye), torch.zeros(3)).double().numpy()
    return (np.linalg.inv(vm) @ GL).tolist()


def ngp_scene(root: Path) -> list[str]:
    """An instant-ngp transforms.json scene of two 16x12 views with a 30-Gaussian field; the view stems."""
    (root / "images").mkdir(parents=True)
    frames, stems = [], []
    W, H = SIZE
    for i, eye in enumerate(EYES):
        stem = f"view_{i:04d}"
        Image.fromarray(np.full((H, W, 3), 60 * i + 20, np.uint8)).save(root / "images" / f"{stem}.png")
        frames.append({"file_path": f"images/{stem}.png", "transform_matrix": _c2w_gl(eye)})
        stems.append(stem)
    data = {"fl_x": 14.0, "fl_y": 14.0, "cx": W / 2, "cy": H / 2, "w": W, "h": H, "frames": frames}
    (root / "transforms.json").write_text(json.dumps(data))
    write_ply(root / "gaussians.ply", gaussians())
    return stems


def masks_of(height: int = SIZE[1], width: int = SIZE[0]) -> MaskSet:
    """Three masks (a left half, a top half, a corner) of one view."""
    m = np.zeros((3, height, width), bool)
    m[0, :, : width // 2] = True
    m[1, : height // 2] = True
    m[2, :2, :2] = True
    return MaskSet(m, np.array([0, 1, 2], np.int8), np.array([0.9, 0.8, 0.7], np.float32))


def write_masks(folder: Path, stem: str, fmt: str, ms: MaskSet | None = None) -> Path:
    """One view's masks in `fmt` (a key of `lego.masks.files.MASK_FORMATS`); the path the reader takes."""
    ms = ms if ms is not None else masks_of()
    folder.mkdir(parents=True, exist_ok=True)
    if fmt == "npz":
        ms.save(folder / f"{stem}.npz")
        return folder / f"{stem}.npz"
    if fmt == "sam-json":
        records = [{"segmentation": rle, "predicted_iou": float(s), "stability_score": 0.95}
                   for rle, s in zip(ms.to_rle(), ms.scores)]
        (folder / f"{stem}.json").write_text(json.dumps(records))
        return folder / f"{stem}.json"
    if fmt == "sam-png":
        sub = folder / stem
        sub.mkdir()
        rows = ["id,area,bbox_x0,bbox_y0,bbox_w,bbox_h,point_input_x,point_input_y,predicted_iou,stability_score,"
                "crop_box_x0,crop_box_y0,crop_box_w,crop_box_h"]
        for k, m in enumerate(ms.masks):
            Image.fromarray(m.astype(np.uint8) * 255).save(sub / f"{k}.png")
            rows.append(f"{k},{int(m.sum())},0,0,1,1,0,0,{ms.scores[k]:.3f},0.95,0,0,{m.shape[1]},{m.shape[0]}")
        (sub / "metadata.csv").write_text("\n".join(rows) + "\n")
        return sub
    if fmt == "langsplat":
        maps = np.full((4, *ms.shape), -1, np.int32)
        for k, m in enumerate(ms.masks):
            maps[1 + k % 3][m] = k
        np.save(folder / f"{stem}_s.npy", maps)
        return folder / f"{stem}_s.npy"
    if fmt == "saga":
        torch.save(torch.from_numpy(ms.masks.astype(np.float32)), folder / f"{stem}.pt")
        return folder / f"{stem}.pt"
    raise ValueError(fmt)


def _rotmat_to_qvec(R: np.ndarray) -> np.ndarray:
    w = np.sqrt(max(1e-12, 1 + R[0, 0] + R[1, 1] + R[2, 2])) / 2
    return np.array([w, (R[2, 1] - R[1, 2]) / (4 * w), (R[0, 2] - R[2, 0]) / (4 * w), (R[1, 0] - R[0, 1]) / (4 * w)])


def colmap_poses():
    vms = [look_at(torch.tensor(e), torch.zeros(3)).double().numpy() for e in COLMAP_EYES]
    return vms, [(_rotmat_to_qvec(v[:3, :3]), v[:3, 3]) for v in vms]


def write_colmap_model(root: Path, model: str = "PINHOLE", binary: bool = False) -> list[str]:
    """A COLMAP scene (``sparse/0`` text or binary, three 64x48 images); the image names."""
    sparse = root / "sparse" / "0"
    sparse.mkdir(parents=True)
    (root / "images").mkdir()
    model_id, params = COLMAP_MODELS[model]
    _, poses = colmap_poses()
    names = [f"img_{i}.png" for i in range(len(COLMAP_EYES))]
    for n in names:
        Image.fromarray(np.full((48, 64, 3), 100, np.uint8)).save(root / "images" / n)
    if binary:
        with open(sparse / "cameras.bin", "wb") as f:
            f.write(struct.pack("<Q", 1) + struct.pack("<iiQQ", 1, model_id, 64, 48) + struct.pack(f"<{len(params)}d", *params))
        with open(sparse / "images.bin", "wb") as f:
            f.write(struct.pack("<Q", len(names)))
            for i, ((q, t), n) in enumerate(zip(poses, names)):
                f.write(struct.pack("<i7di", i + 1, *q, *t, 1) + n.encode() + b"\0")
                f.write(struct.pack("<Q", 2) + struct.pack("<ddq", 10.0, 12.0, 1) + struct.pack("<ddq", 3.0, 4.0, -1))
        with open(sparse / "points3D.bin", "wb") as f:
            f.write(struct.pack("<Q", len(POINTS)))
            for i, (p, c) in enumerate(zip(POINTS, COLORS)):
                f.write(struct.pack("<Q3d3Bd", i + 1, *p, *[int(v) for v in c], 0.5) + struct.pack("<Q", 2)
                        + struct.pack("<ii", 1, 0) + struct.pack("<ii", 2, 0))
    else:
        (sparse / "cameras.txt").write_text(
            "# Camera list with one line of data per camera:\n" f"1 {model} 64 48 " + " ".join(map(repr, params)) + "\n")
        lines = ["# Image list with two lines of data per image:"]
        for i, ((q, t), n) in enumerate(zip(poses, names)):
            lines.append(f"{i + 1} " + " ".join(repr(float(v)) for v in [*q, *t]) + f" 1 {n}")
            lines.append("10.0 12.0 1 3.0 4.0 -1" if i else "")
        (sparse / "images.txt").write_text("\n".join(lines) + "\n")
        (sparse / "points3D.txt").write_text("# 3D point list\n" + "".join(
            f"{i + 1} {float(p[0])!r} {float(p[1])!r} {float(p[2])!r} {c[0]} {c[1]} {c[2]} 0.5 1 0 2 0\n"
            for i, (p, c) in enumerate(zip(POINTS, COLORS))))
    return names
