"""Camera rigs made from a Gaussian field, for a field that comes without cameras (a bare PLY).

A heuristic, the paper has no such step: it starts from a trained field, cameras included.

- `field_frame`: the field's centre (median of the Gaussian centres), its "up" (the direction of
  least spread: the ground plane of most captures spans the two others; its sign chosen so that up
  points along -y when that axis dominates, as in COLMAP/INRIA captures, and along +z or +x
  otherwise), its major axis and radius (75th-percentile distance to the centre).
- `detect_capture`: was the field captured by walking around it (``orbit``) or from its middle
  (``inside``, a room)? Inside-out when the splats surround the centre on all six sides of the
  field's frame (each holds at least `MIN_SIDE_SHARE` of them) *and* the centre is hollow: the 5th
  percentile of the distances to the centre is at least `MIN_HOLLOW` of their median (a room's
  splats lie on its walls, floor and ceiling; an object, and the ground and background around it,
  put splats at the centre). Geometry alone cannot tell a room from a closed object's surface seen
  from nowhere else: ``--cameras orbit|inside`` overrides the guess.
- `orbit_rig`: views on a circle around the up axis through the centre, alternately 25 and 45
  degrees above the ground plane, looking at the centre from far enough for the radius to fit the
  field of view (view 0 across the major axis).
- `inside_rig`: views from the centre, turning about the up axis, alternately 15 degrees below and
  20 degrees above the horizon, with a wider field of view (90 degrees across).
- `file_cameras`: the cameras of a transforms.json (instant-ngp / nerfstudio / Blender), with no
  images needed: their size is the file's ``w``/``h``, else `size`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import Tensor

from lego.errors import ConfigError, SceneError
from lego.scene.cameras import Cameras, look_at
from lego.scene.gaussians import Gaussians

__all__ = ["CAPTURES", "MIN_SIDE_SHARE", "MIN_HOLLOW", "FieldFrame", "CaptureGuess", "field_frame",
           "detect_capture", "orbit_rig", "inside_rig", "file_cameras", "rig_cameras", "aim"]

CAPTURES = ("orbit", "inside")
MIN_SIDE_SHARE = 0.02  # least share of the splats on each of the six sides of the centre for "inside"
MIN_HOLLOW = 0.5  # least ratio of the 5th-percentile to the median distance to the centre for "inside"
ORBIT_FOV_DEG, INSIDE_FOV_DEG = 60.0, 90.0


@dataclass(frozen=True)
class FieldFrame:
    center: Tensor  # [3] float64
    up: Tensor  # [3] unit
    major: Tensor  # [3] unit, orthogonal to up
    radius: float  # 75th-percentile distance of the centres to `center`


def field_frame(gaussians: Gaussians) -> FieldFrame:
    """The centre, up, major axis and radius of a field (see the module docstring)."""
    if len(gaussians) == 0:
        raise ConfigError("cannot place cameras around an empty Gaussian field")
    means = gaussians.means.detach().double().cpu()
    center = means.median(dim=0).values
    offsets = means - center
    radius = float(torch.quantile(offsets.norm(dim=-1), 0.75)) if len(means) > 1 else 1.0
    if len(means) >= 3:
        _, _, V = torch.linalg.svd(offsets - offsets.mean(0), full_matrices=False)
        major, up = V[0], V[2]
    else:
        major, up = torch.tensor([1.0, 0, 0], dtype=torch.float64), torch.tensor([0, 0, 1.0], dtype=torch.float64)
    axis = int(up.abs().argmax())
    if (axis == 1 and up[1] > 0) or (axis != 1 and up[axis] < 0):
        up = -up
    return FieldFrame(center, up, major, max(radius, 1e-3))


@dataclass(frozen=True)
class CaptureGuess:
    kind: str  # "orbit" | "inside"
    side_shares: tuple[float, ...]  # [6] share of the splats on each side (+-major, +-minor, +-up)
    hollow: float  # 5th-percentile / median distance to the centre

    def reason(self) -> str:
        sides = sum(s >= MIN_SIDE_SHARE for s in self.side_shares)
        return (f"the splats fill {sides} of the 6 sides around their centre (each needs >= {MIN_SIDE_SHARE:.0%}) "
                f"and the 5th-percentile distance to it is {self.hollow:.2f} of the median (hollow from "
                f"{MIN_HOLLOW})")


def detect_capture(gaussians: Gaussians, frame: FieldFrame | None = None) -> CaptureGuess:
    """Guess whether `gaussians` was captured around it or from inside (see the module docstring)."""
    frame = frame or field_frame(gaussians)
    offsets = gaussians.means.detach().double().cpu() - frame.center
    axes = torch.stack([frame.major, torch.linalg.cross(frame.up, frame.major), frame.up])  # [3, 3]
    coords = offsets @ axes.T  # [N, 3]
    dominant = coords.abs().argmax(dim=1)
    side = 2 * dominant + (coords.gather(1, dominant[:, None])[:, 0] < 0).long()
    shares = torch.bincount(side, minlength=6).double() / max(len(coords), 1)
    dist = offsets.norm(dim=-1)
    median = float(dist.median()) if len(dist) else 0.0
    hollow = float(torch.quantile(dist, 0.05)) / median if median > 0 else 0.0
    inside = bool((shares >= MIN_SIDE_SHARE).all()) and hollow >= MIN_HOLLOW
    return CaptureGuess("inside" if inside else "orbit", tuple(round(float(s), 4) for s in shares), round(hollow, 4))


def _intrinsics(width: int, height: int, fov_x_deg: float) -> Tensor:
    fx = 0.5 * width / math.tan(math.radians(fov_x_deg) / 2)
    return torch.tensor([[fx, 0.0, width / 2], [0.0, fx, height / 2], [0.0, 0.0, 1.0]])


def _cameras(viewmats: list[Tensor], K: Tensor, width: int, height: int) -> Cameras:
    n = len(viewmats)
    return Cameras(torch.stack(viewmats), K.expand(n, 3, 3).clone(), torch.full((n,), width),
                   torch.full((n,), height), [f"view_{i:04d}" for i in range(n)])


def _check_rig(n_views: int, width: int, height: int) -> None:
    if isinstance(n_views, bool) or not isinstance(n_views, int) or n_views < 1:
        raise ConfigError(f"a camera rig needs at least one view, got {n_views!r}")
    if width < 1 or height < 1:
        raise ConfigError(f"image size must be positive, got {width}x{height}")


def orbit_rig(gaussians: Gaussians, n_views: int, width: int, height: int,
              frame: FieldFrame | None = None) -> Cameras:
    """`n_views` cameras around the field, looking at its centre (see the module docstring)."""
    _check_rig(n_views, width, height)
    f = frame or field_frame(gaussians)
    side = torch.linalg.cross(f.up, f.major)
    side = side / side.norm()
    ahead = torch.linalg.cross(side, f.up)  # completes (side, ahead, up)
    K = _intrinsics(width, height, ORBIT_FOV_DEG)
    half_fov = math.atan(0.5 * min(width, height) / float(K[0, 0]))
    dist = 1.1 * f.radius / math.sin(half_fov)
    views = []
    for i in range(n_views):
        az, el = 2 * math.pi * i / n_views, math.radians(25.0 if i % 2 == 0 else 45.0)
        horizontal = math.cos(az) * side + math.sin(az) * ahead
        eye = f.center + dist * (math.cos(el) * horizontal + math.sin(el) * f.up)
        views.append(look_at(eye, f.center, f.up))
    return _cameras(views, K, width, height)


def inside_rig(gaussians: Gaussians, n_views: int, width: int, height: int,
               frame: FieldFrame | None = None) -> Cameras:
    """`n_views` cameras at the field's centre, looking out all around (see the module docstring)."""
    _check_rig(n_views, width, height)
    f = frame or field_frame(gaussians)
    side = torch.linalg.cross(f.up, f.major)
    side = side / side.norm()
    views = []
    for i in range(n_views):
        az, pitch = 2 * math.pi * i / n_views, math.radians(-15.0 if i % 2 == 0 else 20.0)
        forward = math.cos(pitch) * (math.cos(az) * f.major + math.sin(az) * side) + math.sin(pitch) * f.up
        views.append(look_at(f.center, f.center + forward, f.up))
    return _cameras(views, _intrinsics(width, height, INSIDE_FOV_DEG), width, height)


