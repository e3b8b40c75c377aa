"""COLMAP sparse models (text and binary): ``cameras``, ``images``, ``points3D``.

Formats as documented by COLMAP ("Output format"): poses are world-to-camera ``q = (qw, qx, qy,
qz)``, ``t`` in OpenCV axes (so no conversion is needed) and pixel coordinates put the centre of the
top-left pixel at (0.5, 0.5), the project's convention. Camera models read: SIMPLE_PINHOLE
``f cx cy``, PINHOLE ``fx fy cx cy``, SIMPLE_RADIAL ``f cx cy k``, RADIAL ``f cx cy k1 k2``, OPENCV
``fx fy cx cy k1 k2 p1 p2``; the distortion is removed when images are read
(`lego.scene.undistort`). Other models are refused with a message pointing at
``colmap image_undistorter``. ``points3D`` becomes the record's initial `PointCloud` (RGB / 255).

A model folder holds ``cameras.bin images.bin points3D.bin`` or the ``.txt`` trio (binary is
preferred when both are present). Images are looked up in ``images/`` beside ``sparse/``.
Frames are sorted by image name.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lego.errors import SceneError
from lego.scene.frames import FrameSpec, ParsedScene
from lego.scene.record import PointCloud

__all__ = ["CAMERA_MODELS", "ColmapCamera", "ColmapImage", "find_colmap_model", "read_colmap_model", "parse_colmap"]

# model id -> (name, number of parameters); the ids COLMAP writes in binary files.
CAMERA_MODELS = {
    0: ("SIMPLE_PINHOLE", 3), 1: ("PINHOLE", 4), 2: ("SIMPLE_RADIAL", 4), 3: ("RADIAL", 5), 4: ("OPENCV", 8),
    5: ("OPENCV_FISHEYE", 8), 6: ("FULL_OPENCV", 12), 7: ("FOV", 5), 8: ("SIMPLE_RADIAL_FISHEYE", 4),
    9: ("RADIAL_FISHEYE", 5), 10: ("THIN_PRISM_FISHEYE", 12),
}
_N_PARAMS = {name: n for name, n in CAMERA_MODELS.values()}
_SUPPORTED = ("SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV")


@dataclass
class ColmapCamera:
    id: int
    model: str
    width: int
    height: int
    params: np.ndarray  # [n] float64 in COLMAP's order for the model


@dataclass
class ColmapImage:
    id: int
    qvec: np.ndarray  # [4] w x y z, world-to-camera
    tvec: np.ndarray  # [3]
    camera_id: int
    name: str


def find_colmap_model(root: Path) -> Path | None:
    """The model folder of a scene: ``root/sparse/0``, ``root/sparse`` or ``root`` itself."""
    for d in (root / "sparse" / "0", root / "sparse", root):
        if d.is_dir() and any((d / f"cameras.{ext}").is_file() for ext in ("bin", "txt")):
            return d
    return None


class _Reader:
    """Bounds-checked little-endian reads from a binary COLMAP file."""

    def __init__(self, path: Path):
        self.path, self.buf, self.pos = path, path.read_bytes(), 0

    def read(self, fmt: str):
        try:
            out = struct.unpack_from("<" + fmt, self.buf, self.pos)
        except struct.error:
            raise SceneError(f"{self.path} is truncated (at byte {self.pos} of {len(self.buf)})") from None
        self.pos += struct.calcsize("<" + fmt)
        return out

    def count(self, record_bytes: int, what: str) -> int:
        """A record count, refused when that many records of at least `record_bytes` cannot fit in the
        rest of the file (so a damaged count never sizes an allocation)."""
        (n,) = self.read("Q")
        if n * record_bytes > len(self.buf) - self.pos:
            raise SceneError(f"{self.path} claims {n:,} {what}, more than its {len(self.buf):,} bytes can hold: "
                             "it is damaged or truncated")
        return n

    def skip(self, n_bytes: int, what: str) -> None:
        if n_bytes > len(self.buf) - self.pos:
            raise SceneError(f"{self.path} is truncated ({what})")
        self.pos += n_bytes

    def name(self) -> str:
        end = self.buf.find(b"\0", self.pos)
        if end < 0:
            raise SceneError(f"{self.path} is truncated (unterminated image name at byte {self.pos})")
        out = self.buf[self.pos : end].decode("utf-8", "replace")
        self.pos = end + 1
        return out


def _camera(cam_id: int, model: str, w: int, h: int, params, where: str) -> ColmapCamera:
    if model not in _N_PARAMS:
        raise SceneError(f"{where}: unknown camera model {model!r}")
    params = np.asarray(params, dtype=np.float64)
    if len(params) != _N_PARAMS[model]:
        raise SceneError(f"{where}: camera {cam_id} ({model}) has {len(params)} parameters, expected {_N_PARAMS[model]}")
    if not np.isfinite(params).all():
        raise SceneError(f"{where}: camera {cam_id} ({model}) has parameters that are not finite: {params.tolist()}")
    return ColmapCamera(cam_id, model, int(w), int(h), params)


def _read_cameras_bin(path: Path) -> dict[int, ColmapCamera]:
    r = _Reader(path)
    n = r.count(24, "cameras")
    out = {}
    for _ in range(n):
        cam_id, model_id, w, h = r.read("iiQQ")
        if model_id not in CAMERA_MODELS:
            raise SceneError(f"{path}: camera {cam_id} has unknown model id {model_id}")
        name, n_params = CAMERA_MODELS[model_id]
        out[cam_id] = _camera(cam_id, name, w, h, r.read(f"{n_params}d"), str(path))
    return out


def _read_images_bin(path: Path) -> list[ColmapImage]:
    r = _Reader(path)
    n = r.count(73, "images")
    out = []
    for _ in range(n):
        image_id, qw, qx, qy, qz, tx, ty, tz, cam_id = r.read("i7di")
        name = r.name()
        (n_points,) = r.read("Q")
        r.skip(24 * n_points, f"observations of image {image_id}")  # x, y (double), point3D id (int64): unused
        out.append(ColmapImage(image_id, np.array([qw, qx, qy, qz]), np.array([tx, ty, tz]), cam_id, name))
    return out


def _read_points_bin(path: Path) -> PointCloud:
    r = _Reader(path)
    n = r.count(51, "points")
    xyz = np.empty((n, 3), dtype=np.float64)
    rgb = np.empty((n, 3), dtype=np.float32)
    for i in range(n):
        _, x, y, z, red, green, blue, _err, track = r.read("Q3d3BdQ")
        xyz[i] = (x, y, z)
        rgb[i] = (red / 255.0, green / 255.0, blue / 255.0)
        r.skip(8 * track, f"track of point {i}")  # (image id, point2D index) int32 pairs, unused
    return PointCloud(xyz=_points_float32(xyz, path), rgb=rgb)


def _text_rows(path: Path) -> list[tuple[int, list[str]]]:
    try:
        lines = path.read_text().splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise SceneError(f"cannot read {path}: {exc}") from None
    return [(i + 1, line.split()) for i, line in enumerate(lines) if not line.lstrip().startswith("#")]


def _parse_text(path: Path, lineno: int, fn):
    try:
        return fn()
    except (ValueError, IndexError):
        raise SceneError(f"{path} line {lineno}: malformed entry") from None


def _read_cameras_txt(path: Path) -> dict[int, ColmapCamera]:
    out = {}
    for lineno, w in _text_rows(path):
        if w:
            cam = _parse_text(path, lineno, lambda: _camera(
                int(w[0]), w[1], int(w[2]), int(w[3]), [float(v) for v in w[4:]], f"{path} line {lineno}"))
            out[cam.id] = cam
    return out


def _read_images_txt(path: Path) -> list[ColmapImage]:
    # Two lines per image: the pose line, then the (possibly empty) observations line.
    rows = [(lineno, w) for lineno, w in _text_rows(path)]
    out, i = [], 0
    while i < len(rows):
        lineno, w = rows[i]
        if not w:
            i += 1
            continue
        if len(w) < 10:
            raise SceneError(f"{path} line {lineno}: expected 'IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME'")
        out.append(_parse_text(path, lineno, lambda: ColmapImage(
            int(w[0]), np.array([float(v) for v in w[1:5]]), np.array([float(v) for v in w[5:8]]), int(w[8]),
            " ".join(w[9:]))))
        i += 2
    return out


def _read_points_txt(path: Path) -> PointCloud:
    xyz, rgb = [], []
    for lineno, w in _text_rows(path):
        if not w:
            continue
        if len(w) < 8:
            raise SceneError(f"{path} line {lineno}: expected 'POINT3D_ID X Y Z R G B ERROR TRACK[]'")
        p, c = _parse_text(path, lineno, lambda: ([float(v) for v in w[1:4]], [int(v) / 255.0 for v in w[4:7]]))
        xyz.append(p)
        rgb.append(c)
    return PointCloud(xyz=_points_float32(np.asarray(xyz, dtype=np.float64).reshape(-1, 3), path),
                      rgb=np.asarray(rgb, dtype=np.float32).reshape(-1, 3))


def _points_float32(xyz: np.ndarray, path: Path) -> np.ndarray:
    """float64 ``[P, 3]`` point coordinates as float32, refused when one is not finite there."""
    bad = ~(np.abs(xyz) < np.finfo(np.float32).max).all(axis=1)  # NaN fails the comparison too
    if bad.any():
        raise SceneError(f"{path}: point {int(np.flatnonzero(bad)[0])} has coordinates {xyz[bad][0].tolist()}, "
                         "not finite 32-bit numbers")
    return xyz.astype(np.float32)


def read_colmap_model(model_dir: Path) -> tuple[dict[int, ColmapCamera], list[ColmapImage], PointCloud | None]:
    """Cameras, images and (if present) points3D of a COLMAP model folder (binary preferred)."""
    ext = "bin" if (model_dir / "cameras.bin").is_file() else "txt"
    readers = {"bin": (_read_cameras_bin, _read_images_bin, _read_points_bin),
               "txt": (_read_cameras_txt, _read_images_txt, _read_points_txt)}[ext]
    for f in ("cameras", "images"):
        if not (model_dir / f"{f}.{ext}").is_file():
            raise SceneError(f"COLMAP model {model_dir} has cameras.{ext} but no {f}.{ext}")
    cameras = readers[0](model_dir / f"cameras.{ext}")
    images = readers[1](model_dir / f"images.{ext}")
    points_path = model_dir / f"points3D.{ext}"
    points = readers[2](points_path) if points_path.is_file() else None
    return cameras, images, points


def _intrinsics(cam: ColmapCamera) -> tuple[dict[str, float], np.ndarray | None]:
    p = cam.params
    zero = np.zeros(5)
    if cam.model == "SIMPLE_PINHOLE":
        intr, dist = dict(fl_x=p[0], fl_y=p[0], cx=p[1], cy=p[2]), zero
    elif cam.model == "PINHOLE":
        intr, dist = dict(fl_x=p[0], fl_y=p[1], cx=p[2], cy=p[3]), zero
    elif cam.model == "SIMPLE_RADIAL":
        intr, dist = dict(fl_x=p[0], fl_y=p[0], cx=p[1], cy=p[2]), np.array([p[3], 0, 0, 0, 0])
    elif cam.model == "RADIAL":
        intr, dist = dict(fl_x=p[0], fl_y=p[0], cx=p[1], cy=p[2]), np.array([p[3], p[4], 0, 0, 0])
    else:  # OPENCV
        intr, dist = dict(fl_x=p[0], fl_y=p[1], cx=p[2], cy=p[3]), np.array([p[4], p[5], p[6], p[7], 0])
    return {k: float(v) for k, v in intr.items()}, (dist if dist.any() else None)


def _qvec_to_viewmat(q: np.ndarray, t: np.ndarray) -> np.ndarray:
    import torch

    from lego.scene.gaussians import quat_to_rotmat

    M = np.eye(4)
    M[:3, :3] = quat_to_rotmat(torch.from_numpy(q[None]))[0].numpy()
    M[:3, 3] = t
    return M


def parse_colmap(model_dir: Path) -> ParsedScene:
    """Frames of a COLMAP model; images from ``images/`` beside ``sparse/`` (or inside the model folder)."""
    cameras, images, points = read_colmap_model(model_dir)
    if not images:
        raise SceneError(f"COLMAP model {model_dir} has no registered images")
    root = model_dir.parent.parent if model_dir.parent.name == "sparse" else (
        model_dir.parent if model_dir.name == "sparse" else model_dir)
    images_dir = next((d for d in (root / "images", model_dir / "images") if d.is_dir()), root / "images")
    frames = []
    for im in sorted(images, key=lambda im: im.name):
        cam = cameras.get(im.camera_id)
        if cam is None:
            raise SceneError(f"COLMAP model {model_dir}: image {im.name!r} uses camera {im.camera_id}, which is not listed")
        if cam.model not in _SUPPORTED:
            raise SceneError(
                f"COLMAP model {model_dir}: camera {cam.id} uses the {cam.model} model; supported are "
                f"{', '.join(_SUPPORTED)}. Run `colmap image_undistorter` first."
            )
        if np.linalg.norm(im.qvec) == 0 or not (np.isfinite(im.qvec).all() and np.isfinite(im.tvec).all()):
            raise SceneError(f"COLMAP model {model_dir}: image {im.name!r} has an invalid pose")
        intr, dist = _intrinsics(cam)
        frames.append(FrameSpec(label=im.name, candidates=[images_dir / im.name],
                                viewmat=_qvec_to_viewmat(im.qvec, im.tvec), intrinsics=intr,
                                size=(cam.width, cam.height), distortion=dist))
    return ParsedScene(format="colmap", source=model_dir, frames=frames, points=points,
                       extra={"images_dir": str(images_dir)})
