"""Surface primitives of the synthetic world and their sampling into flat Gaussians (surfels).

Every part of a synthetic object is a union of simple primitives (boxes, frusta and cylinders,
ellipsoids, tori, elliptic discs), each with a pose in its object's frame (z up, metres). A
primitive is sampled on its *surface* on a jittered parametric grid with cells of about the
requested `spacing` (finer where a dimension is small: a thin tube still gets a few cells around),
so coverage is even and silhouettes are as sharp as the grid. Each sample becomes one flat
anisotropic Gaussian: its two tangent axes follow the grid directions with standard deviations
``TANGENT_SCALE`` times the local cell sizes, its normal axis is ``NORMAL_SCALE`` times the smaller
one. Solids are hollow shells (opaque surfels hide the inside), which is all a renderer or a
depth-based lifting sees.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass, field

import numpy as np

from lego.errors import ConfigError

__all__ = [
    "Primitive", "Box", "Frustum", "Cylinder", "Ellipsoid", "Torus", "Disc", "Surfels",
    "segment", "pose", "aim", "frame", "TANGENT_SCALE", "NORMAL_SCALE",
]

TANGENT_SCALE = 0.6  # tangent std of a surfel / its grid cell: neighbours overlap, no holes
NORMAL_SCALE = 0.08  # normal std / the smaller cell size: surfels are thin discs


@dataclass
class Surfels:
    """Samples of a surface: positions, frames, cell sizes and primitive-local coordinates."""

    points: np.ndarray  # [n, 3] in the frame the primitive was posed into
    normals: np.ndarray  # [n, 3] unit
    tangents: np.ndarray  # [n, 3] unit, orthogonal to the normal: the grid's u direction
    cells: np.ndarray  # [n, 2] grid cell sizes (metres) along u and along normal x u
    local: np.ndarray  # [n, 3] coordinates in the primitive's own frame (for textures)

    def __len__(self) -> int:
        return self.points.shape[0]

    @staticmethod
    def concat(parts: list["Surfels"]) -> "Surfels":
        keys = ("points", "normals", "tangents", "cells", "local")
        return Surfels(*(np.concatenate([getattr(p, k) for p in parts]) for k in keys))

    def transformed(self, T: np.ndarray) -> "Surfels":
        """The samples moved by a rigid 4x4 transform `T` (local coordinates unchanged)."""
        R, t = T[:3, :3], T[:3, 3]
        return Surfels(self.points @ R.T + t, self.normals @ R.T, self.tangents @ R.T, self.cells, self.local)


def pose(translation=(0.0, 0.0, 0.0), yaw: float = 0.0, pitch: float = 0.0, roll: float = 0.0) -> np.ndarray:
    """A rigid 4x4 transform: rotate about x (roll), then y (pitch), then z (yaw), then translate."""
    cx, sx = math.cos(roll), math.sin(roll)
    cy, sy = math.cos(pitch), math.sin(pitch)
    cz, sz = math.cos(yaw), math.sin(yaw)
    Rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    Ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    Rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    T = np.eye(4)
    T[:3, :3] = Rz @ Ry @ Rx
    T[:3, 3] = translation
    return T


def aim(origin, direction) -> np.ndarray:
    """A rigid 4x4 transform placing a primitive's frame at `origin` with its +z along `direction`."""
    d = np.asarray(direction, float)
    norm = np.linalg.norm(d)
    if not norm > 0:
        raise ConfigError(f"aim direction must be non-zero, got {d.tolist()}")
    d = d / norm
    a = np.array([1.0, 0.0, 0.0]) if abs(d[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(a, d)
    x /= np.linalg.norm(x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, np.cross(d, x), d], axis=1)
    T[:3, 3] = origin
    return T


def frame(origin, x_axis, z_axis) -> np.ndarray:
    """A rigid 4x4 transform with its +z along `z_axis` and +x along `x_axis` (made orthogonal)."""
    z = np.asarray(z_axis, float)
    z = z / np.linalg.norm(z)
    x = np.asarray(x_axis, float) - np.dot(x_axis, z) * z
    if not np.linalg.norm(x) > 1e-9:
        raise ConfigError(f"frame axes {np.asarray(x_axis).tolist()} and {z.tolist()} are parallel")
    x = x / np.linalg.norm(x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, np.cross(z, x), z], axis=1)
    T[:3, 3] = origin
    return T


