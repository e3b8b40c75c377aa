"""INRIA 3D Gaussian Splatting PLY files: `read_ply` and `write_ply`.

The format (Kerbl et al. 2023, the reference implementation's ``save_ply``): one ``vertex`` element
with float properties ``x y z``, ``f_dc_0..2`` (degree-0 SH), ``f_rest_0..(3*(K-1)-1)`` (higher SH,
stored channel-major: all R coefficients, then G, then B), ``opacity`` (logit), ``scale_0..2`` (log),
``rot_0..3`` (quaternion w x y z, not necessarily unit). Usually also ``nx ny nz`` (zeros).

Reading accepts binary little/big endian and ASCII, keeps every other vertex property in
``Gaussians.extras`` (float32 for float and 8/16-bit integer properties, float64 for double, int64
for 32-bit integers, so nothing is rounded), applies the activations (sigmoid, exp, normalised
quaternion) in float64 and stores float32. Other elements (faces, ...) are ignored. Malformed files
(bad header, truncated data, missing properties, NaN or infinite values, zero quaternions, log-scales
whose size overflows float32) raise `PlyError` naming the file and the problem.

Round trip: `read_ply` remembers the stored (pre-activation) values of the Gaussians it returns;
`write_ply` writes those exact values, in the file's property order, for every field that has not been
replaced or modified in place since, so file -> `read_ply` -> `write_ply` is bit-identical in every
value. Fields computed in memory are written as float32 ``logit``/``log`` of the activated values, so
memory -> file -> memory is exact only up to float32 rounding of those (relative error ~1e-6).
Writing is binary little endian, atomic (a temporary file renamed into place), and rejects
non-finite values or non-positive scales before anything is written.
"""

from __future__ import annotations

import os
import re
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from lego.errors import PlyError
from lego.scene.gaussians import Gaussians
from lego.scene.record import PointCloud

__all__ = ["read_ply", "write_ply", "ply_subset", "read_points_ply", "ply_vertex_properties", "is_gaussian_ply", "REQUIRED_PROPERTIES"]

REQUIRED_PROPERTIES = (
    "x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2", "opacity",
    "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3",
)

_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}
_PLY_NAME = {"i1": "char", "u1": "uchar", "i2": "short", "u2": "ushort", "i4": "int", "u4": "uint",
             "f4": "float", "f8": "double"}
_EXTRA_DTYPE = {"i1": torch.float32, "u1": torch.float32, "i2": torch.float32, "u2": torch.float32,
                "i4": torch.int64, "u4": torch.int64, "f4": torch.float32, "f8": torch.float64}
_SH_REST = {0: 0, 9: 1, 24: 2, 45: 3}  # number of f_rest properties -> SH degree
_MAX_LOG_SCALE = float(np.log(np.finfo(np.float32).max))  # ~88.7: exp of a larger log-scale is inf in float32


@dataclass
class _Element:
    name: str
    count: int
    props: list[tuple[str, str]]  # (name, numpy type code); list properties are refused when read
    has_list: bool = False


@dataclass
class _Source:
    """The stored values behind the fields of Gaussians returned by `read_ply`."""

    tensors: dict[str, tuple[torch.Tensor, int]]  # field -> (the tensor returned, its _version then)
    raw: dict[str, np.ndarray]  # property name -> stored values
    order: list[tuple[str, str]]  # the file's vertex properties (name, type code) in order


def _parse_header(path: Path, buf: bytes) -> tuple[str, list[_Element], int]:
    if not buf.startswith(b"ply"):
        raise PlyError(f"{path} is not a PLY file (it does not start with 'ply')")
    m = re.search(rb"end_header\r?\n", buf[:1 << 20])
    if m is None:
        raise PlyError(f"{path}: PLY header has no 'end_header' line (truncated or not a PLY file)")
    fmt, elements = None, []
    for lineno, raw_line in enumerate(buf[: m.start()].decode("ascii", "replace").splitlines()[1:], start=2):
        words = raw_line.split()
        if not words or words[0] in ("comment", "obj_info"):
            continue
        if words[0] == "format" and len(words) >= 2:
            fmt = words[1]
        elif words[0] == "element" and len(words) == 3 and words[2].isdigit():
            elements.append(_Element(words[1], int(words[2]), []))
        elif words[0] == "property" and elements and len(words) == 3 and words[1] in _TYPES:
            elements[-1].props.append((words[2], _TYPES[words[1]]))
        elif words[0] == "property" and elements and len(words) == 5 and words[1] == "list":
            elements[-1].has_list = True
        else:
            raise PlyError(f"{path}: cannot parse PLY header line {lineno}: {raw_line.strip()!r}")
    if fmt not in ("binary_little_endian", "binary_big_endian", "ascii"):
        raise PlyError(f"{path}: unsupported or missing PLY format {fmt!r} "
                       "(expected binary_little_endian, binary_big_endian or ascii)")
    return fmt, elements, m.end()


