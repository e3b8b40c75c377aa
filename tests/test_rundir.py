"""Run directories: stages skip when their digest matches, rerun (with dependants) when a parameter changes."""

from __future__ import annotations

import json

import pytest

from lego.errors import RunDirError
from lego.rundir import RunDir, digest_files, digest_params


def _pipeline(run: RunDir, a: int, b: int, calls: list[str]):
    def first(folder):
        calls.append("first")
        (folder / "x.txt").write_text(str(a))
        return ["x.txt"]

    def second(folder):
        calls.append("second")
        (folder / "y.txt").write_text(str(b))
        return ["y.txt"]

    r1 = run.run("first", {"a": a}, {}, first)
    r2 = run.run("second", {"b": b}, {"first": r1.digest}, second)
    return r1, r2


def test_rerun_skips_finished_stages(tmp_path):
    calls: list[str] = []
    _pipeline(RunDir(tmp_path / "run"), 1, 2, calls)
    r1, r2 = _pipeline(RunDir(tmp_path / "run"), 1, 2, calls)
    assert calls == ["first", "second"]
    assert r1.skipped and r2.skipped


def test_changed_parameter_reruns_it_and_its_dependants(tmp_path):
    calls: list[str] = []
    _pipeline(RunDir(tmp_path / "run"), 1, 2, calls)
    _pipeline(RunDir(tmp_path / "run"), 5, 2, calls)
    assert calls == ["first", "second", "first", "second"]
    calls.clear()
    _pipeline(RunDir(tmp_path / "run"), 5, 3, calls)
    assert calls == ["second"]
    assert (tmp_path / "run" / "second" / "y.txt").read_text() == "3"


def test_interrupted_stage_reruns(tmp_path):
    run = RunDir(tmp_path / "run")

    def broken(folder):
        (folder / "partial").write_text("half")
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run.run("s", {}, {}, broken)
    assert run.manifest("s") is None
    calls = []
    rec = RunDir(tmp_path / "run").run("s", {}, {}, lambda f: calls.append(1) or [])
    assert calls == [1] and not rec.skipped
    assert not (tmp_path / "run" / "s" / "partial").exists()


def test_manifest_records_params_inputs_and_outputs(tmp_path):
    run = RunDir(tmp_path / "run")
    run.run("s", {"k": 3}, {"scene": "abc"}, lambda f: (f / "o.bin").write_bytes(b"1") and ["o.bin"])
    m = json.loads((tmp_path / "run" / "s" / "manifest.json").read_text())
    assert m["params"] == {"k": 3} and m["inputs"] == {"scene": "abc"} and m["outputs"] == ["o.bin"]


def test_refuses_foreign_folders(tmp_path):
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "file.txt").write_text("mine")
    with pytest.raises(RunDirError, match="not a lego run directory"):
        RunDir(tmp_path / "other")
    assert (tmp_path / "other" / "file.txt").read_text() == "mine"


def test_digests_change_with_content(tmp_path):
    f = tmp_path / "a.txt"
    f.write_text("1")
    d1 = digest_files([tmp_path])
    f.write_text("2")
    assert digest_files([tmp_path]) != d1
    assert digest_params({"a": 1, "b": [1, 2]}) == digest_params({"b": [1, 2], "a": 1})


def test_resume_keeps_an_interrupted_stage_of_the_same_digest(tmp_path):
    def broken(folder):
        (folder / "checkpoint").write_text("half")
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        RunDir(tmp_path / "run").run("s", {"a": 1}, {}, broken, resume=True)
    seen = []
    RunDir(tmp_path / "run").run("s", {"a": 1}, {}, lambda f: seen.append((f / "checkpoint").exists()) or [],
                                 resume=True)
    assert seen == [True]
    with pytest.raises(KeyboardInterrupt):
        RunDir(tmp_path / "run2").run("s", {"a": 1}, {}, broken, resume=True)
    RunDir(tmp_path / "run2").run("s", {"a": 2}, {}, lambda f: seen.append((f / "checkpoint").exists()) or [],
                                  resume=True)
    assert seen == [True, False]
