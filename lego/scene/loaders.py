"""`load_scene`: any supported scene directory (or camera file) -> one `SceneRecord`.

Detection, in this order, for a directory ``D``: ``D/transforms_train.json`` (NeRF/Blender),
``D/transforms.json`` (instant-ngp / nerfstudio / the synthetic world), a COLMAP model in
``D/sparse/0``, ``D/sparse`` or ``D`` itself. A ``.json`` file or a COLMAP model folder can be
given directly. Parsing lives in `lego.scene.transforms` and `lego.scene.colmap`; this module does
what every format shares:

- Images: each listed frame's file is looked up (extension optional) and its header read for its
  size. Missing or unreadable images are named in the message; ``strict=True`` refuses them
  (`ImageError`), the default skips those frames with a warning and lists them in
  ``record.missing_images``. Intrinsics refer to the size the source declares (``w h``); if the
  real image has another size, K is rescaled to it (with a warning). ``downscale`` divides sizes
  and K (`Cameras.downscaled`); images are resized on read.
- RGBA images are composited over ``background`` (default white for NeRF/Blender scenes, the
  synthetic world's own colour for its scenes, black otherwise); renders use it too.
- Distortion: removed when images are read (`lego.scene.undistort`, the record is then an
  `UndistortedSceneRecord` that carries the coefficients).
- Gaussians, read eagerly (the record holds a plain `Gaussians`): the PLY a transforms file names
  in ``ply_file_path`` when it is a 3DGS PLY, else ``D/gaussians.ply``, else the INRIA layout
  ``D/point_cloud/iteration_<largest>/point_cloud.ply``; ``gaussians_path`` says which. A
  ``ply_file_path`` that is a plain point cloud becomes ``record.points`` (COLMAP's points3D does too).
- ``D/masks/`` sets ``masks_dir``. Depth maps: the frames' ``depth_file_path`` or else
  ``D/depth/<name>.npy``; set only when every kept view has one (full-resolution files, metres along
  camera z; consumers resize them to the downscaled size).
- View names are the image file stems (made unique with their folder when stems collide).
"""

from __future__ import annotations

import math
import re
import warnings
from pathlib import Path

import numpy as np
import torch

from lego.errors import ConfigError, ImageError, SceneError
from lego.scene.cameras import Cameras
from lego.scene.colmap import find_colmap_model, parse_colmap
from lego.scene.frames import FrameSpec, ParsedScene
from lego.scene.ply import is_gaussian_ply, read_ply, read_points_ply
from lego.scene.record import SceneRecord
from lego.scene.transforms import parse_transforms
from lego.scene.undistort import UndistortedSceneRecord

__all__ = ["load_scene", "detect_format", "find_gaussians", "frame_intrinsics"]

_LIST_LIMIT = 10  # names shown in a message before "... and N more"


def _parse(path: Path) -> tuple[Path, ParsedScene]:
    """(scene root, parsed source) for a directory or a camera file."""
    if not path.exists():
        raise SceneError(f"scene not found: {path}")
    if path.is_file():
        if path.suffix == ".json":
            return path.parent, parse_transforms(path)
        if path.suffix == ".ply":
            raise SceneError(f"{path} is a PLY file, not a scene with cameras: read it with lego.scene.read_ply "
                             "(or `lego render PLY`, which frames it with an automatic camera)")
        raise SceneError(f"{path} is not a scene: give a scene directory or a transforms*.json file")
    for name in ("transforms_train.json", "transforms.json"):
        if (path / name).is_file():
            return path, parse_transforms(path / name)
    model = find_colmap_model(path)
    if model is not None:
        root = model.parent.parent if model.parent.name == "sparse" else (model.parent if model.name == "sparse" else model)
        return root, parse_colmap(model)
    raise SceneError(
        f"{path} is not a recognised scene: expected transforms_train.json (NeRF/Blender), transforms.json "
        "(instant-ngp/nerfstudio) or a COLMAP model (sparse/0/cameras.bin|txt)"
    )


def detect_format(path: str | Path) -> str:
    """The format `load_scene` would read at `path` ("blender" | "instant-ngp" | "colmap" | "lego-synth")."""
    return _parse(Path(path))[1].format