def _count(length: float, spacing: float, minimum: int = 2) -> int:
    return max(minimum, int(math.ceil(length / spacing)))


def _grid(nu: int, nv: int, rng: np.random.Generator, jitter: float = 0.3) -> tuple[np.ndarray, np.ndarray]:
    """Cell centres of an nu x nv grid in [0, 1]^2, jittered by up to `jitter` of a cell."""
    u, v = np.meshgrid((np.arange(nu) + 0.5) / nu, (np.arange(nv) + 0.5) / nv, indexing="ij")
    u = u.reshape(-1) + rng.uniform(-jitter, jitter, nu * nv) / nu
    v = v.reshape(-1) + rng.uniform(-jitter, jitter, nu * nv) / nv
    return np.clip(u, 0, 1), np.clip(v, 0, 1)


def _circumferential(th: np.ndarray) -> np.ndarray:
    return np.stack([-np.sin(th), np.cos(th), np.zeros_like(th)], 1)


@dataclass
class Primitive(ABC):
    """Base of all primitives: a pose (primitive frame -> part/object frame)."""

    T: np.ndarray = field(default_factory=lambda: np.eye(4), kw_only=True)  # [4, 4]

    @abstractmethod
    def area(self) -> float:
        """Surface area in square metres."""

    @abstractmethod
    def _sample_local(self, spacing: float, rng: np.random.Generator) -> Surfels:
        """Samples in the primitive's own frame (normals and tangents may be unnormalised)."""

    def sample(self, spacing: float, rng: np.random.Generator) -> Surfels:
        """Surface samples with cells of about `spacing` metres, posed by `T`."""
        if not spacing > 0:
            raise ConfigError(f"sampling spacing must be > 0, got {spacing}")
        s = self._sample_local(spacing, rng)
        n = s.normals / np.linalg.norm(s.normals, axis=1, keepdims=True).clip(1e-12)
        t = s.tangents - (s.tangents * n).sum(1, keepdims=True) * n
        t = t / np.linalg.norm(t, axis=1, keepdims=True).clip(1e-12)
        return Surfels(s.points, n, t, np.maximum(s.cells, 1e-5), s.points.copy()).transformed(self.T)

    def _check(self, **sizes: float) -> None:
        for name, value in sizes.items():
            if not value > 0:
                raise ConfigError(f"{type(self).__name__}.{name} must be > 0, got {value}")


def _pack(points, normals, tangents, du, dv) -> Surfels:
    n = len(points)
    cells = np.column_stack([np.broadcast_to(du, n), np.broadcast_to(dv, n)]).astype(float)
    return Surfels(points, normals, tangents, cells, points)


@dataclass
class Box(Primitive):
    """An axis-aligned box centred at the origin; `skip` names faces left out (e.g. "-z" = bottom)."""

    size: tuple[float, float, float]
    skip: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        self._check(sx=self.size[0], sy=self.size[1], sz=self.size[2])

    def _faces(self):
        for axis in range(3):
            for sign in (-1, 1):
                if ("-" if sign < 0 else "+") + "xyz"[axis] not in self.skip:
                    a, b = [i for i in range(3) if i != axis]
                    yield axis, sign, a, b

    def area(self) -> float:
        return sum(self.size[a] * self.size[b] for _, _, a, b in self._faces())

    def _sample_local(self, spacing, rng):
        h = np.asarray(self.size, float) / 2
        out = []
        for axis, sign, a, b in self._faces():
            nu, nv = _count(2 * h[a], spacing), _count(2 * h[b], spacing)
            u, v = _grid(nu, nv, rng)
            p = np.zeros((len(u), 3))
            p[:, a], p[:, b], p[:, axis] = (u * 2 - 1) * h[a], (v * 2 - 1) * h[b], sign * h[axis]
            n, t = np.zeros_like(p), np.zeros_like(p)
            n[:, axis], t[:, a] = sign, 1.0
            out.append(_pack(p, n, t, 2 * h[a] / nu, 2 * h[b] / nv))
        return Surfels.concat(out)


