"""The bad-input corpus of both CLIs, row by row, for the cases the other CLI test files leave out
(a dropped table or a corrupt page: test_bad_databases; broken mask files, the SAM folder, an empty
field, --downscale past the image: test_build_inputs; usage errors and a 100 kB query: test_error_lines;
an inconsistent import: test_lego_query_store; model ids from data: test_model_ids_from_data).

A refusal is exit code 2, ``Error: ...`` as the first line of stderr and the only error, no traceback,
no numpy warning, and not one file of the corpus folder created, changed or touched (bytes and mtimes).
A read of a database that needs no refusal writes nothing either, even where it repairs in memory."""

from __future__ import annotations

import json
import shutil
import sqlite3
import stat
import struct
from pathlib import Path

import numpy as np
import pytest
from graph_helpers import table_graph
from input_files import ngp_scene, write_masks
from query_world import kitchen, words  # noqa: F401 (words: an autouse fixture)
from typer.testing import CliRunner

from lego.masks.maskset import MaskSet
from lego_cli.lego import app as lego_app
from lego_cli.lego_query import app as query_app
from lego_graph import store
from lego_graph.export import to_json


def run(app, *args):
    result = CliRunner().invoke(app, [str(a) for a in args])
    return result.exit_code, result.stdout, result.stderr


def snapshot(folder: Path) -> dict[str, tuple[bytes, int]]:
    """Every path under `folder`: a file's bytes and mtime, a folder's mtime."""
    return {str(p.relative_to(folder)): (p.read_bytes() if p.is_file() else b"", p.stat().st_mtime_ns)
            for p in sorted(folder.rglob("*"))}


def _set_property(ply: Path, vertex: int, values: dict[str, float]) -> None:
    """Overwrite float properties of one vertex of a binary little-endian PLY."""
    data = bytearray(ply.read_bytes())
    end = data.index(b"end_header\n") + len(b"end_header\n")
    names = [line.split()[-1] for line in data[:end].decode().splitlines() if line.startswith("property float")]
    for name, value in values.items():
        at = end + 4 * (vertex * len(names) + names.index(name))
        data[at:at + 4] = struct.pack("<f", value)
    ply.write_bytes(bytes(data))


def _scene_variant(scene: Path, out: Path, change) -> Path:
    shutil.copytree(scene, out)
    doc = json.loads((out / "transforms.json").read_text())
    change(doc)
    (out / "transforms.json").write_text(json.dumps(doc))
    return out


def _empty_masks(folder: Path, stems: list[str]) -> Path:
    folder.mkdir()
    for stem in stems:
        MaskSet(np.zeros((0, 12, 16), bool), np.zeros(0, np.int8), np.zeros(0, np.float32)).save(folder / f"{stem}.npz")
    return folder


@pytest.fixture(scope="module")
def corpus(tmp_path_factory):
    """One folder of sound and broken inputs, shared by the rows (each must leave it as it was)."""
    root = tmp_path_factory.mktemp("corpus")
    scene = root / "scene"
    stems = ngp_scene(scene)
    for stem in stems:
        write_masks(root / "masks", stem, "npz")
    shutil.copy(scene / "gaussians.ply", root / "huge-scale.ply")
    _set_property(root / "huge-scale.ply", 3, {"scale_1": 3e38})  # exp() of it is past float32 (and float64)
    _scene_variant(scene, root / "object-path", lambda d: d["frames"][1].update(file_path={"path": "images/a.png"}))
    _scene_variant(scene, root / "huge-pose", lambda d: d["frames"][0]["transform_matrix"][1].__setitem__(3, 1e300))
    _scene_variant(scene, root / "huge-width", lambda d: d.update(w=1e300))  # K would shrink to fx = 2e-298
    _empty_masks(root / "empty-masks", stems)
    return root