def file_cameras(path: str | Path, size: tuple[int, int] | None = None) -> Cameras:
    """The cameras a transforms.json lists, sized by its ``w``/``h`` (else `size`); no image is read.
    View names are the stems of the frames' ``file_path``."""
    from lego.scene.loaders import frame_intrinsics
    from lego.scene.transforms import parse_transforms

    path = Path(path)
    if path.suffix != ".json" or not path.is_file():
        raise ConfigError(f"--cameras {path}: give orbit, inside or an existing transforms.json")
    parsed = parse_transforms(path)
    if not parsed.frames:
        raise SceneError(f"{path} lists no frames")
    viewmats, Ks, sizes = [], [], []
    for frame in parsed.frames:
        wh = frame.size or size
        if wh is None:
            raise ConfigError(f"{path} gives no image size (w, h) for {frame.label}: pass --size WIDTHxHEIGHT")
        K, _ = frame_intrinsics(frame, wh, f"{path} ({frame.label})")
        viewmats.append(torch.from_numpy(frame.viewmat))
        Ks.append(torch.from_numpy(K))
        sizes.append(wh)
    names = [Path(f.label).stem for f in parsed.frames]
    if len(set(names)) != len(names):
        names = [f"view_{i:04d}" for i in range(len(names))]
    return Cameras(torch.stack(viewmats), torch.stack(Ks), torch.tensor([s[0] for s in sizes]),
                   torch.tensor([s[1] for s in sizes]), names)


