"""A bare Gaussian PLY from the CLI: `lego render FIELD.ply` with the rig options, and `lego build
--gaussians FIELD.ply` without a scene folder (views rendered from the field, classical masks, no
language model), on small fields made here."""

from __future__ import annotations

import json

import numpy as np
from PIL import Image
from typer.testing import CliRunner

from field_shapes import room, tabletop
from lego.scene.ply import write_ply
from lego_cli.lego import app
from lego_cli.lego_query import app as query_app

runner = CliRunner()


def test_render_says_which_cameras_and_takes_the_rig_options(tmp_path):
    write_ply(tmp_path / "room.ply", room(1500))
    out = tmp_path / "r.png"
    r = runner.invoke(app, ["render", str(tmp_path / "room.ply"), "--out", str(out), "--size", "64x48"])
    assert r.exit_code == 0 and "cameras: inside (inside-out" in r.output, r.output
    inside = np.asarray(Image.open(out))
    assert (inside.sum(-1) > 60).mean() > 0.95  # surrounded by walls, no smear of a box seen from outside
    r = runner.invoke(app, ["render", str(tmp_path / "room.ply"), "--out", str(out), "--size", "64x48", "--cameras",
                            "orbit", "--json"])
    assert r.exit_code == 0 and json.loads(r.stdout)["cameras"].startswith("orbit (an orbit"), r.output
    r = runner.invoke(app, ["render", str(tmp_path / "room.ply"), "--out", str(out), "--size", "64x48",
                            "--from", "0,0,0", "--look-at", "-2,0,0", "--json"])
    assert r.exit_code == 0, r.output
    red_wall = np.asarray(Image.open(out)).astype(int)  # the -x wall is the red one (field_shapes)
    assert (red_wall[..., 0] > red_wall[..., 1] + 60).mean() > 0.5
    for args, message in [(["--from", "1,2"], "--from '1,2': expected X,Y,Z"),
                          (["--cameras", str(tmp_path / "none.json")], "orbit, inside or an existing transforms.json"),
                          (["--view", "3", "--views", "3"], "the camera rig has 3 views")]:
        r = runner.invoke(app, ["render", str(tmp_path / "room.ply"), "--out", str(tmp_path / "x.png"), *args])
        assert r.exit_code == 2 and message in r.output, r.output
        assert not (tmp_path / "x.png").exists()


def test_build_a_bare_ply_without_a_scene_folder(tmp_path, monkeypatch):
    write_ply(tmp_path / "table.ply", tabletop(2400))
    monkeypatch.chdir(tmp_path)
    args = ["build", "--gaussians", "table.ply", "--db", "t.db", "--masks", "classical", "--encoder", "none",
            "--views", "6", "--size", "96x72", "--iterations", "300", "--json"]
    r = runner.invoke(app, args)
    assert r.exit_code == 0, r.output
    assert "cameras: orbit (an orbit around the field, 6 views, detected" in r.stderr
    assert "rendered its views into table-scene" in r.stderr
    out = json.loads(r.stdout)
    assert out["version"]["scene"] == "table-scene" and out["graph"]["n_nodes"] >= 2
    assert len(list((tmp_path / "table-scene" / "images").glob("*.png"))) == 6
    r = runner.invoke(app, args)
    assert r.exit_code == 0 and "reusing the views in table-scene" in r.stderr, r.output
    assert json.loads(r.stdout)["reused_version"]
    r = runner.invoke(query_app, ["query", "t.db", "ball"])
    assert r.exit_code == 2 and "--encoder none" in r.output


def test_bare_ply_options_are_checked(tmp_path):
    write_ply(tmp_path / "table.ply", tabletop(300))
    (tmp_path / "taken").mkdir()
    (tmp_path / "taken" / "a.txt").write_text("mine")
    for args, message in [
        (["--gaussians", str(tmp_path / "no.ply")], "no such file"),
        ([str(tmp_path / "table.ply"), "--gaussians", str(tmp_path / "table.ply")], "give the field once"),
        (["--gaussians", str(tmp_path / "table.ply"), "--out-scene", str(tmp_path / "taken")], "did not write"),
        ([str(tmp_path), "--cameras", "orbit"], "are for a bare PLY"),
        ([], "give a scene folder, or a bare Gaussian PLY"),
    ]:
        r = runner.invoke(app, ["build", *args, "--encoder", "none", "--masks", "classical"])
        assert r.exit_code == 2 and message in r.output, (args, r.output)
    assert [p.name for p in (tmp_path / "taken").iterdir()] == ["a.txt"]