ROWS = {  # id -> (app, arguments ({c}: the corpus folder), what the error line says)
    "ply-scale-overflow-render": (lego_app, ["render", "{c}/scene", "--gaussians", "{c}/huge-scale.ply",
                                             "--out", "{c}/r.png"], "log-scale scale_0..2 above 88.7"),
    "ply-scale-overflow-build": (lego_app, ["build", "{c}/scene", "--gaussians", "{c}/huge-scale.ply", "--masks",
                                            "files:{c}/masks", "--encoder", "none", "--db", "{c}/g.db", "--run-dir",
                                            "{c}/run"], "huge-scale.ply: 1 Gaussians have a log-scale"),
    "transforms-object-path-inspect": (lego_app, ["inspect", "{c}/object-path"],
                                       "frame 1: every frame needs a 'file_path' string"),
    "transforms-object-path-build": (lego_app, ["build", "{c}/object-path", "--masks", "files:{c}/masks", "--encoder",
                                                "none", "--run-dir", "{c}/run"], "needs a 'file_path' string"),
    "transforms-object-path-masks": (lego_app, ["masks", "{c}/object-path", "--source", "classical", "--out",
                                                "{c}/out"], "needs a 'file_path' string"),
    "transforms-pose-overflow-inspect": (lego_app, ["inspect", "{c}/huge-pose"], "contain NaN or infinity"),
    "transforms-pose-overflow-render": (lego_app, ["render", "{c}/huge-pose", "--out", "{c}/r.png"],
                                        "contain NaN or infinity"),
    "transforms-huge-width-inspect": (lego_app, ["inspect", "{c}/huge-width"],
                                      "given for 1e+300x12 pixels but the image is 16x12"),
    "transforms-huge-width-build": (lego_app, ["build", "{c}/huge-width", "--masks", "files:{c}/masks", "--encoder",
                                               "none", "--run-dir", "{c}/run"], "the aspect ratios differ"),
    "masks-all-empty-build": (lego_app, ["build", "{c}/scene", "--masks", "files:{c}/empty-masks", "--encoder", "none",
                                         "--db", "{c}/g.db", "--run-dir", "{c}/run"],
                              "hold no mask in any of the 2 views"),
    "downscale-1000-masks": (lego_app, ["masks", "{c}/scene", "--source", "classical", "--downscale", "1000", "--out",
                                        "{c}/out"], "downscale 1000 leaves no pixel of view 'view_0000' (16x12)"),
    "downscale-1000-render": (lego_app, ["render", "{c}/scene", "--downscale", "1000", "--out", "{c}/r.png"],
                              "choose a factor of at most 12"),
    "parse-100kB-query": (query_app, ["parse", "of the " * 15_000], "has no object before it"),
}


@pytest.mark.parametrize("row", list(ROWS))
def test_a_bad_input_is_refused_and_changes_nothing(corpus, row):
    app, args, needle = ROWS[row]
    before = snapshot(corpus)
    code, out, err = run(app, *(a.format(c=corpus) for a in args))
    assert code == 2 and out == "", err
    first = err.splitlines()[0]
    assert first.startswith("Error: ") and needle in first, err
    assert err.count("Error:") == 1 and "Traceback" not in err and "Usage:" not in err, err
    assert "RuntimeWarning" not in err and "encountered in" not in err, err
    assert len(first) <= 600, f"an error line of {len(first)} characters"
    assert snapshot(corpus) == before, "a refused command created, changed or touched a file"


def test_an_echoed_query_is_cut_to_about_200_characters(corpus):
    code, _, err = run(query_app, "parse", "the " * 25_000)
    assert code == 2 and len(err.splitlines()[0]) < 320 and "characters cut" in err, err


def test_a_failing_parser_quotes_the_query_cut():
    from lego_graph.errors import ParseError
    from lego_graph.query import parse

    class Broken:
        def parse(self, text):
            raise ValueError("no model loaded")

    with pytest.raises(ParseError) as caught:
        parse("a mug " * 20_000, parser=Broken())
    message = str(caught.value)
    assert len(message) < 320 and "characters cut" in message and message.endswith("ValueError: no model loaded")


