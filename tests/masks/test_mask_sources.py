"""The resolver `masks_for_scene` on scene directories written by the tests."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest
import torch

from mask_helpers import make_record
from lego.errors import ConfigError, MaskError
from lego.masks.classical import ClassicalSettings
from lego.masks.maskset import MaskSet
from lego.masks.sam_onnx import SamAmgSettings, SamOnnxMaskGenerator
from lego.masks.sources import masks_for_scene, parse_mask_source, resize_nearest


def blocks(H, W, seed=0) -> np.ndarray:
    """An image of a bright rectangle on a dark background."""
    img = np.full((H, W, 3), 20, np.uint8)
    img[H // 4: 3 * H // 4, W // 3: 2 * W // 3] = 240
    return img


def masks_of(H, W, M=3, seed=0) -> MaskSet:
    rng = np.random.default_rng(seed)
    return MaskSet(rng.random((M, H, W)) < 0.5, np.arange(M) % 3, rng.random(M))


def test_parse_mask_source():
    assert str(parse_mask_source("files")) == "files"
    assert str(parse_mask_source("files:sam_masks")) == "files:sam_masks"
    assert parse_mask_source("sam-onnx:/models/sam").path.name == "sam"
    for bad, msg in [("sam-onnx", "model directory"), ("sam", "unknown mask source"), ("synthetic:x", "no argument"),
                     ("files:", "empty path"), ("", "mask source must be")]:
        with pytest.raises(ConfigError, match=msg):
            parse_mask_source(bad)


def test_resize_nearest_by_hand():
    m = np.array([[[1, 0], [0, 1]]], bool)
    up = resize_nearest(MaskSet(m, [0], [1.0]), 4, 4)
    np.testing.assert_array_equal(up.masks[0], np.kron(m[0], np.ones((2, 2), bool)))
    down = resize_nearest(up, 2, 2)
    np.testing.assert_array_equal(down.masks, m)


def test_files_reads_every_format_by_stem(tmp_path):
    H, W = 12, 16
    record = make_record(tmp_path, {f"v{i}": blocks(H, W) for i in range(4)})
    mdir = tmp_path / "masks"
    mdir.mkdir()
    a = masks_of(H, W, seed=1)
    a.save(mdir / "v0.npz")
    b = masks_of(H, W, seed=2)
    (mdir / "v1.json").write_text(json.dumps([{"segmentation": r, "predicted_iou": 0.9} for r in b.to_rle()]))
    lang = -np.ones((4, H, W), np.float32)
    lang[3, :, : W // 2] = 0
    np.save(mdir / "v2_s.npy", lang)
    saga = np.zeros((2, 200, 200), np.float32)  # SAGA squashes every view to 200 x 200
    saga[0, :, :100] = 1
    torch.save(torch.from_numpy(saga), mdir / "v3.pt")
    out = masks_for_scene(record, "files", quiet=True)
    assert [ms.shape for ms in out] == [(H, W)] * 4
    np.testing.assert_array_equal(out[0].masks, a.masks)
    np.testing.assert_array_equal(out[1].masks, b.masks)
    assert out[2].granularity.tolist() == [0] and out[2].masks[0, :, : W // 2].all()
    assert out[3].masks[0, :, : W // 2].all() and not out[3].masks[0, :, W // 2:].any()


def test_files_resizes_full_size_masks_to_a_downscaled_record(tmp_path):
    record = make_record(tmp_path, {"a": blocks(21, 30)}, downscale=2)  # view 15 x 10
    full = masks_of(21, 30)
    (tmp_path / "masks").mkdir()
    full.save(tmp_path / "masks" / "a.npz")
    (ms,) = masks_for_scene(record, "files", quiet=True)
    assert ms.shape == (10, 15)
    np.testing.assert_array_equal(ms.masks, resize_nearest(full, 10, 15).masks)


def test_files_errors_name_the_view_and_file(tmp_path):
    record = make_record(tmp_path, {"a": blocks(12, 16), "b": blocks(12, 16)})
    with pytest.raises(MaskError, match="no mask folder"):
        masks_for_scene(record, "files", quiet=True)
    (tmp_path / "masks").mkdir()
    masks_of(12, 16).save(tmp_path / "masks" / "a.npz")
    with pytest.raises(MaskError, match=r"no masks for 1 of 2 views.*: b; expected one of b\.npz"):
        masks_for_scene(record, "files", quiet=True)
    masks_of(16, 16).save(tmp_path / "masks" / "b.npz")
    with pytest.raises(MaskError, match=r"b\.npz are 16x16 \(WxH\) but view 'b' is 16x12"):
        masks_for_scene(record, "files", quiet=True)
    (tmp_path / "masks" / "b.npz").write_text("garbage")
    with pytest.raises(MaskError, match=r"b\.npz"):
        masks_for_scene(record, "files", quiet=True)
    with pytest.raises(ConfigError, match="takes no settings"):
        masks_for_scene(record, "files", settings=SamAmgSettings())


def test_files_dir_and_record_masks_dir(tmp_path):
    record = make_record(tmp_path, {"a": blocks(12, 16)})
    (tmp_path / "sam_masks").mkdir()
    masks_of(12, 16).save(tmp_path / "sam_masks" / "a.npz")
    assert len(masks_for_scene(record, "files:sam_masks", quiet=True)[0]) == 3
    record.masks_dir = tmp_path / "sam_masks"
    assert len(masks_for_scene(record, "files", quiet=True)[0]) == 3


def test_synthetic_insists_on_a_synthetic_scene(tmp_path):
    record = make_record(tmp_path, {"a": blocks(12, 16)})
    (tmp_path / "masks").mkdir()
    masks_of(12, 16).save(tmp_path / "masks" / "a.npz")
    with pytest.raises(ConfigError, match="only for scenes of the synthetic world"):
        masks_for_scene(record, "synthetic", quiet=True)
    (tmp_path / "gt.json").write_text("{}")
    assert len(masks_for_scene(record, "synthetic", quiet=True)) == 1


def test_sam_onnx_source_and_its_cache(tmp_path, sam_dir):
    record = make_record(tmp_path, {"a": blocks(24, 32), "b": blocks(24, 32)[::-1].copy()})
    settings = SamAmgSettings(points_per_side=4)
    direct = [SamOnnxMaskGenerator(sam_dir, settings).generate(record.image(v)) for v in range(2)]
    assert len(direct[0]) > 0
    cache = tmp_path / "cache"
    first = masks_for_scene(record, f"sam-onnx:{sam_dir}", settings=settings, cache_dir=cache, quiet=True)
    for got, want in zip(first, direct):
        np.testing.assert_array_equal(got.masks, want.masks)
    assert sorted(p.name for p in cache.iterdir()) == ["a.json", "a.npz", "b.json", "b.npz"]
    planted = MaskSet.empty(24, 32)
    planted.save(cache / "a.npz")  # a cache hit returns what the cache holds
    again = masks_for_scene(record, f"sam-onnx:{sam_dir}", settings=settings, cache_dir=cache, quiet=True)
    assert len(again[0]) == 0 and len(again[1]) == len(direct[1])
    other = masks_for_scene(record, f"sam-onnx:{sam_dir}", settings=SamAmgSettings(points_per_side=3),
                            cache_dir=cache, quiet=True)  # new settings: new key, recomputed
    assert len(other[0]) > 0
    planted.save(cache / "a.npz")
    st = os.stat(record.image_paths[0])
    os.utime(record.image_paths[0], ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))  # the image changed
    assert len(masks_for_scene(record, f"sam-onnx:{sam_dir}", settings=SamAmgSettings(points_per_side=3),
                               cache_dir=cache, quiet=True)[0]) > 0
    with pytest.raises(ConfigError, match="SamAmgSettings"):
        masks_for_scene(record, f"sam-onnx:{sam_dir}", settings=ClassicalSettings())


def test_classical_source(tmp_path):
    record = make_record(tmp_path, {"a": blocks(24, 32)}, downscale=1)
    (ms,) = masks_for_scene(record, "classical", quiet=True)
    assert ms.shape == (24, 32) and len(ms) > 0
    assert set(ms.granularity.tolist()) <= {0, 1, 2}
    with pytest.raises(ConfigError, match="ClassicalSettings"):
        masks_for_scene(record, "classical", settings=SamAmgSettings())


def test_views_sharing_an_image_stem_are_refused(tmp_path):
    record = make_record(tmp_path, {"a": blocks(12, 16), "b": blocks(12, 16)})
    other = tmp_path / "other"
    other.mkdir()
    (other / "a.png").write_bytes(record.image_paths[0].read_bytes())
    record.image_paths[1] = other / "a.png"
    (tmp_path / "masks").mkdir()
    masks_of(12, 16).save(tmp_path / "masks" / "a.npz")
    with pytest.raises(MaskError, match="share the image stem 'a'"):
        masks_for_scene(record, "files", quiet=True)