def _names_message(names: list[str]) -> str:
    shown = ", ".join(names[:_LIST_LIMIT])
    return shown + (f" ... and {len(names) - _LIST_LIMIT} more" if len(names) > _LIST_LIMIT else "")


def _probe(frame: FrameSpec) -> tuple[Path, tuple[int, int]] | None:
    """(image path, (w, h)) of a frame's image, or None when missing/unreadable."""
    from PIL import Image, UnidentifiedImageError

    for cand in frame.candidates:
        if cand.is_file():
            try:
                with Image.open(cand) as im:
                    return cand, im.size
            except (UnidentifiedImageError, OSError):
                return None
    return None


def frame_intrinsics(frame: FrameSpec, actual: tuple[int, int], where: str) -> tuple[np.ndarray, bool]:
    """Intrinsics for the real image size, and whether they had to be rescaled."""
    w, h = frame.size or actual
    if not (w >= 1 and h >= 1):
        raise SceneError(f"{where}: the image size must be at least 1x1 pixels, got {w}x{h}")
    intr = frame.intrinsics

    def focal(side: int, angle: float) -> float:
        half = math.tan(0.5 * angle)
        return 0.5 * side / half if half > 0 else math.nan

    fx, fy = intr.get("fl_x"), intr.get("fl_y")
    if fx is None and "camera_angle_x" in intr:
        fx = focal(w, intr["camera_angle_x"])
    if fy is None and "camera_angle_y" in intr:
        fy = focal(h, intr["camera_angle_y"])
    fx = fx if fx is not None else fy
    fy = fy if fy is not None else fx
    if not (fx > 0 and fy > 0 and math.isfinite(fx) and math.isfinite(fy)):
        raise SceneError(f"{where}: focal lengths must be positive, got fx={fx}, fy={fy}")
    K = np.array([[fx, 0.0, intr.get("cx", w / 2)], [0.0, fy, intr.get("cy", h / 2)], [0.0, 0.0, 1.0]])
    rescaled = (w, h) != tuple(actual)
    if rescaled and abs(h * actual[0] / w - actual[1]) > 1 + 0.01 * actual[1]:  # (a resize rounds to a pixel)
        raise SceneError(f"{where}: the intrinsics are given for {w:g}x{h:g} pixels but the image is "
                         f"{actual[0]}x{actual[1]}, not that picture resized (the aspect ratios differ): "
                         "correct w and h in the camera file")
    if rescaled:
        K[0] *= actual[0] / w
        K[1] *= actual[1] / h
    if not (np.isfinite(K).all() and K[0, 0] > 0 and K[1, 1] > 0):
        raise SceneError(f"{where}: the intrinsics (fx={K[0, 0]:g}, fy={K[1, 1]:g}, cx={K[0, 2]:g}, cy={K[1, 2]:g} "
                         f"for {actual[0]}x{actual[1]} pixels) are not finite positive focal lengths and a finite centre")
    return K, rescaled


def _view_names(paths: list[Path], root: Path) -> list[str]:
    stems = [p.stem for p in paths]
    if len(set(stems)) == len(stems):
        return stems
    out = []
    for p in paths:
        rel = p.relative_to(root) if p.is_relative_to(root) else Path(p.name)
        out.append(str(rel.with_suffix("")).replace("/", "__"))
    return out


def find_gaussians(root: Path, hint: Path | None = None) -> Path | None:
    """The Gaussian PLY of a scene directory (see the module docstring), or None."""
    if hint is not None and hint.is_file() and is_gaussian_ply(hint):
        return hint
    if (root / "gaussians.ply").is_file():
        return root / "gaussians.ply"
    iters = []
    for d in (root / "point_cloud").glob("iteration_*"):
        m = re.fullmatch(r"iteration_(\d+)", d.name)
        if m and (d / "point_cloud.ply").is_file():
            iters.append((int(m.group(1)), d / "point_cloud.ply"))
    return max(iters)[1] if iters else None


