"""`lego demo` on the tiny preset: synthesise, build, commit, answer, draw; a second run reuses the scene;
`lego eval scene` scores the result."""

from __future__ import annotations

import json
from pathlib import Path

from typer.testing import CliRunner

from lego_cli.lego import app

MILD = ["--sam-profile", "mild", "--encoder-profile", "mild"]  # these tests are about the demo's steps, not the sensors


def test_demo_answers_and_draws_on_the_tiny_scene(tmp_path):
    out = tmp_path / "demo"
    r = CliRunner().invoke(app, ["demo", "--preset", "tiny", "--iterations", "300", "--out", str(out), "--json", *MILD])
    assert r.exit_code == 0, r.output
    result = json.loads(r.stdout)
    assert Path(result["db"]).is_file() and Path(result["db"]).parent == out
    assert {"synth", "build", "queries", "total"} <= set(result["seconds"])
    answered = [a for a in result["answers"] if a["nodes"]]
    assert answered, result["answers"]
    for a in answered:
        assert a["mode"] in ("flat", "chain") and isinstance(a["ok"], bool) and a["ground_truth"]
    assert result["pictures"][0].endswith("segments.png")
    assert all(Path(p).is_file() for p in result["pictures"])
    again = CliRunner().invoke(app, ["demo", "--preset", "tiny", "--iterations", "300", "--out", str(out), "--json", *MILD])
    assert again.exit_code == 0, again.output
    assert json.loads(again.stdout)["seconds"]["synth"] < result["seconds"]["synth"]  # the scene was reused
    gt = json.loads((out / "scene" / "gt.json").read_text())
    assert (gt["sam_profile"], gt["encoder_profile"]) == ("mild", "mild")  # the profiles reach the scene
    # the demo's database holds one scene, "tiny-0", which `lego eval scene` finds without --ref
    scored = CliRunner().invoke(app, ["eval", "scene", str(out / "scene"), "--db", str(out / "scene.db"),
                                      "--run-dir", str(out / "run"), "--queries", "5", "--json"])
    assert scored.exit_code == 0, scored.output
    assert json.loads(scored.stdout)["queries"]["summary"]["queries"] <= 5


def test_demo_checks_the_iterations_before_writing(tmp_path):
    r = CliRunner().invoke(app, ["demo", "--preset", "tiny", "--iterations", "0", "--out", str(tmp_path / "d")])
    assert r.exit_code == 2 and "iterations must be >= 1" in r.output
    assert not (tmp_path / "d").exists()