def _read_vertices(path: Path, buf: bytes, fmt: str, elements: list[_Element], offset: int) -> np.ndarray:
    names = [e.name for e in elements]
    if "vertex" not in names:
        raise PlyError(f"{path}: PLY file has no 'vertex' element (elements: {', '.join(names) or 'none'})")
    vi = names.index("vertex")
    vertex = elements[vi]
    if vertex.has_list:
        raise PlyError(f"{path}: the vertex element has a list property; a Gaussian PLY has only scalar properties")
    dup = {n for n, _ in vertex.props if [p for p, _ in vertex.props].count(n) > 1}
    if dup:
        raise PlyError(f"{path}: vertex properties listed twice: {', '.join(sorted(dup))}")
    if fmt == "ascii":
        return _read_ascii(path, buf[offset:], elements[:vi], vertex)
    endian = "<" if fmt == "binary_little_endian" else ">"
    for e in elements[:vi]:
        if e.has_list:
            raise PlyError(f"{path}: element {e.name!r} before the vertices has list properties; cannot skip it")
        offset += e.count * np.dtype([(n, endian + t) for n, t in e.props]).itemsize
    dtype = np.dtype([(n, endian + t) for n, t in vertex.props])
    need = vertex.count * dtype.itemsize
    have = len(buf) - offset
    if have < need:
        raise PlyError(
            f"{path} is truncated: {vertex.count} vertices need {need} bytes of data, the file holds {max(have, 0)}"
        )
    return np.frombuffer(buf, dtype=dtype, count=vertex.count, offset=offset)


def _read_ascii(path: Path, body: bytes, before: list[_Element], vertex: _Element) -> np.ndarray:
    lines = body.decode("ascii", "replace").splitlines()
    skip = 0
    for e in before:
        skip += e.count
    rows = lines[skip : skip + vertex.count]
    n_props = len(vertex.props)
    values = []
    for i, line in enumerate(rows):
        words = line.split()
        if len(words) != n_props:
            raise PlyError(f"{path}: ASCII vertex {i} has {len(words)} values, expected {n_props}")
        values.append(words)
    if len(values) < vertex.count:
        raise PlyError(f"{path} is truncated: the header declares {vertex.count} vertices, the file holds {len(values)}")
    out = np.empty(vertex.count, dtype=[(n, t) for n, t in vertex.props])
    try:
        table = np.array(values, dtype=np.float64).reshape(vertex.count, n_props)
    except ValueError as exc:
        raise PlyError(f"{path}: non-numeric value in ASCII vertex data ({exc})") from None
    for j, (name, _) in enumerate(vertex.props):
        out[name] = table[:, j]
    return out


def _check_properties(path: Path, names: list[str]) -> int:
    missing = [p for p in REQUIRED_PROPERTIES if p not in names]
    if missing:
        raise PlyError(
            f"{path} is not a 3D Gaussian Splatting PLY: missing vertex properties {', '.join(missing)} "
            f"(found: {', '.join(names)})"
        )
    rest = [n for n in names if n.startswith("f_rest_")]
    if len(rest) not in _SH_REST or set(rest) != {f"f_rest_{i}" for i in range(len(rest))}:
        raise PlyError(
            f"{path}: {len(rest)} f_rest_* properties; expected f_rest_0..f_rest_(n-1) with n in 0, 9, 24, 45 "
            "(SH degree 0..3)"
        )
    return _SH_REST[len(rest)]


def _check_finite(path: Path, data: np.ndarray) -> None:
    for name in data.dtype.names:
        col = data[name]
        if col.dtype.kind == "f":
            bad = ~np.isfinite(col)
            if bad.any():
                raise PlyError(
                    f"{path}: property {name!r} has {int(bad.sum())} NaN or infinite values "
                    f"(first at vertex {int(np.argmax(bad))})"
                )


def _read_bytes(path: Path, limit: int = -1) -> bytes:
    try:
        with open(path, "rb") as fh:
            return fh.read(limit)
    except FileNotFoundError:
        raise PlyError(f"PLY file not found: {path}") from None
    except OSError as exc:
        raise PlyError(f"cannot read PLY file {path}: {exc}") from None


def ply_vertex_properties(path: str | Path) -> list[str]:
    """The vertex property names of a PLY file (reads only its header)."""
    path = Path(path)
    _, elements, _ = _parse_header(path, _read_bytes(path, 1 << 20))
    return [n for e in elements if e.name == "vertex" for n, _ in e.props]


def is_gaussian_ply(path: str | Path) -> bool:
    """True when the PLY's vertices have every 3DGS property (False for a plain point cloud)."""
    return set(REQUIRED_PROPERTIES) <= set(ply_vertex_properties(path))


