"""`lego build` and `lego masks` refuse a bad input before any work: every mask file of each format,
the SAM model folder and the field are checked before the first stage, so a refusal is one ``Error:``
line first (exit 2, no traceback) naming the format and the file, and the run directory and the
database are never created. Real files throughout (a transforms.json scene, a tiny CLIP)."""

from __future__ import annotations

import json
import pickle
import zipfile
from collections import namedtuple
from pathlib import Path

import numpy as np
import pytest
import torch
from input_files import gaussians, masks_of, ngp_scene, write_masks
from typer.testing import CliRunner

from fixtures.tiny_clip import tiny_clip_dir  # noqa: F401 (fixture)
from fixtures.tiny_sam import make_model_dir
from lego.masks.files import read_view_masks
from lego.scene.ply import write_ply
from lego_cli.lego import app

Box = namedtuple("Box", "x y")  # a class torch's weights_only loader refuses


def run(*args):
    result = CliRunner().invoke(app, [str(a) for a in args])
    return result.exit_code, result.stdout, result.stderr


def tree(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    root = tmp_path_factory.mktemp("build-inputs") / "scene"
    return root, ngp_scene(root)


# -- broken mask files, one per case: (format written, how it is broken, what the error says) ----------------

def _npz_as_langsplat(folder, stem):
    masks_of().save(folder / f"{stem}.npz")
    (folder / f"{stem}.npz").rename(folder / f"{stem}_s.npy")


def _npz_huge_shape(folder, stem):
    np.savez_compressed(folder / f"{stem}.npz", format=np.array("lego-maskset/1"),
                        shape=np.array([10**6] * 3, np.int64), bits=np.zeros(8, np.uint8),
                        granularity=np.zeros(0, np.int8), scores=np.zeros(0, np.float32))


def _npz_bad_deflate(folder, stem):
    path = write_masks(folder, stem, "npz")
    with zipfile.ZipFile(path) as z:
        info = z.getinfo("bits.npy")
    data = bytearray(path.read_bytes())
    start = info.header_offset + 30 + len(info.filename) + len(info.extra)
    data[start:start + info.compress_size] = bytes([0xFF]) * info.compress_size  # not a deflate stream
    path.write_bytes(bytes(data))


def _npz_unknown_compression(folder, stem):
    path = write_masks(folder, stem, "npz")
    data = bytearray(path.read_bytes())
    for sig, offset in ((b"PK\x03\x04", 8), (b"PK\x01\x02", 10)):  # local and central headers: method 99
        at = data.find(sig)
        while at >= 0:
            data[at + offset:at + offset + 2] = (99).to_bytes(2, "little")
            at = data.find(sig, at + 4)
    path.write_bytes(bytes(data))


def _json_huge_rle(folder, stem):
    (folder / f"{stem}.json").write_text(json.dumps([{"segmentation": {"size": [10**6, 10**6], "counts": [10**12]}}]))


def _json_non_ascii_rle(folder, stem):
    (folder / f"{stem}.json").write_text(json.dumps([{"segmentation": {"size": [12, 16], "counts": "0é1"}}]))


def _pt_pickle(folder, stem):
    torch.save({"masks": Box(1, 2)}, folder / f"{stem}.pt")


def _npy_huge_header(folder, stem):
    path = folder / f"{stem}_s.npy"
    with open(path, "wb") as fh:
        np.lib.format.write_array_header_1_0(fh, {"descr": "<i4", "fortran_order": False, "shape": (4, 10**6, 10**6)})
        fh.write(b"\0" * 64)


def _png_missing(folder, stem):
    write_masks(folder, stem, "sam-png")
    (folder / stem / "1.png").unlink()


def _nothing(folder, stem):
    pass


MASK_CASES = {
    "npz-renamed-npy": (_npz_as_langsplat, "is a .npz archive"),
    "npz-huge-shape": (_npz_huge_shape, "claims masks of 1000000x1000000"),
    "npz-bad-deflate": (_npz_bad_deflate, "cannot read mask file"),
    "npz-unknown-compression": (_npz_unknown_compression, "cannot read mask file"),
    "json-huge-rle": (_json_huge_rle, "claims masks of 1000000x1000000"),
    "json-non-ascii-rle": (_json_non_ascii_rle, "non-ASCII character"),
    "pt-pickle": (_pt_pickle, "holds more than plain tensors"),
    "npy-huge-header": (_npy_huge_header, "its header claims"),
    "png-missing": (_png_missing, "is listed in"),
    "no-masks": (_nothing, "no masks for 1 of 2 views"),
}


def assert_refused_before_work(code, out, err, root: Path, before: dict, *needles: str) -> None:
    assert code == 2 and out == "", err
    first = err.splitlines()[0]
    assert first.startswith("Error: ") and err.count("Error:") == 1 and "Traceback" not in err, err
    for needle in needles:
        assert needle in first, err
    assert tree(root) == before, "a refused build changed files"


@pytest.mark.parametrize("case", list(MASK_CASES))
def test_a_bad_mask_file_is_refused_before_any_stage(scene, tmp_path, tiny_clip_dir, case):
    root, stems = scene
    masks = tmp_path / "masks"
    write_masks(masks, stems[0], "npz")  # the first view is sound, the second broken
    make, message = MASK_CASES[case]
    make(masks, stems[1])
    before = tree(tmp_path)
    code, out, err = run("build", root, "--masks", f"files:{masks}", "--encoder", f"clip-onnx:{tiny_clip_dir}",
                         "--db", tmp_path / "g.db", "--run-dir", tmp_path / "run", "--quiet")
    assert_refused_before_work(code, out, err, tmp_path, before, message)
    if case != "no-masks":
        assert stems[1] in err.splitlines()[0]  # the view, and with it the file, is named
    code, out, err = run("masks", root, "--source", f"files:{masks}", "--out", tmp_path / "out")
    assert_refused_before_work(code, out, err, tmp_path, before, message)


@pytest.mark.parametrize("fmt", ["npz", "sam-json", "sam-png", "langsplat", "saga"])
def test_every_sound_format_reads_back(tmp_path, fmt):
    path = write_masks(tmp_path, "view_0000", fmt)
    ms = read_view_masks(fmt, path, image_size=(12, 16))
    expected = masks_of()
    assert len(ms) == 3 and ms.shape == (12, 16)
    assert sorted(m.tobytes() for m in ms.masks) == sorted(m.tobytes() for m in expected.masks)


def test_a_bad_sam_model_folder_is_refused_before_any_stage(scene, tmp_path, tiny_clip_dir):
    root, _ = scene
    for sam, message in ((tmp_path / "absent", "does not exist"), (None, "encoder.onnx is empty")):
        if sam is None:
            sam = make_model_dir(tmp_path / "sam")
            (sam / "encoder.onnx").write_bytes(b"")
        before = tree(tmp_path)
        code, out, err = run("build", root, "--masks", f"sam-onnx:{sam}", "--encoder", f"clip-onnx:{tiny_clip_dir}",
                             "--db", tmp_path / "g.db", "--run-dir", tmp_path / "run", "--quiet")
        assert_refused_before_work(code, out, err, tmp_path, before, message)


def test_a_field_without_gaussians_is_refused_before_any_stage(scene, tmp_path, tiny_clip_dir):
    root, stems = scene
    for stem in stems:
        write_masks(tmp_path / "masks", stem, "npz")
    empty = gaussians(1)
    write_ply(tmp_path / "empty.ply", type(empty)(*(t[:0] for t in (empty.means, empty.quats, empty.scales,
                                                                      empty.opacities, empty.sh))))
    before = tree(tmp_path)
    code, out, err = run("build", root, "--gaussians", tmp_path / "empty.ply", "--masks", f"files:{tmp_path / 'masks'}",
                         "--encoder", f"clip-onnx:{tiny_clip_dir}", "--db", tmp_path / "g.db",
                         "--run-dir", tmp_path / "run", "--quiet")
    assert_refused_before_work(code, out, err, tmp_path, before, "holds no Gaussians", "empty.ply")


def test_a_downscale_that_leaves_no_pixel(scene, tmp_path, tiny_clip_dir):
    root, _ = scene
    before = tree(tmp_path)
    code, out, err = run("build", root, "--downscale", 1000, "--masks", "classical", "--encoder",
                         f"clip-onnx:{tiny_clip_dir}", "--run-dir", tmp_path / "run")
    assert_refused_before_work(code, out, err, tmp_path, before, "downscale 1000 leaves no pixel",
                               "choose a factor of at most 12")


def test_pickles_are_never_loaded_nor_advised(tmp_path):
    write_masks(tmp_path, "v", "npz")
    (tmp_path / "v.npz").rename(tmp_path / "v.pt")
    torch.save({"x": Box(1, 2)}, tmp_path / "w.pt", pickle_protocol=pickle.HIGHEST_PROTOCOL)
    for name in ("v.pt", "w.pt"):
        with pytest.raises(Exception) as caught:
            read_view_masks("saga", tmp_path / name)
        assert type(caught.value).__name__ == "MaskError" and "weights_only" not in str(caught.value)