# -- reads that need no refusal: they succeed and write nothing -------------------------------------------

@pytest.fixture
def database(tmp_path):
    """A checkpointed database of the kitchen graph (two versions), alone in its folder."""
    path = tmp_path / "ro" / "db.db"
    path.parent.mkdir()
    with store.open(path, create=True) as db:
        db.commit("kitchen", kitchen(), "one")
        db.commit("kitchen", kitchen(), "two")
        db.conn.execute("PRAGMA wal_checkpoint(TRUNCATE)")
    return path


@pytest.mark.parametrize("checksum", ["sound", "wrong"])
def test_reads_in_a_read_only_folder_write_nothing(database, checksum):
    if checksum == "wrong":
        conn = sqlite3.connect(database)
        conn.execute("UPDATE indexes SET checksum = 'not the checksum'")
        conn.commit()
        conn.close()
    folder = database.parent
    folder.chmod(stat.S_IRUSR | stat.S_IXUSR)
    try:
        before = snapshot(folder)
        for args in (["versions", database], ["show", database, "2"], ["query", database, "handle", "--json"],
                     ["export", database, "2"]):
            code, out, err = run(query_app, *args)
            assert code == 0 and "Error" not in err and "not a usable" not in err, err
            assert ("Warning: the index of version 2, model 'words' is corrupt" in err) == (
                checksum == "wrong" and args[0] == "query"), err
            assert snapshot(folder) == before and sorted(p.name for p in folder.iterdir()) == ["db.db"]
    finally:
        folder.chmod(0o755)


def test_a_version_without_embeddings_is_repaired_and_refused_by_a_query(tmp_path):
    graph = tmp_path / "g.json"
    graph.write_text(to_json(table_graph(), scene="kitchen"))  # embedding_models listed, no vectors
    db = tmp_path / "g.db"
    assert run(query_app, "import", graph, "--db", db)[0] == 0
    code, out, err = run(query_app, "repair", db, "--json")
    assert code == 0 and json.loads(out)["integrity"] == "ok", err
    before = snapshot(tmp_path)
    code, _, err = run(query_app, "query", db, "the table")
    assert code == 2 and err.startswith("Error: no node holds a 'toy' embedding") and "Traceback" not in err, err
    assert snapshot(tmp_path) == before


def test_a_field_with_saturated_opacities_reads_without_warnings(corpus, tmp_path):
    ply = tmp_path / "faint.ply"
    shutil.copy(corpus / "scene" / "gaussians.ply", ply)
    _set_property(ply, 0, {"opacity": -3e38})  # a logit far below -709: opacity exactly 0
    code, out, err = run(lego_app, "render", corpus / "scene", "--gaussians", ply, "--out", tmp_path / "r.png")
    assert code == 0 and "Warning" not in err and "encountered in" not in err, err
    assert (tmp_path / "r.png").is_file()


def test_views_without_masks_are_not_a_crash(corpus, tmp_path):
    """Classical masks of the tiny scene's flat images find nothing; a build whose second view has no
    mask lifts, samples and trains on the first view's (and, ten iterations on 30 Gaussians being too
    few to find parts, ends with the segmentation's own refusal)."""
    code, out, err = run(lego_app, "masks", corpus / "scene", "--source", "classical", "--out", tmp_path / "m",
                         "--json")
    assert code == 0 and [v["masks"] for v in json.loads(out)["views"]] == [0, 0], err
    stems = [v["view"] for v in json.loads(out)["views"]]
    masks = tmp_path / "one-empty"
    write_masks(masks, stems[0], "npz")
    shutil.copy(tmp_path / "m" / f"{stems[1]}.npz", masks)
    code, out, err = run(lego_app, "build", corpus / "scene", "--masks", f"files:{masks}", "--encoder", "none",
                         "--iterations", "10", "--run-dir", tmp_path / "run", "--db", tmp_path / "g.db", "--quiet")
    assert code == 2 and err.startswith("Error: the segmentation of") and "Traceback" not in err, err
