"""Fixtures of the synthetic-world tests: one tiny scene written by `lego synth`, shared by the session
(hand-made ground truth lives in synth_helpers.py)."""

from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner


@pytest.fixture(scope="session")
def tiny_scene(tmp_path_factory):
    """`lego synth --preset tiny --seed 0 --contributions --json` (48 px, 13 views): (path, summary)."""
    from lego_cli.lego import app

    out = tmp_path_factory.mktemp("synth") / "tiny"
    result = CliRunner().invoke(app, ["synth", "--preset", "tiny", "--seed", "0", "--out", str(out), "--json",
                                      "--contributions"])
    assert result.exit_code == 0, result.output
    return out, json.loads(result.stdout)