def rig_cameras(gaussians: Gaussians, cameras: str = "auto", *, n_views: int = 24,
                size: tuple[int, int] = (640, 480)) -> tuple[Cameras, str]:
    """(cameras, how they were made) for ``--cameras auto|orbit|inside|FILE``; ``auto`` detects the
    capture (`detect_capture`) and says why in the description."""
    if cameras in ("auto", *CAPTURES):
        frame = field_frame(gaussians)
        kind, why = cameras, "as asked (--cameras)"
        if cameras == "auto":
            guess = detect_capture(gaussians, frame)
            kind, why = guess.kind, f"detected: {guess.reason()}; --cameras orbit|inside overrides"
        make = orbit_rig if kind == "orbit" else inside_rig
        what = "an orbit around the field" if kind == "orbit" else "inside-out from the field's centre"
        return make(gaussians, n_views, *size, frame=frame), f"{kind} ({what}, {n_views} views, {why})"
    cams = file_cameras(cameras, size)
    return cams, f"file ({len(cams)} views from {cameras})"


def aim(viewmat: Tensor, up: Tensor, *, eye: Tensor | None = None, target: Tensor | None = None,
        center: Tensor | None = None) -> Tensor:
    """`viewmat` ``[4, 4]`` moved to `eye` and/or turned to `target` (``--from``/``--look-at``). With
    only `eye`, the camera looks at `center` (the field's), or along its old direction when it stands
    there; with only `target`, it stays where it is."""
    viewmat = viewmat.double()
    R, t = viewmat[:3, :3], viewmat[:3, 3]
    old_eye, forward = -R.T @ t, R[2]
    eye = old_eye if eye is None else torch.as_tensor(eye, dtype=torch.float64)
    if target is None:
        target = center if center is not None and float((eye - center).norm()) > 1e-9 else eye + forward
    target = torch.as_tensor(target, dtype=torch.float64)
    if float((target - eye).norm()) < 1e-9:
        raise ConfigError("--from and --look-at are the same point: the camera needs a direction to look in")
    return look_at(eye, target, up)