def read_points_ply(path: str | Path) -> PointCloud:
    """A plain point-cloud PLY (``x y z`` and optional ``red green blue``) as a `PointCloud`.

    Integer colours are divided by their type's maximum (255 for uchar); float colours are kept;
    points without colour are grey (0.5).
    """
    path = Path(path)
    buf = _read_bytes(path)
    fmt, elements, offset = _parse_header(path, buf)
    data = _read_vertices(path, buf, fmt, elements, offset)
    names = data.dtype.names
    missing = [p for p in ("x", "y", "z") if p not in names]
    if missing:
        raise PlyError(f"{path}: point cloud lacks vertex properties {', '.join(missing)}")
    _check_finite(path, data[["x", "y", "z"]])
    xyz = np.stack([data[c].astype(np.float32) for c in ("x", "y", "z")], axis=-1)
    if all(c in names for c in ("red", "green", "blue")):
        cols = [data[c] for c in ("red", "green", "blue")]
        scale = float(np.iinfo(cols[0].dtype).max) if cols[0].dtype.kind in "iu" else 1.0
        rgb = np.stack([c.astype(np.float32) / scale for c in cols], axis=-1)
    else:
        rgb = np.full_like(xyz, 0.5)
    return PointCloud(xyz=xyz, rgb=rgb)


def read_ply(path: str | Path) -> Gaussians:
    """Read an INRIA 3DGS PLY file as activated `Gaussians` (see the module docstring)."""
    path = Path(path)
    buf = _read_bytes(path)
    fmt, elements, offset = _parse_header(path, buf)
    data = _read_vertices(path, buf, fmt, elements, offset)
    names = list(data.dtype.names)
    degree = _check_properties(path, names)
    _check_finite(path, data)

    def col(name: str) -> np.ndarray:
        return np.ascontiguousarray(data[name]).astype(data[name].dtype.newbyteorder("="))

    def f64(*cols: str) -> np.ndarray:
        return np.stack([col(c).astype(np.float64) for c in cols], axis=-1)

    n = len(data)
    q = f64("rot_0", "rot_1", "rot_2", "rot_3")
    qn = np.linalg.norm(q, axis=-1, keepdims=True)
    if (qn == 0).any():
        raise PlyError(f"{path}: {int((qn == 0).sum())} Gaussians have a zero quaternion rot_0..3 "
                       f"(first at vertex {int(np.argmax(qn[:, 0] == 0))})")
    n_rest = (degree + 1) ** 2 - 1
    dc = f64("f_dc_0", "f_dc_1", "f_dc_2")[:, None, :]
    rest = np.zeros((n, 0, 3))
    if n_rest:
        rest = f64(*(f"f_rest_{i}" for i in range(3 * n_rest))).reshape(n, 3, n_rest).transpose(0, 2, 1)
    log_scales = f64("scale_0", "scale_1", "scale_2")
    too_big = (log_scales > _MAX_LOG_SCALE).any(axis=1)
    if too_big.any():
        raise PlyError(f"{path}: {int(too_big.sum())} Gaussians have a log-scale scale_0..2 above "
                       f"{_MAX_LOG_SCALE:.1f}, a size beyond float32 (first at vertex {int(np.argmax(too_big))}): "
                       "the file is not a trained field")
    t = lambda a: torch.from_numpy(np.ascontiguousarray(a, dtype=np.float32))  # noqa: E731
    known = set(REQUIRED_PROPERTIES) | {f"f_rest_{i}" for i in range(3 * n_rest)}
    types = {name: data.dtype[name].str[1:] for name in names}
    extras = {
        name: torch.from_numpy(col(name).astype(np.float64)).to(_EXTRA_DTYPE[types[name]])
        if types[name] != "f4" else torch.from_numpy(col(name))
        for name in names if name not in known
    }
    with np.errstate(over="ignore"):  # a logit below -709: exp is inf and the opacity exactly 0
        opacities = 1.0 / (1.0 + np.exp(-col("opacity").astype(np.float64)))
    g = Gaussians(
        means=t(f64("x", "y", "z")),
        quats=t(q / qn),
        scales=t(np.exp(log_scales)),
        opacities=t(opacities),
        sh=t(np.concatenate([dc, rest], axis=1)),
        extras=extras,
    )
    fields = {f: getattr(g, f) for f in ("means", "quats", "scales", "opacities", "sh")}
    fields.update({f"extras.{k}": v for k, v in extras.items()})
    g._ply_source = _Source(  # the stored values, for an exact write-back (see the module docstring)
        tensors={f: (v, v._version) for f, v in fields.items()},
        raw={name: col(name) for name in names},
        order=[(name, types[name]) for name in names],
    )
    return g


def _unchanged(src: _Source | None, field: str, value: torch.Tensor) -> bool:
    if src is None or field not in src.tensors:
        return False
    tensor, version = src.tensors[field]
    return tensor is value and tensor._version == version