def _background(background, default: tuple[float, float, float]) -> tuple[float, float, float]:
    if background is None:
        return default
    try:
        bg = tuple(float(c) for c in background)
    except (TypeError, ValueError):
        bg = ()
    if len(bg) != 3 or not all(0.0 <= c <= 1.0 for c in bg):
        raise ConfigError(f"background must be three numbers in 0..1, got {background!r}")
    return bg


def load_scene(path: str | Path, *, downscale: int = 1, strict: bool = False,
               background: tuple[float, float, float] | None = None) -> SceneRecord:
    """Load a scene directory or camera file into a `SceneRecord` (see the module docstring)."""
    if isinstance(downscale, bool) or not isinstance(downscale, int) or downscale < 1:
        raise ConfigError(f"downscale must be an int >= 1, got {downscale!r}")
    root, parsed = _parse(Path(path))
    bg = _background(background, parsed.default_background)

    kept: list[tuple[FrameSpec, Path, tuple[int, int]]] = []
    missing: list[str] = []
    for frame in parsed.frames:
        found = _probe(frame)
        if found is None:
            missing.append(frame.label)
        else:
            kept.append((frame, *found))
    if missing:
        what = f"{len(missing)} of {len(parsed.frames)} images listed in {parsed.source} are missing or unreadable"
        if strict or not kept:
            raise ImageError(f"{what}: {_names_message(missing)}"
                             + ("" if kept else " (no image left)") + ("; pass strict=False to skip them" if kept else ""))
        warnings.warn(f"{what} and were skipped: {_names_message(missing)} (strict=True refuses)", stacklevel=2)

    Ks, rescaled = [], []
    for frame, _, size in kept:
        K, was_rescaled = frame_intrinsics(frame, size, f"{parsed.source} ({frame.label})")
        Ks.append(K)
        if was_rescaled:
            rescaled.append(frame.label)
    if rescaled:
        warnings.warn(f"{len(rescaled)} images differ in size from the size their intrinsics were given for; "
                      f"K rescaled to the images: {_names_message(rescaled)}", stacklevel=2)
    paths = [p for _, p, _ in kept]
    names = _view_names(paths, root)
    cams = Cameras(
        viewmats=torch.from_numpy(np.stack([f.viewmat for f, _, _ in kept])),
        Ks=torch.from_numpy(np.stack(Ks)),
        widths=torch.tensor([s[0] for _, _, s in kept]),
        heights=torch.tensor([s[1] for _, _, s in kept]),
        names=names,
    ).downscaled(downscale)

    gaussians_path = find_gaussians(root, parsed.ply_hint)
    points = parsed.points
    if points is None and parsed.ply_hint is not None and parsed.ply_hint.is_file() and parsed.ply_hint != gaussians_path:
        points = read_points_ply(parsed.ply_hint)
    fields = dict(
        root=root, format=parsed.format, cameras=cams, image_paths=paths, downscale=downscale, background=bg,
        depth_paths=_depth_paths(root, kept, names), gaussians=read_ply(gaussians_path) if gaussians_path else None,
        gaussians_path=gaussians_path, masks_dir=root / "masks" if (root / "masks").is_dir() else None,
        points=points, missing_images=missing, extra=dict(parsed.extra),
    )
    distortion = [f.distortion for f, _, _ in kept]
    if any(d is not None for d in distortion):
        coeffs = np.stack([np.zeros(5) if d is None else d for d in distortion])
        return UndistortedSceneRecord(**fields, distortion=coeffs)
    return SceneRecord(**fields)


def _depth_paths(root: Path, kept: list[tuple[FrameSpec, Path, tuple[int, int]]], names: list[str]) -> list[Path] | None:
    paths = [f.depth if f.depth is not None else root / "depth" / f"{n}.npy" for (f, _, _), n in zip(kept, names)]
    present = [p.is_file() for p in paths]
    if all(present):
        return paths
    if any(present) or any(f.depth is not None for f, _, _ in kept):
        absent = [str(p) for p, ok in zip(paths, present) if not ok]
        warnings.warn(f"depth maps are missing for {len(absent)} of {len(paths)} views, so none are used: "
                      f"{_names_message(absent)}", stacklevel=3)
    return None
