"""INRIA 3DGS PLY read/write: activations, exact round trips, ASCII, extras, malformed files."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from _support import shared_data
from lego.errors import PlyError
from lego.scene.gaussians import Gaussians
from lego.scene.ply import read_ply, write_ply

BASE = ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"]
TAIL = ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]


def _props(degree: int) -> list[str]:
    return BASE + [f"f_rest_{i}" for i in range(3 * ((degree + 1) ** 2 - 1))] + TAIL


def _table(n: int, degree: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    names = _props(degree)
    t = np.empty(n, dtype=[(p, "<f4") for p in names])
    for p in names:
        t[p] = rng.normal(size=n).astype(np.float32)
    return t


def _drop(table: np.ndarray, name: str) -> np.ndarray:
    keep = [n for n in table.dtype.names if n != name]
    out = np.empty(len(table), dtype=[(n, table.dtype[n]) for n in keep])
    for n in keep:
        out[n] = table[n]
    return out


def _write_binary(path, table: np.ndarray, endian: str = "<", extra_header: str = "") -> None:
    kind = "binary_little_endian" if endian == "<" else "binary_big_endian"
    names = table.dtype.names
    types = {"f4": "float", "f8": "double", "u1": "uchar", "i4": "int"}
    head = [f"ply", f"format {kind} 1.0", "comment made by a test", f"element vertex {len(table)}"]
    head += [f"property {types[table.dtype[n].str[1:]]} {n}" for n in names]
    head += [extra_header] if extra_header else []
    head.append("end_header")
    data = table.astype([(n, endian + table.dtype[n].str[1:]) for n in names])
    path.write_bytes(("\n".join(head) + "\n").encode() + data.tobytes())


def test_activations_and_sh_layout(tmp_path):
    rows = _table(3, degree=1)
    rows["opacity"] = [0.0, 2.0, -1.0]
    rows["scale_0"] = [0.0, -2.0, 1.0]
    rows["rot_0"], rows["rot_1"], rows["rot_2"], rows["rot_3"] = [2.0, 0, 1], [0, 3.0, 1], [0, 0, 1], [0, 0, 1]
    for i in range(9):
        rows[f"f_rest_{i}"] = i + 1.0  # channel-major: f_rest_0..2 are R of coefficients 1..3
    _write_binary(tmp_path / "g.ply", rows)
    g = read_ply(tmp_path / "g.ply")
    assert g.sh_degree == 1 and len(g) == 3
    assert g.opacities.tolist() == pytest.approx([0.5, 1 / (1 + math.exp(-2)), 1 / (1 + math.exp(1))], rel=1e-6)
    assert g.scales[:, 0].tolist() == pytest.approx([1.0, math.exp(-2), math.e], rel=1e-6)
    assert torch.allclose(g.quats, torch.tensor([[1.0, 0, 0, 0], [0, 1, 0, 0], [0.5, 0.5, 0.5, 0.5]]), atol=1e-7)
    assert g.sh[0, 1:, 0].tolist() == [1.0, 2.0, 3.0] and g.sh[0, 1:, 2].tolist() == [7.0, 8.0, 9.0]
    assert g.sh[0, 0].tolist() == pytest.approx([float(rows["f_dc_0"][0]), float(rows["f_dc_1"][0]), float(rows["f_dc_2"][0])])
    assert set(g.extras) == {"nx", "ny", "nz"}


def test_real_train_1000_round_trip_is_byte_identical(tmp_path):
    src = shared_data("gaussians", "train-1000.ply")
    g = read_ply(src)
    assert len(g) == 1000 and g.sh_degree == 3 and g.sh.shape == (1000, 16, 3)
    assert torch.allclose(g.quats.norm(dim=-1), torch.ones(1000), atol=1e-6)
    assert (g.opacities > 0).all() and (g.opacities < 1).all() and (g.scales > 0).all()
    write_ply(tmp_path / "out.ply", g)
    assert (tmp_path / "out.ply").read_bytes() == src.read_bytes()


@pytest.mark.parametrize("degree", [0, 1, 2, 3])
def test_memory_file_memory_is_close_and_file_memory_file_is_exact(tmp_path, degree):
    gen = torch.Generator().manual_seed(degree)
    n = 50
    q = torch.randn(n, 4, generator=gen)
    g = Gaussians(torch.randn(n, 3, generator=gen), q / q.norm(dim=-1, keepdim=True),
                  torch.rand(n, 3, generator=gen) + 0.01, torch.rand(n, generator=gen) * 0.98 + 0.01,
                  torch.randn(n, (degree + 1) ** 2, 3, generator=gen))
    write_ply(tmp_path / "a.ply", g)
    back = read_ply(tmp_path / "a.ply")
    assert set(back.extras) == set()
    assert torch.equal(back.means, g.means) and torch.equal(back.sh, g.sh)
    for name in ("quats", "scales", "opacities"):
        assert torch.allclose(getattr(back, name), getattr(g, name), rtol=2e-6, atol=1e-7), name
    write_ply(tmp_path / "b.ply", back)
    assert (tmp_path / "b.ply").read_bytes() == (tmp_path / "a.ply").read_bytes()
    again = read_ply(tmp_path / "b.ply")
    for name in ("means", "quats", "scales", "opacities", "sh"):
        assert torch.equal(getattr(again, name), getattr(back, name))


def test_modified_fields_are_written_from_their_new_values(tmp_path):
    _write_binary(tmp_path / "g.ply", _table(4, degree=0))
    g = read_ply(tmp_path / "g.ply")
    g.opacities.mul_(0.5)  # in place
    g.scales = g.scales * 2.0  # replaced
    write_ply(tmp_path / "h.ply", g)
    h = read_ply(tmp_path / "h.ply")
    assert torch.allclose(h.opacities, g.opacities, rtol=1e-6)
    assert torch.allclose(h.scales, g.scales, rtol=1e-6)


def test_extras_keep_their_values_and_types(tmp_path):
    rows = _table(5, degree=0)
    extra = np.empty(5, dtype=[("red", "u1"), ("confidence", "<f8"), ("label", "<i4")])
    extra["red"] = [0, 1, 2, 250, 255]
    extra["confidence"] = [0.1, 1e-300, 2.5, -1.0, 1 / 3]
    extra["label"] = [7, -3, 2**30, 0, 5]
    merged = np.empty(5, dtype=rows.dtype.descr + extra.dtype.descr)
    for t in (rows, extra):
        for name in t.dtype.names:
            merged[name] = t[name]
    _write_binary(tmp_path / "g.ply", merged)
    g = read_ply(tmp_path / "g.ply")
    assert set(g.extras) == {"nx", "ny", "nz", "red", "confidence", "label"}
    assert g.extras["confidence"].dtype == torch.float64 and g.extras["confidence"].tolist() == extra["confidence"].tolist()
    assert g.extras["label"].tolist() == [7, -3, 2**30, 0, 5]
    assert g.extras["red"].tolist() == [0, 1, 2, 250, 255]
    write_ply(tmp_path / "h.ply", g)
    assert (tmp_path / "h.ply").read_bytes() == (tmp_path / "g.ply").read_bytes().replace(
        b"comment made by a test\n", b"")


def test_ascii_and_big_endian_files_read_the_same(tmp_path):
    rows = _table(4, degree=1, seed=5)
    _write_binary(tmp_path / "le.ply", rows)
    _write_binary(tmp_path / "be.ply", rows, endian=">")
    names = rows.dtype.names
    lines = ["ply", "format ascii 1.0", f"element vertex {len(rows)}"] + [f"property float {n}" for n in names]
    lines.append("end_header")
    lines += [" ".join(repr(float(r[n])) for n in names) for r in rows]
    (tmp_path / "a.ply").write_text("\n".join(lines) + "\n")
    le, be, asc = (read_ply(tmp_path / f) for f in ("le.ply", "be.ply", "a.ply"))
    for name in ("means", "quats", "scales", "opacities", "sh"):
        assert torch.equal(getattr(le, name), getattr(be, name)), name
        assert torch.equal(getattr(le, name), getattr(asc, name)), name


def _malformed_cases(tmp_path):
    good = _table(3, degree=1)
    _write_binary(tmp_path / "good.ply", good)
    data = (tmp_path / "good.ply").read_bytes()
    yield "truncated", data[:-7], "truncated"
    _write_binary(tmp_path / "norot.ply", _drop(good, "rot_3"))
    yield "missing", (tmp_path / "norot.ply").read_bytes(), "missing vertex properties rot_3"
    bad = good.copy()
    bad["opacity"][1] = np.nan
    _write_binary(tmp_path / "nan.ply", bad)
    yield "nan", (tmp_path / "nan.ply").read_bytes(), "'opacity' has 1 NaN or infinite values \\(first at vertex 1\\)"
    zero = good.copy()
    for r in ("rot_0", "rot_1", "rot_2", "rot_3"):
        zero[r][2] = 0.0
    _write_binary(tmp_path / "zero.ply", zero)
    yield "zero quaternion", (tmp_path / "zero.ply").read_bytes(), "zero quaternion"
    _write_binary(tmp_path / "rest.ply", _drop(good, "f_rest_8"))
    yield "f_rest count", (tmp_path / "rest.ply").read_bytes(), "8 f_rest"
    yield "not ply", b"hello world\n", "not a PLY file"
    yield "no end_header", data[:100], "end_header"
    yield "bad format", data.replace(b"binary_little_endian", b"binary_middle_endian"), "unsupported"
    yield "no vertex", b"ply\nformat ascii 1.0\nelement face 0\nend_header\n", "no 'vertex' element"
    ascii_short = b"ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nend_header\n1.0\n"
    yield "ascii truncated", ascii_short, "truncated"


def test_malformed_files_raise_plyerror_naming_the_problem(tmp_path):
    for label, payload, message in _malformed_cases(tmp_path):
        path = tmp_path / f"case-{label.replace(' ', '_')}.ply"
        path.write_bytes(payload)
        with pytest.raises(PlyError, match=message) as info:
            read_ply(path)
        assert str(path) in str(info.value), label
    with pytest.raises(PlyError, match="not found"):
        read_ply(tmp_path / "absent.ply")


def test_write_rejects_bad_values_and_writes_nothing(tmp_path):
    g = Gaussians(torch.zeros(2, 3), torch.tensor([[1.0, 0, 0, 0]] * 2), torch.ones(2, 3), torch.full((2,), 0.5),
                  torch.zeros(2, 1, 3))
    bad_scale = Gaussians(g.means, g.quats, torch.tensor([[1.0, 1, 1], [0, 1, 1]]), g.opacities, g.sh)
    bad_nan = Gaussians(torch.tensor([[0.0, 0, 0], [float("nan"), 0, 0]]), g.quats, g.scales, g.opacities, g.sh)
    for bad, msg in ((bad_scale, "positive"), (bad_nan, "NaN")):
        with pytest.raises(PlyError, match=msg):
            write_ply(tmp_path / "x.ply", bad)
        assert list(tmp_path.iterdir()) == []
    # Opacity 0 and 1 have infinite logits: written clamped to the float32 open interval.
    edge = Gaussians(g.means, g.quats, g.scales, torch.tensor([0.0, 1.0]), g.sh)
    write_ply(tmp_path / "edge.ply", edge)
    back = read_ply(tmp_path / "edge.ply")
    assert back.opacities[0] < 1e-6 and back.opacities[1] > 1 - 1e-6