def _field_properties(g: Gaussians) -> dict[str, tuple[list[str], np.ndarray]]:
    """Stored property values computed from the activated fields: field -> (names, [N, n] values)."""
    n = len(g)
    degree = g.sh_degree
    n_rest = (degree + 1) ** 2 - 1
    sh = g.sh.detach().cpu().double().numpy()
    opac = g.opacities.detach().cpu().double().numpy()
    eps = 2.0**-24
    opac = np.clip(opac, eps, 1.0 - eps)
    with np.errstate(divide="ignore", invalid="ignore"):
        scales = np.log(g.scales.detach().cpu().double().numpy())
    return {
        "means": (["x", "y", "z"], g.means.detach().cpu().double().numpy()),
        "sh": (
            ["f_dc_0", "f_dc_1", "f_dc_2"] + [f"f_rest_{i}" for i in range(3 * n_rest)],
            np.concatenate([sh[:, 0, :], sh[:, 1:, :].transpose(0, 2, 1).reshape(n, 3 * n_rest)], axis=1),
        ),
        "opacities": (["opacity"], np.log(opac / (1.0 - opac))[:, None]),
        "scales": (["scale_0", "scale_1", "scale_2"], scales),
        "quats": (["rot_0", "rot_1", "rot_2", "rot_3"], g.quats.detach().cpu().double().numpy()),
    }


def ply_subset(gaussians: Gaussians, idx: torch.Tensor) -> Gaussians:
    """`Gaussians.subset` that keeps the stored values of a `read_ply` field: the fields (and extras)
    not changed since it was read are written back by `write_ply` exactly as the file held them."""
    out = gaussians.subset(idx)
    src: _Source | None = getattr(gaussians, "_ply_source", None)
    if src is None:
        return out
    rows = idx.cpu().numpy()
    fields = {f: getattr(out, f) for f in ("means", "quats", "scales", "opacities", "sh")}
    fields.update({f"extras.{k}": v for k, v in out.extras.items()})
    kept = {f: (v, v._version) for f, v in fields.items()
            if _unchanged(src, f, getattr(gaussians, f) if "." not in f else gaussians.extras[f[7:]])}
    out._ply_source = _Source(tensors=kept, raw={k: v[rows] for k, v in src.raw.items()}, order=src.order)
    return out


def write_ply(path: str | Path, gaussians: Gaussians) -> None:
    """Write `gaussians` as a binary little-endian INRIA 3DGS PLY (see the module docstring)."""
    if not isinstance(gaussians, Gaussians):
        raise PlyError(f"write_ply expects a Gaussians object, got {type(gaussians).__name__}")
    path = Path(path)
    g = gaussians
    src: _Source | None = getattr(g, "_ply_source", None)
    for name in ("means", "quats", "scales", "opacities", "sh"):
        if not torch.isfinite(getattr(g, name)).all():
            raise PlyError(f"cannot write {path}: Gaussians.{name} contains NaN or infinity")
    if not (g.scales > 0).all():
        raise PlyError(f"cannot write {path}: Gaussians.scales must be positive (the PLY stores their log)")
    if not (g.quats.norm(dim=-1) > 0).all():
        raise PlyError(f"cannot write {path}: Gaussians.quats has zero quaternions")

    columns: dict[str, tuple[str, np.ndarray]] = {}  # property -> (type code, values)
    for field, (names, values) in _field_properties(g).items():
        exact = _unchanged(src, field, getattr(g, field))
        for j, name in enumerate(names):
            columns[name] = ("f4", src.raw[name] if exact else values[:, j].astype(np.float32))
    src_types = dict(src.order) if src is not None else {}
    for name, value in g.extras.items():
        if name in columns:
            raise PlyError(f"cannot write {path}: extra property {name!r} clashes with a Gaussian property")
        if _unchanged(src, f"extras.{name}", value):
            columns[name] = (src_types[name], src.raw[name])
            continue
        arr = value.detach().cpu().numpy().reshape(len(g))
        code = src_types.get(name) or ("f8" if arr.dtype == np.float64 else "i4" if arr.dtype.kind in "iu" else "f4")
        columns[name] = (code, arr.astype(code))
    order = [n for n, _ in src.order if n in columns] if src is not None else []
    order += [n for n in columns if n not in order]

    header = ["ply", "format binary_little_endian 1.0", f"element vertex {len(g)}"]
    header += [f"property {_PLY_NAME[columns[n][0]]} {n}" for n in order]
    header.append("end_header")
    table = np.empty(len(g), dtype=[(n, "<" + columns[n][0]) for n in order])
    for n in order:
        table[n] = columns[n][1]
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(("\n".join(header) + "\n").encode("ascii"))
            fh.write(table.tobytes())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise

