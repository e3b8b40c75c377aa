"""bench/bench_scenes.py without building anything: the splits, what each command receives, the table
and the resumption (`python bench/bench_scenes.py --quick` runs it for real)."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest

_PATH = Path(__file__).resolve().parents[1] / "bench" / "bench_scenes.py"
_spec = importlib.util.spec_from_file_location("bench_scenes", _PATH)
bench = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(bench)

OPTIONS = {"iterations": None, "train_seed": 0, "paper": False, "set": [], "sam_profile": None, "encoder_profile": None}


def test_the_splits_do_not_overlap():
    assert bench.SPLITS["dev"] == [("tabletop", 0), ("tabletop", 1), ("tabletop", 2), ("tabletop", 3), ("room", 0),
                                   ("room", 1)]
    assert bench.SPLITS["test"] == [("tabletop", 100), ("tabletop", 101), ("tabletop", 102), ("tabletop", 103),
                                    ("room", 100), ("room", 101)]


def test_options_reach_the_commands_that_take_them(tmp_path):
    options = {**OPTIONS, "iterations": 300, "paper": True, "set": ["features.lr=0.01", "query.beam=16"],
               "sam_profile": "harsh", "encoder_profile": "mild"}
    synth, demo, evaluate = bench.commands("room", 100, tmp_path / "room_100", options)
    assert synth[1:2] == ["synth"] and synth[synth.index("--sam-profile") + 1] == "harsh"
    assert synth[synth.index("--encoder-profile") + 1] == "mild" and synth[synth.index("--seed") + 1] == "100"
    assert demo[1:2] == ["demo"] and "--paper" in demo and demo[demo.index("--iterations") + 1] == "300"
    assert [demo[i + 1] for i, a in enumerate(demo) if a == "--set"] == ["features.lr=0.01", "query.beam=16"]
    assert "--overwrite" not in demo  # it reuses the scene lego synth wrote with the profiles
    assert demo[demo.index("--sam-profile") + 1] == "harsh" and demo[demo.index("--encoder-profile") + 1] == "mild"
    assert evaluate[1:3] == ["eval", "scene"] and "--paper" in evaluate
    assert [evaluate[i + 1] for i, a in enumerate(evaluate) if a == "--set"] == ["query.beam=16"]
    plain = bench.commands("tiny", 0, tmp_path / "tiny_0", OPTIONS)
    assert not any(flag in cmd for cmd in plain for flag in ("--paper", "--set", "--sam-profile", "--iterations"))


def _row(scene: str, mean_3d: float, seconds: float, levels=(0.5, 0.25)) -> dict:
    values = {key: 0.5 for _, key, _ in bench.COLUMNS}
    return {**values, "scene": scene, "levels": list(levels), "mean_3d": mean_3d, "depth": "2/2", "false_positives": 3,
            "negatives": 10, "vc_margin": -0.02, "seconds": seconds}


def test_the_table_has_every_column_and_the_mean_over_the_split():
    lines = bench.table([_row("tabletop 0", 0.4, 100), _row("room 0", 0.6, 300, levels=(0.5, 0.25, 0.125))]).splitlines()
    head = [c.strip() for c in lines[0].strip("|").split("|")]
    assert head[:4] == ["scene", "L1", "L2", "L3"] and head[4:] == [h for h, _, _ in bench.COLUMNS]
    mean = dict(zip(head, (c.strip() for c in lines[-1].strip("|").split("|"))))
    assert mean["scene"] == "**mean**" and mean["mean 3D"] == "0.500" and mean["s"] == "400"  # the time is summed
    assert mean["FP"] == "6" and mean["neg."] == "20" and mean["VC margin"] == "-0.020"
    assert lines[2].split("|")[4].strip() == ""  # tabletop 0 has no level 3


def test_a_rerun_skips_a_scene_done_with_the_same_options_only(tmp_path):
    assert bench._done(tmp_path, "tabletop_0", OPTIONS) is None
    (tmp_path / "results").mkdir()
    stored = {"scene": "tabletop_0", "options": OPTIONS, "row": _row("tabletop 0", 0.4, 100)}
    (tmp_path / "results" / "tabletop_0.json").write_text(json.dumps(stored))
    assert bench._done(tmp_path, "tabletop_0", OPTIONS) == stored
    with pytest.raises(SystemExit, match="other options"):
        bench._done(tmp_path, "tabletop_0", {**OPTIONS, "paper": True})
