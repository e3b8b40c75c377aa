"""``transforms*.json`` parsers: NeRF/Blender, instant-ngp, nerfstudio and the synthetic world.

One reader covers the family, because the files differ only in which keys they use:

- NeRF-synthetic / Blender (``transforms_train.json``): ``camera_angle_x`` only; principal point at
  the image centre; ``file_path`` usually without extension (``./train/r_0``); RGBA images. Their
  default background is white (the NeRF-synthetic convention), any other colour can be chosen.
- instant-ngp / nerfstudio (``transforms.json``): ``fl_x fl_y cx cy w h`` (or ``camera_angle_x/y``),
  distortion ``k1 k2 k3 p1 p2``, any of these overridden per frame, ``aabb_scale``;
  nerfstudio's ``camera_model`` (PINHOLE, OPENCV; fisheye and equirectangular are refused),
  ``depth_file_path`` per frame and ``ply_file_path``.
- the synthetic world (`lego.synthetic`, a ``lego_synth`` key): instant-ngp keys; its
  ``lego_synth.background`` is the scene's default background.

Poses are OpenGL camera-to-world ``transform_matrix`` (4x4 or 3x4; the 3x3 block a rotation, i.e.
orthonormal to within 1e-3 with determinant +1, and a 4x4's last row ``0 0 0 1``) converted with
`lego.scene.cameras.opengl_c2w_to_viewmat`. ``camera_angle_x/y`` are full fields of view in radians,
in (0, pi). ``file_path`` is resolved against the JSON's folder; without an extension .png, .jpg and
.jpeg are tried.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import torch

from lego.errors import SceneError
from lego.scene.cameras import opengl_c2w_to_viewmat
from lego.scene.frames import FrameSpec, ParsedScene
from lego.scene.undistort import DISTORTION_KEYS

__all__ = ["parse_transforms", "IMAGE_SUFFIXES"]

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".PNG", ".JPG", ".JPEG")
_INTRINSIC_KEYS = ("fl_x", "fl_y", "cx", "cy", "camera_angle_x", "camera_angle_y")
_PINHOLE_MODELS = {"PINHOLE", "SIMPLE_PINHOLE", "OPENCV", "SIMPLE_RADIAL", "RADIAL"}
# How far a pose's rotation block may be from orthonormal (max |R^T R - I|). Real exports are
# orthonormal to ~1e-6 (the shared Blender lego and instant-ngp fox scenes); 1e-3 still takes poses
# printed with 4 decimals. Scaled blocks are refused, not tolerated: instant-ngp and nerfstudio keep
# scene scale in separate keys, and everything downstream (viewmats, `Cameras.centers`, depths)
# assumes rigid poses, so a scaled one would load but be silently wrong.
_ROTATION_TOL = 1e-3


def _number(value, what: str, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise SceneError(f"{where}: {what} must be a finite number, got {value!r}")
    return float(value)


def _candidates(root: Path, file_path: str) -> list[Path]:
    p = root / file_path
    if p.suffix in IMAGE_SUFFIXES:
        return [p]
    return [p.with_name(p.name + s) for s in IMAGE_SUFFIXES] + [p]


def _pose(frame: dict, where: str) -> np.ndarray:
    m = frame.get("transform_matrix")
    try:
        c2w = np.asarray(m, dtype=np.float64)
    except (TypeError, ValueError):
        c2w = np.zeros(0)
    if c2w.shape not in ((4, 4), (3, 4)) or not np.isfinite(c2w).all():
        raise SceneError(f"{where}: transform_matrix must be a finite 4x4 (or 3x4) matrix, got {m!r}")
    R = c2w[:3, :3]
    off, det = np.abs(R.T @ R - np.eye(3)).max(), np.linalg.det(R)
    if off > _ROTATION_TOL or det < 0:
        raise SceneError(f"{where}: the 3x3 rotation block of transform_matrix is not a rotation (max |R^T R - I| = "
                         f"{off:.3g}, det = {det:.3g}; a rotation has 0 and +1, within {_ROTATION_TOL}): "
                         "the pose is zero, singular, scaled or mirrored; re-export the poses or remove this frame")
    if c2w.shape == (4, 4) and np.abs(c2w[3] - [0.0, 0.0, 0.0, 1.0]).max() > _ROTATION_TOL:
        raise SceneError(f"{where}: the last row of transform_matrix must be 0 0 0 1, got {c2w[3].tolist()}; "
                         "re-export the poses or remove this frame")
    return opengl_c2w_to_viewmat(torch.from_numpy(c2w)).double().numpy()


def parse_transforms(path: Path) -> ParsedScene:
    """Read a transforms JSON file (see the module docstring) into frames."""
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise SceneError(f"camera file not found: {path}") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise SceneError(f"cannot read {path}: {exc}") from None
    if not isinstance(data, dict) or not isinstance(data.get("frames"), list) or not data["frames"]:
        raise SceneError(f"{path} has no 'frames' list; it is not a transforms.json camera file")
    model = data.get("camera_model", "PINHOLE")
    if model not in _PINHOLE_MODELS:
        raise SceneError(f"{path}: camera_model {model!r} is not supported (only pinhole cameras with "
                         "OpenCV radial-tangential distortion); undistort the images first")
    frames_in = data["frames"]
    uses_focal = any(k in data for k in ("fl_x", "fl_y")) or any(
        isinstance(f, dict) and ("fl_x" in f or "fl_y" in f) for f in frames_in
    )
    if "lego_synth" in data:
        fmt = "lego-synth"
    elif path.name.startswith("transforms_") or not uses_focal:
        fmt = "blender"
    else:
        fmt = "instant-ngp"
    root = path.parent
    frames = []
    for i, frame in enumerate(frames_in):
        where = f"{path} frame {i}"
        if not isinstance(frame, dict) or not isinstance(frame.get("file_path"), str) or not frame["file_path"]:
            raise SceneError(f"{where}: every frame needs a 'file_path' string")
        merged = {**data, **frame}
        intr = {k: _number(merged[k], k, where) for k in _INTRINSIC_KEYS if k in merged}
        for k in ("camera_angle_x", "camera_angle_y"):
            if k in intr and not 0.0 < intr[k] < math.pi:
                raise SceneError(f"{where}: {k} must be the full field of view in radians, between 0 and pi "
                                 f"(exclusive), got {intr[k]}; degrees are not accepted (0.69 rad is about 40 deg)")
        if not any(k in intr for k in ("fl_x", "fl_y", "camera_angle_x", "camera_angle_y")):
            raise SceneError(f"{where}: no focal length (fl_x/fl_y or camera_angle_x/camera_angle_y)")
        size = None
        if "w" in merged and "h" in merged:
            size = (int(round(_number(merged["w"], "w", where))), int(round(_number(merged["h"], "h", where))))
            if size[0] <= 0 or size[1] <= 0:
                raise SceneError(f"{where}: image size w={size[0]} h={size[1]} must be positive")
        if "k4" in merged and _number(merged["k4"], "k4", where) != 0.0:
            raise SceneError(f"{where}: k4 (fisheye/rational distortion) is not supported")
        coeffs = np.array([_number(merged.get(k, 0.0), k, where) for k in DISTORTION_KEYS])
        depth = frame.get("depth_file_path")
        frames.append(FrameSpec(
            label=frame["file_path"], candidates=_candidates(root, frame["file_path"]), viewmat=_pose(frame, where),
            intrinsics=intr, size=size, distortion=coeffs if coeffs.any() else None,
            depth=root / depth if isinstance(depth, str) and depth else None,
        ))
    extra = {k: data[k] for k in ("aabb_scale", "lego_synth", "camera_model") if k in data}
    ply = data.get("ply_file_path")
    if ply is not None and not isinstance(ply, str):
        raise SceneError(f"{path}: ply_file_path must be a path string, got {ply!r}")
    return ParsedScene(
        format=fmt, source=path, frames=frames, ply_hint=root / ply if ply else None,
        default_background=_default_background(fmt, data), extra=extra,
    )


def _default_background(fmt: str, data: dict) -> tuple[float, float, float]:
    """White for NeRF/Blender; the synthetic world's own colour (``lego_synth.background``); else black."""
    if fmt == "blender":
        return (1.0, 1.0, 1.0)
    bg = data.get("lego_synth", {}).get("background") if isinstance(data.get("lego_synth"), dict) else None
    if isinstance(bg, list) and len(bg) == 3 and all(isinstance(c, (int, float)) and 0 <= c <= 1 for c in bg):
        return tuple(float(c) for c in bg)
    return (0.0, 0.0, 0.0)
