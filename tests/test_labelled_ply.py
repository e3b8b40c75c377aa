"""`lego export-ply` (lego.labelled_ply) on a real database and PLY files: per-level segment ids,
confidences and node colours as vertex properties, read back by the project's reader and by plyfile;
one node's splats; colouring by level; and the inputs it refuses (exit 2, nothing written)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from plyfile import PlyData
from typer.testing import CliRunner

from lego.scene.gaussians import Gaussians, rgb_to_sh_dc
from lego.scene.ply import read_ply, write_ply
from lego.viz import node_colors
from lego_cli.lego import app
from lego_graph import store
from lego_graph.model import Node, SceneGraph

runner = CliRunner()
N = 12


def _field() -> Gaussians:
    """12 Gaussians of SH degree 1 with one extra property of their own."""
    rng = np.random.default_rng(0)
    t = lambda a: torch.from_numpy(np.asarray(a, np.float32))  # noqa: E731
    quats = rng.normal(size=(N, 4))
    return Gaussians(t(rng.normal(size=(N, 3))), t(quats / np.linalg.norm(quats, axis=1, keepdims=True)),
                     t(rng.uniform(0.01, 0.1, (N, 3))), t(rng.uniform(0.05, 0.95, N)), t(rng.normal(size=(N, 4, 3))),
                     {"nx": t(np.arange(N))})


def _graph() -> SceneGraph:
    """Level 1: node 1 = Gaussians 0..5 (4 and 5 placed with confidence 0.4), node 2 = 6..10; level 2:
    node 3 = 0..2 under node 1. Gaussian 11 is in no node."""
    conf = np.array([1, 1, 1, 1, 0.4, 0.4], np.float32)
    nodes = [Node(1, 1, None, members=np.arange(6), member_confidence=conf),
             Node(2, 1, None, members=np.arange(6, 11)), Node(3, 2, 1, members=np.arange(3))]
    return SceneGraph(nodes, attrs={"n_gaussians": N})


@pytest.fixture()
def built(tmp_path):
    ply = tmp_path / "field.ply"
    write_ply(ply, _field())
    db = tmp_path / "g.db"
    with store.open(db, create=True) as st:
        st.commit("s", _graph(), params={"gaussians": str(ply)})
        st.commit("bare", _graph())  # records no field
    return tmp_path, ply, db


def _cli(*args):
    return runner.invoke(app, ["export-ply", *[str(a) for a in args]])


def test_the_field_comes_out_labelled_per_level(built):
    tmp, ply, db = built
    out = tmp / "labelled.ply"
    r = _cli(db, "s@latest", "--out", out, "--json")
    assert r.exit_code == 0, r.output
    info = json.loads(r.stdout)
    assert info["n_gaussians"] == N and info["levels"] == [1, 2] and info["field"] == str(ply)
    seg1 = np.array([1] * 6 + [2] * 5 + [-1])
    seg2 = np.array([3, 3, 3, 1, 1, 1] + [2] * 5 + [-1])
    conf = np.array([1, 1, 1, 1, 0.4, 0.4] + [1] * 5 + [0], np.float32)
    colours = node_colors(4)
    for read in ("lego", "plyfile"):
        if read == "lego":
            g = read_ply(out)
            col = {k: v.numpy() for k, v in g.extras.items()}
        else:
            v = PlyData.read(str(out))["vertex"]
            col = {p.name: np.asarray(v[p.name]) for p in v.properties}
            assert v["lego_segment_1"].dtype.kind == "i" and v["lego_red_1"].dtype == np.float32
        np.testing.assert_array_equal(col["lego_segment_1"], seg1)
        np.testing.assert_array_equal(col["lego_segment_2"], seg2)
        np.testing.assert_allclose(col["lego_confidence_1"], conf)
        np.testing.assert_allclose(col["lego_confidence_2"], conf)
        for c, name in enumerate(("red", "green", "blue")):
            np.testing.assert_array_equal(col[f"lego_{name}_2"][:11], colours[seg2[:11], c])
        np.testing.assert_array_equal(col["nx"], np.arange(N))
    src, dst = PlyData.read(str(ply))["vertex"], PlyData.read(str(out))["vertex"]
    for p in src.properties:  # the field's own values are written back exactly (colours kept)
        np.testing.assert_array_equal(np.asarray(dst[p.name]), np.asarray(src[p.name]), err_msg=p.name)


def test_one_node_alone_and_colours_by_level(built):
    tmp, ply, db = built
    out = tmp / "node1.ply"
    r = _cli(db, "s@latest", "--out", out, "--node", 1)
    assert r.exit_code == 0, r.output
    src, dst = PlyData.read(str(ply))["vertex"], PlyData.read(str(out))["vertex"]
    assert dst.count == 6  # every member, the ones placed with low confidence included
    for p in src.properties:
        np.testing.assert_array_equal(np.asarray(dst[p.name]), np.asarray(src[p.name])[:6], err_msg=p.name)
    np.testing.assert_array_equal(np.asarray(dst["lego_segment_2"]), [3, 3, 3, 1, 1, 1])
    painted = tmp / "painted.ply"
    r = _cli(db, "s@latest", "--out", painted, "--colour-by-level", 2, "--gaussians", ply)
    assert r.exit_code == 0, r.output
    g = read_ply(painted)
    seg2 = g.extras["lego_segment_2"].numpy()
    np.testing.assert_allclose(g.sh[:11, 0].numpy(), rgb_to_sh_dc(torch.from_numpy(node_colors(4)[seg2[:11]])).numpy(),
                               atol=1e-6)
    assert (g.sh[:, 1:] == 0).all()
    np.testing.assert_array_equal(g.means.numpy(), read_ply(ply).means.numpy())


@pytest.mark.parametrize("args, message", [
    (["bare@latest"], "does not record the Gaussian field"),
    (["s@latest", "--gaussians", "{small}"], "has 5 Gaussians but the graph was built from a field of 12"),
    (["s@latest", "--gaussians", "{missing}"], "is not a file"),
    (["s@latest", "--node", "99"], "has no node 99"),
    (["s@latest", "--colour-by-level", "3"], "must be one of the graph's levels [1, 2]"),
])
def test_bad_requests_exit_2_and_write_nothing(built, args, message):
    tmp, ply, db = built
    small = tmp / "small.ply"
    write_ply(small, _field().subset(torch.arange(5)))
    args = [a.format(small=small, missing=tmp / "none.ply") for a in args]
    out = tmp / "out.ply"
    r = _cli(db, *args, "--out", out)
    assert r.exit_code == 2, r.output
    assert message in r.output and "Traceback" not in r.output
    assert not out.exists()