def _disc(rx: float, ry: float, spacing: float, rng: np.random.Generator, z: float, nz: float) -> Surfels:
    """Jittered concentric-ring samples of an ellipse (semi-axes rx, ry) in the plane at height z."""
    r_mean = math.sqrt(rx * ry)
    rings = _count(r_mean, spacing, 1)
    dr = 1.0 / (rings + 0.5)
    perimeter = math.pi * (3 * (rx + ry) - math.sqrt((3 * rx + ry) * (rx + 3 * ry)))  # Ramanujan
    pts, tan, du = [np.zeros((1, 2))], [np.array([0.0])], [np.array([r_mean * dr])]
    for k in range(1, rings + 1):
        n = _count(k * dr * perimeter, spacing, 5)
        th = (np.arange(n) + rng.uniform(-0.3, 0.3, n)) / n * 2 * math.pi + rng.uniform(0, 2 * math.pi)
        rr = k * dr + rng.uniform(-0.2, 0.2, n) * dr
        pts.append(np.stack([rx * rr * np.cos(th), ry * rr * np.sin(th)], 1))
        tan.append(th)
        du.append(np.full(n, k * dr * perimeter / n))
    p2, th, du_all = np.concatenate(pts), np.concatenate(tan), np.concatenate(du)
    p = np.column_stack([p2, np.full(len(p2), z)])
    normals = np.tile([0.0, 0.0, nz], (len(p), 1))
    tangents = np.stack([-rx * np.sin(th), ry * np.cos(th), np.zeros_like(th)], 1)
    return _pack(p, normals, tangents, du_all, r_mean * dr)


@dataclass
class Frustum(Primitive):
    """A truncated cone along +z from z=0 (radius r0) to z=height (radius r1), optional caps."""

    r0: float
    r1: float
    height: float
    bottom: bool = True
    top: bool = False

    def __post_init__(self) -> None:
        self._check(radius=max(self.r0, self.r1), height=self.height)
        if min(self.r0, self.r1) < 0:
            raise ConfigError(f"Frustum radii must be >= 0, got {self.r0}, {self.r1}")

    def area(self) -> float:
        side = math.pi * (self.r0 + self.r1) * math.hypot(self.r1 - self.r0, self.height)
        return side + self.bottom * math.pi * self.r0**2 + self.top * math.pi * self.r1**2

    def _sample_local(self, spacing, rng):
        slant = math.hypot(self.r1 - self.r0, self.height)
        nu = _count(2 * math.pi * max(self.r0, self.r1), spacing, 4)
        nv = _count(slant, spacing)
        u, v = _grid(nu, nv, rng)
        th = u * 2 * math.pi
        r = self.r0 + (self.r1 - self.r0) * v
        p = np.stack([r * np.cos(th), r * np.sin(th), v * self.height], 1)
        # outward normal of a cone side: radial component `height`, axial component r0 - r1
        n = np.stack([self.height * np.cos(th), self.height * np.sin(th), np.full_like(th, self.r0 - self.r1)], 1)
        out = [_pack(p, n, _circumferential(th), np.maximum(2 * math.pi * r / nu, 1e-4), slant / nv)]
        for on, radius, z, nz in ((self.bottom, self.r0, 0.0, -1.0), (self.top, self.r1, self.height, 1.0)):
            if on and radius > 0:
                out.append(_disc(radius, radius, spacing, rng, z, nz))
        return Surfels.concat(out)


def Cylinder(radius: float, height: float, bottom: bool = True, top: bool = True, T: np.ndarray | None = None) -> Frustum:
    """A cylinder along +z from z=0 to z=height (a frustum with equal radii)."""
    return Frustum(radius, radius, height, bottom, top, T=np.eye(4) if T is None else T)


