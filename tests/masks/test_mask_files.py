"""Importers of per-view masks written by other tools (lego.masks.files), on small files written here."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from PIL import Image

from fixtures.coco_rle import encode_counts
from lego.errors import MaskError
from lego.masks.files import (
    decode_coco_rle,
    find_view_file,
    read_langsplat_npy,
    read_sam_json,
    read_sam_png_folder,
    read_saga_pt,
    read_view_masks,
    rle_string_to_counts,
)
from lego.masks.maskset import MaskSet


def random_masks(seed=0, M=5, H=7, W=9) -> MaskSet:
    rng = np.random.default_rng(seed)
    masks = rng.random((M, H, W)) < 0.4
    masks[0] = True  # starts with foreground: counts begin with 0
    masks[1] = False
    return MaskSet(masks, rng.integers(-1, 3, M), rng.random(M))


# -- RLE -----------------------------------------------------------------------------------------------

@pytest.mark.parametrize("text,counts", [
    ("4", [4]),  # one run of 4 background pixels
    ("04", [0, 4]),  # all foreground
    ("T3", [100]),  # 100 = 4 + 3 * 32: group 4 with the 'more' bit (36 -> 'T'), then 3
    ("2:2I", [2, 10, 2, 3]),  # the fourth is stored as 3 - 10 = -7: 25 = 0b11001, sign bit set -> 'I'
])
def test_compressed_rle_known_vectors(text, counts):
    assert rle_string_to_counts(text) == counts
    assert encode_counts(counts) == text


def test_rle_round_trips_compressed_and_uncompressed():
    ms = random_masks(M=8, H=31, W=23)
    for m, rle in zip(ms.masks, ms.to_rle()):
        np.testing.assert_array_equal(decode_coco_rle(rle), m)
        compressed = {"size": rle["size"], "counts": encode_counts(rle["counts"])}
        assert rle_string_to_counts(compressed["counts"]) == rle["counts"]
        np.testing.assert_array_equal(decode_coco_rle(compressed), m)


def test_bad_rle_strings():
    with pytest.raises(MaskError, match="ends inside a number"):
        rle_string_to_counts("T")  # 'T' says more groups follow
    with pytest.raises(MaskError, match="invalid character"):
        rle_string_to_counts("4 4")
    with pytest.raises(MaskError, match="sum to"):
        decode_coco_rle({"size": [2, 2], "counts": "3"})


# -- SAM JSON ------------------------------------------------------------------------------------------

def sam_records(ms: MaskSet, style: str) -> list[dict]:
    recs = []
    for i, (m, rle) in enumerate(zip(ms.masks, ms.to_rle())):
        seg = {"uncompressed": rle, "compressed": {"size": rle["size"], "counts": encode_counts(rle["counts"])},
               "binary": m.astype(int).tolist()}[style]
        recs.append({"segmentation": seg, "area": int(m.sum()), "bbox": [0, 0, 1, 1],
                     "predicted_iou": float(ms.scores[i]), "point_coords": [[0.0, 0.0]],
                     "stability_score": 0.5 + 0.1 * i, "crop_box": [0, 0, 9, 7]})
    return recs


@pytest.mark.parametrize("style", ["uncompressed", "compressed", "binary"])
def test_sam_json(tmp_path, style):
    ms = random_masks()
    path = tmp_path / "view.json"
    path.write_text(json.dumps(sam_records(ms, style)))
    got = read_sam_json(path)
    np.testing.assert_array_equal(got.masks, ms.masks)
    np.testing.assert_allclose(got.scores, ms.scores, rtol=1e-6)
    assert (got.granularity == -1).all()
    stable = read_sam_json(path, min_stability_score=0.75)  # stability 0.5, 0.6, ... 0.9
    np.testing.assert_array_equal(stable.masks, ms.masks[3:])


def test_sa1b_style_json_and_empty_list(tmp_path):
    ms = random_masks()
    path = tmp_path / "sa.json"
    path.write_text(json.dumps({"image": {"height": 7, "width": 9}, "annotations": sam_records(ms, "compressed")}))
    np.testing.assert_array_equal(read_sam_json(path).masks, ms.masks)
    path.write_text(json.dumps({"image": {"height": 8, "width": 9}, "annotations": sam_records(ms, "compressed")}))
    with pytest.raises(MaskError, match=r"sa\.json: masks are 9x7 but the file's image is 9x8"):
        read_sam_json(path)
    path.write_text(json.dumps({"image": {"height": 7, "width": 9}, "annotations": []}))
    assert read_sam_json(path).shape == (7, 9)
    path.write_text("[]")
    with pytest.raises(MaskError, match="no masks and no image size"):
        read_sam_json(path)


def test_bad_sam_json_names_the_file_and_record(tmp_path):
    path = tmp_path / "bad.json"
    path.write_text("{not json")
    with pytest.raises(MaskError, match="bad.json"):
        read_sam_json(path)
    good = sam_records(random_masks(), "uncompressed")
    path.write_text(json.dumps([good[0], {"area": 3}]))
    with pytest.raises(MaskError, match=r"bad.json, record 1"):
        read_sam_json(path)
    good[2]["segmentation"]["counts"] = [1, 2]
    path.write_text(json.dumps(good))
    with pytest.raises(MaskError, match=r"bad.json, record 2.*sum to 3"):
        read_sam_json(path)
    path.write_text(json.dumps([{"segmentation": [[[1.0, 2.0, 3.0, 4.0]]]}]))
    with pytest.raises(MaskError, match="polygon"):
        read_sam_json(path)
    mixed = sam_records(random_masks(), "uncompressed")[:1] + sam_records(random_masks(H=5), "uncompressed")[:1]
    path.write_text(json.dumps(mixed))
    with pytest.raises(MaskError, match="different sizes"):
        read_sam_json(path)


# -- SAM PNG folder ------------------------------------------------------------------------------------

def write_png_folder(folder, ms: MaskSet) -> None:
    folder.mkdir()
    header = ("id,area,bbox_x0,bbox_y0,bbox_w,bbox_h,point_input_x,point_input_y,predicted_iou,"
              "stability_score,crop_box_x0,crop_box_y0,crop_box_w,crop_box_h")
    rows = [header]
    for i, m in enumerate(ms.masks):
        Image.fromarray(m.astype(np.uint8) * 255).save(folder / f"{i}.png")
        rows.append(f"{i},{int(m.sum())},0,0,1,1,0.5,0.5,{float(ms.scores[i])},{0.9 - 0.1 * i},0,0,9,7")
    (folder / "metadata.csv").write_text("\n".join(rows))


def test_sam_png_folder(tmp_path):
    ms = random_masks()
    write_png_folder(tmp_path / "view", ms)
    got = read_sam_png_folder(tmp_path / "view")
    np.testing.assert_array_equal(got.masks, ms.masks)
    np.testing.assert_allclose(got.scores, ms.scores, rtol=1e-6)
    assert len(read_sam_png_folder(tmp_path / "view", min_stability_score=0.75)) == 2
    (tmp_path / "view" / "3.png").unlink()
    with pytest.raises(MaskError, match=r"3\.png is listed"):
        read_sam_png_folder(tmp_path / "view")
    with pytest.raises(MaskError, match="metadata.csv"):
        read_sam_png_folder(tmp_path / "elsewhere")


# -- LangSplat -----------------------------------------------------------------------------------------

def test_langsplat_levels_become_granularity_tags(tmp_path):
    H, W = 6, 8
    maps = -np.ones((4, H, W), np.float32)  # LangSplat stores torch.zeros(...) floats
    maps[0, :3] = 0  # default: masks 0 and 1
    maps[0, 3:] = 1
    maps[1, :2, :2] = 2  # s: masks 2, 3
    maps[1, 4:, 6:] = 3
    maps[2, :, :4] = 4  # m: mask 4
    maps[3] = 5  # l: mask 5, the whole view
    path = tmp_path / "frame_00001_s.npy"
    np.save(path, maps)
    ms = read_langsplat_npy(path)
    assert ms.granularity.tolist() == [2, 2, 1, 0]
    np.testing.assert_array_equal(ms.masks[0], maps[1] == 2)
    np.testing.assert_array_equal(ms.masks[2], maps[2] == 4)
    assert ms.masks[3].all()
    with_default = read_langsplat_npy(path, ("default", "l"))
    assert with_default.granularity.tolist() == [-1, -1, 0]
    with pytest.raises(MaskError, match="unknown LangSplat level"):
        read_langsplat_npy(path, ("xl",))
    np.save(path, maps[:3])
    with pytest.raises(MaskError, match=r"frame_00001_s\.npy.*\[4, H, W\]"):
        read_langsplat_npy(path)
    np.save(path, maps + 0.5)
    with pytest.raises(MaskError, match="integers"):
        read_langsplat_npy(path)


def test_langsplat_refuses_pickled_arrays(tmp_path):
    path = tmp_path / "x_s.npy"
    np.save(path, np.array([{"a": 1}], dtype=object), allow_pickle=True)
    with pytest.raises(MaskError, match="x_s.npy"):
        read_langsplat_npy(path)


# -- SAGA ----------------------------------------------------------------------------------------------

def test_saga_tensors(tmp_path):
    ms = random_masks()
    path = tmp_path / "frame.pt"
    torch.save(torch.from_numpy(ms.masks.astype(np.float32)), path)  # SAGA saves 0/1 floats
    got = read_saga_pt(path)
    np.testing.assert_array_equal(got.masks, ms.masks)
    assert (got.granularity == -1).all() and (got.scores == 1).all()
    torch.save(torch.from_numpy(ms.masks), path)
    np.testing.assert_array_equal(read_saga_pt(path).masks, ms.masks)
    torch.save(torch.rand(2, 3, 3), path)
    with pytest.raises(MaskError, match="only 0 and 1"):
        read_saga_pt(path)
    torch.save({"masks": torch.zeros(1, 2, 2)}, path)
    with pytest.raises(MaskError, match="got dict"):
        read_saga_pt(path)


class _Payload:
    """Unpickling this would create a file: weights_only loading must refuse it."""

    def __init__(self, target):
        self.target = target

    def __reduce__(self):
        return (open, (str(self.target), "w"))


def test_saga_never_unpickles(tmp_path):
    path = tmp_path / "evil.pt"
    target = tmp_path / "created_by_unpickling"
    torch.save(_Payload(target), path)
    with pytest.raises(MaskError, match="evil.pt"):
        read_saga_pt(path)
    assert not target.exists()


# -- npz, lookup, dispatch -----------------------------------------------------------------------------

def test_npz_and_dispatch(tmp_path):
    ms = random_masks()
    ms.save(tmp_path / "a.npz")
    got = read_view_masks("npz", tmp_path / "a.npz")
    np.testing.assert_array_equal(got.masks, ms.masks)
    np.testing.assert_array_equal(got.granularity, ms.granularity)
    (tmp_path / "b.npz").write_bytes(b"PK\x03\x04 not really a zip")
    with pytest.raises(MaskError, match="b.npz"):
        read_view_masks("npz", tmp_path / "b.npz")
    np.savez(tmp_path / "c.npz", masks=np.zeros((1, 2, 2)))
    with pytest.raises(MaskError, match="c.npz"):
        read_view_masks("npz", tmp_path / "c.npz")
    with pytest.raises(MaskError, match="unknown mask format"):
        read_view_masks("tiff", tmp_path / "a.npz")


def test_find_view_file(tmp_path):
    random_masks().save(tmp_path / "r_0.npz")
    (tmp_path / "r_1.json").write_text("[]")
    (tmp_path / "r_2_s.npy").write_bytes(b"")
    (tmp_path / "r_3").mkdir()
    (tmp_path / "r_3" / "metadata.csv").write_text("id\n")
    (tmp_path / "frame.pt").write_bytes(b"")
    assert find_view_file(tmp_path, "r_0") == ("npz", tmp_path / "r_0.npz")
    assert find_view_file(tmp_path, "r_1") == ("sam-json", tmp_path / "r_1.json")
    assert find_view_file(tmp_path, "r_2") == ("langsplat", tmp_path / "r_2_s.npy")
    assert find_view_file(tmp_path, "r_3") == ("sam-png", tmp_path / "r_3")
    assert find_view_file(tmp_path, "frame.0001") == ("saga", tmp_path / "frame.pt")  # name.split('.')[0]
    assert find_view_file(tmp_path, "r_9") is None
    (tmp_path / "r_0.json").write_text("[]")
    with pytest.raises(MaskError, match=r"view 'r_0' has masks in more than one format.*r_0\.npz, r_0\.json"):
        find_view_file(tmp_path, "r_0")