@dataclass
class Disc(Primitive):
    """A flat elliptic disc in the z=0 plane, semi-axes rx, ry, normal +z (petals, leaves, labels)."""

    rx: float
    ry: float

    def __post_init__(self) -> None:
        self._check(rx=self.rx, ry=self.ry)

    def area(self) -> float:
        return math.pi * self.rx * self.ry

    def _sample_local(self, spacing, rng):
        return _disc(self.rx, self.ry, spacing, rng, 0.0, 1.0)


@dataclass
class Ellipsoid(Primitive):
    """An ellipsoid centred at the origin with semi-axes (a, b, c); `zmin` (-1..1, share of c) cuts
    off the part below (a dome when zmin = 0)."""

    radii: tuple[float, float, float]
    zmin: float = -1.0

    def __post_init__(self) -> None:
        self._check(a=self.radii[0], b=self.radii[1], c=self.radii[2])
        if not -1.0 <= self.zmin < 1.0:
            raise ConfigError(f"Ellipsoid.zmin must be in [-1, 1), got {self.zmin}")

    def area(self) -> float:  # Knud Thomsen's approximation, scaled by the kept height share
        a, b, c = self.radii
        p = 1.6075
        full = 4 * math.pi * (((a * b) ** p + (a * c) ** p + (b * c) ** p) / 3) ** (1 / p)
        return full * (1 - self.zmin) / 2

    def _sample_local(self, spacing, rng):
        radii = np.asarray(self.radii, float)
        phi_max = math.acos(self.zmin)
        rows = _count(phi_max * radii.max(), spacing, 3)
        dv = phi_max * radii.max() / rows
        unit, ths, dus = [], [], []
        for i in range(rows):
            phi = (i + 0.5 + rng.uniform(-0.2, 0.2)) / rows * phi_max
            ring = math.sin(phi) * radii[:2].max()
            n = _count(2 * math.pi * ring, spacing, 3)
            th = (np.arange(n) + rng.uniform(-0.3, 0.3, n)) / n * 2 * math.pi + rng.uniform(0, 2 * math.pi)
            unit.append(np.stack([np.sin(phi) * np.cos(th), np.sin(phi) * np.sin(th), np.full(n, math.cos(phi))], 1))
            ths.append(th)
            dus.append(np.full(n, max(2 * math.pi * ring / n, 1e-4)))
        u = np.concatenate(unit)
        th = np.concatenate(ths)
        return _pack(u * radii, u / radii, _circumferential(th) * radii, np.concatenate(dus), dv)


@dataclass
class Torus(Primitive):
    """A torus in the xy plane: major radius R, tube radius r, the arc ``[a0, a1]`` (radians) of it."""

    R: float
    r: float
    arc: tuple[float, float] = (0.0, 2 * math.pi)

    def __post_init__(self) -> None:
        self._check(R=self.R, r=self.r, arc=self.arc[1] - self.arc[0])

    def area(self) -> float:
        return (self.arc[1] - self.arc[0]) * self.R * 2 * math.pi * self.r

    def _sample_local(self, spacing, rng):
        a0, a1 = self.arc
        nu = _count((a1 - a0) * (self.R + self.r), spacing)
        nv = _count(2 * math.pi * self.r, spacing, 4)
        u, v = _grid(nu, nv, rng)
        th, ph = a0 + u * (a1 - a0), v * 2 * math.pi
        n = np.stack([np.cos(ph) * np.cos(th), np.cos(ph) * np.sin(th), np.sin(ph)], 1)
        centre = np.stack([self.R * np.cos(th), self.R * np.sin(th), np.zeros_like(th)], 1)
        du = (a1 - a0) * (self.R + self.r * np.cos(ph)) / nu
        return _pack(centre + self.r * n, n, _circumferential(th), du, 2 * math.pi * self.r / nv)


def segment(p0, p1, radius: float, caps: bool = True) -> Frustum:
    """A cylinder of `radius` from point p0 to point p1 (tubes of a bicycle frame, stems, spokes)."""
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    length = float(np.linalg.norm(p1 - p0))
    if not length > 0:
        raise ConfigError(f"segment from {p0.tolist()} to {p1.tolist()} has zero length")
    return Cylinder(radius, length, caps, caps, T=aim(p0, p1 - p0))
