"""SAM automatic mask generation through onnxruntime, on the tiny SAM-shaped ONNX pair (tests/fixtures/tiny_sam.py).

The tiny decoder answers a point prompt with discs of radius 3 / 5 / 8 around the point (outputs
1 / 2 / 3), mapped back to the original image as SAM's own postprocessing does, and with nothing
where the image under the point is darker than SAM's pixel mean.
"""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from fixtures import tiny_sam
from lego.errors import ConfigError, ImageError, ModelError
from lego.masks.sam_onnx import (
    MULTIMASK_GRANULARITY,
    SamAmgSettings,
    SamOnnxConfig,
    SamOnnxMaskGenerator,
    _box_iou,
    box_nms,
    build_point_grid,
    generate_crop_boxes,
    masks_to_boxes,
    preprocess_image,
    preprocess_shape,
    remove_small_regions,
    stability_score,
)

RADIUS = {2: 3.0, 1: 5.0, 0: 8.0}  # granularity -> disc radius of the tiny decoder
IOU = {2: 0.90, 1: 0.93, 0: 0.96}
OPEN = SamAmgSettings(points_per_side=8, pred_iou_thresh=0.0, stability_score_thresh=0.0, box_nms_thresh=1.0)


def disc(H, W, x, y, r):
    yy, xx = np.mgrid[:H, :W]
    return (xx + 0.5 - x) ** 2 + (yy + 0.5 - y) ** 2 < r * r


def as_set(ms):
    return {(int(g), m.tobytes()) for g, m in zip(ms.granularity, ms.masks)}


# -- preprocessing -------------------------------------------------------------------------------------

def test_preprocess_shape_resizes_the_longest_side():
    assert preprocess_shape(48, 80, 64) == (38, 64)  # 48 * 0.8 = 38.4 -> 38
    assert preprocess_shape(80, 48, 64) == (64, 38)
    assert preprocess_shape(1500, 2250, 1024) == (683, 1024)  # SAM's export example size


def test_preprocess_image_normalises_then_pads_with_zeros():
    cfg = SamOnnxConfig(image_size=64, embedding_shape=(8, 4, 4))
    img = np.full((48, 80, 3), 200, np.uint8)
    x, (nh, nw) = preprocess_image(img, cfg)
    assert x.shape == (1, 3, 64, 64) and x.dtype == np.float32 and (nh, nw) == (38, 64)
    expected = (200 - np.array(cfg.pixel_mean)) / np.array(cfg.pixel_std)
    np.testing.assert_allclose(x[0, :, :38, :].reshape(3, -1).T, np.tile(expected, (38 * 64, 1)), rtol=1e-5)
    assert (x[0, :, 38:, :] == 0).all()


def test_point_grid_is_cell_centres_x_fastest():
    np.testing.assert_allclose(build_point_grid(2), [[0.25, 0.25], [0.75, 0.25], [0.25, 0.75], [0.75, 0.75]])


# -- geometry and tags ---------------------------------------------------------------------------------

@pytest.mark.parametrize("H,W,bright", [(48, 80, "right"), (80, 48, "bottom")])
def test_masks_are_discs_at_the_grid_points_of_the_original_image(sam_dir, H, W, bright):
    img = np.zeros((H, W, 3), np.uint8)
    if bright == "right":
        img[:, W // 2:] = 255
    else:
        img[H // 2:] = 255
    ms = SamOnnxMaskGenerator(sam_dir, OPEN).generate(img)
    assert ms.shape == (H, W)
    expected = set()
    for gx, gy in build_point_grid(8) * [W, H]:
        if (gx > W / 2) if bright == "right" else (gy > H / 2):
            for tag, r in RADIUS.items():
                expected.add((tag, disc(H, W, gx, gy, r).tobytes()))
    assert len(ms) == len(expected) == 32 * 3
    assert as_set(ms) == expected


def test_three_outputs_become_whole_part_subpart(sam_dir):
    img = np.full((64, 64, 3), 255, np.uint8)
    ms = SamOnnxMaskGenerator(sam_dir, SamAmgSettings(points_per_side=1)).generate(img)
    assert sorted(ms.granularity.tolist()) == [0, 1, 2]
    by_tag = {int(g): i for i, g in enumerate(ms.granularity)}
    whole, part, sub = (ms.masks[by_tag[t]] for t in (0, 1, 2))
    assert (sub <= part).all() and (part <= whole).all() and sub.sum() < part.sum() < whole.sum()
    for tag, i in by_tag.items():
        assert ms.scores[i] == pytest.approx(IOU[tag])
    assert MULTIMASK_GRANULARITY == {1: 2, 2: 1, 3: 0}


def test_float_images_give_the_same_masks_as_uint8(sam_dir):
    img = np.zeros((40, 40, 3), np.uint8)
    img[10:30, 10:30] = 230
    gen = SamOnnxMaskGenerator(sam_dir, OPEN)
    assert as_set(gen.generate(img)) == as_set(gen.generate(img.astype(np.float32) / 255.0))


def test_empty_image_gives_an_empty_maskset(sam_dir):
    ms = SamOnnxMaskGenerator(sam_dir).generate(np.zeros((30, 50, 3), np.uint8))
    assert len(ms) == 0 and ms.shape == (30, 50)


def test_fixed_batch_decoder_decodes_point_by_point(sam_dir, make_sam_dir):
    img = np.zeros((48, 80, 3), np.uint8)
    img[:, 40:] = 255
    fixed = SamOnnxMaskGenerator(make_sam_dir(batch=1), OPEN)
    assert not fixed._batched and SamOnnxMaskGenerator(sam_dir, OPEN)._batched
    assert as_set(fixed.generate(img)) == as_set(SamOnnxMaskGenerator(sam_dir, OPEN).generate(img))


def test_three_output_decoder_maps_the_same_tags(make_sam_dir):
    three = make_sam_dir(radii=(3.0, 5.0, 8.0), ious=(0.90, 0.93, 0.96), n_masks=3)
    ms = SamOnnxMaskGenerator(three, SamAmgSettings(points_per_side=1)).generate(np.full((64, 64, 3), 255, np.uint8))
    areas = {int(g): int(a) for g, a in zip(ms.granularity, ms.areas)}
    assert areas[2] < areas[1] < areas[0]


# -- filters -------------------------------------------------------------------------------------------

def test_predicted_iou_threshold(sam_dir):
    img = np.full((64, 64, 3), 255, np.uint8)
    keep_two = SamOnnxMaskGenerator(sam_dir, SamAmgSettings(points_per_side=1, pred_iou_thresh=0.92)).generate(img)
    assert sorted(keep_two.granularity.tolist()) == [0, 1]
    keep_one = SamOnnxMaskGenerator(sam_dir, SamAmgSettings(points_per_side=1, pred_iou_thresh=0.95)).generate(img)
    assert keep_one.granularity.tolist() == [0]


def test_stability_score_by_hand():
    logits = np.array([[[2.0, 0.5], [-0.5, -2.0]], [[-3.0, -3.0], [-3.0, -3.0]]])
    np.testing.assert_allclose(stability_score(logits, 0.0, 1.0), [1 / 3, 0.0])  # >1: 1 px, >-1: 3 px; empty -> 0


def test_stability_threshold_drops_blurry_masks(make_sam_dir):
    # sharpness 0.5: logit > +1 inside r - 2, > -1 inside r + 2 -> stability ~ ((r-2)/(r+2))^2:
    # whole (r 8) ~0.36, part (r 5) ~0.18, subpart (r 3) ~0.04
    blurry = make_sam_dir(sharpness=0.5)
    img = np.full((64, 64, 3), 255, np.uint8)
    assert len(SamOnnxMaskGenerator(blurry, SamAmgSettings(points_per_side=1)).generate(img)) == 0
    ms = SamOnnxMaskGenerator(blurry, SamAmgSettings(points_per_side=1, stability_score_thresh=0.3)).generate(img)
    assert ms.granularity.tolist() == [0]


def test_box_nms_by_hand():
    boxes = np.array([[0, 0, 10, 10], [1, 1, 11, 11], [20, 20, 30, 30]])
    scores = np.array([0.8, 0.9, 0.7])
    assert box_nms(boxes, scores, 0.5).tolist() == [1, 2]  # IoU of the first two = 81 / 119 = 0.68
    assert box_nms(boxes, scores, 0.7).tolist() == [1, 0, 2]
    assert box_nms(np.zeros((0, 4)), np.zeros(0), 0.5).tolist() == []


def test_masks_to_boxes_inclusive_and_empty():
    m = np.zeros((2, 5, 6), bool)
    m[0, 1:3, 2:5] = True
    np.testing.assert_array_equal(masks_to_boxes(m), [[2, 1, 4, 2], [0, 0, 0, 0]])


def test_nms_removes_duplicate_masks(sam_dir):
    img = np.full((32, 32, 3), 255, np.uint8)
    dense = SamAmgSettings(points_per_side=16, pred_iou_thresh=0.0, stability_score_thresh=0.0)
    kept = SamOnnxMaskGenerator(sam_dir, dense).generate(img)
    everything = SamOnnxMaskGenerator(sam_dir, SamAmgSettings(**{**dense.__dict__, "box_nms_thresh": 1.0})).generate(img)
    assert len(everything) == 16 * 16 * 3
    assert 0 < len(kept) < len(everything)
    boxes = masks_to_boxes(kept.masks)
    for i in range(len(kept)):
        assert (_box_iou(boxes[i], np.delete(boxes, i, axis=0)) <= 0.7).all()


def test_remove_small_regions():
    m = np.zeros((10, 10), bool)
    m[1:6, 1:6] = True
    m[3, 3] = False  # a 1-pixel hole
    m[8, 8] = True  # a 1-pixel island
    filled, changed = remove_small_regions(m, 2, "holes")
    assert changed and filled[3, 3] and filled[8, 8]
    cleaned, changed = remove_small_regions(m, 2, "islands")
    assert changed and not cleaned[8, 8] and cleaned[1, 1] and not cleaned[3, 3]
    only_small = np.zeros((10, 10), bool)
    only_small[0, 0] = only_small[5, 5] = only_small[5, 6] = True
    kept, _ = remove_small_regions(only_small, 5, "islands")
    assert kept.sum() == 2 and kept[5, 5]  # every island small: the largest stays
    assert remove_small_regions(m, 1, "islands") == (m, False)


def test_min_mask_region_area_cleans_generated_masks(sam_dir):
    img = np.full((64, 64, 3), 255, np.uint8)
    plain = SamOnnxMaskGenerator(sam_dir, SamAmgSettings(points_per_side=1)).generate(img)
    big = SamOnnxMaskGenerator(sam_dir, SamAmgSettings(points_per_side=1, min_mask_region_area=50)).generate(img)
    # the subpart disc (r 3, 28 px) is an island below 50 px; the largest island stays, so nothing changes shape
    assert as_set(big) == as_set(plain)


def test_crop_layers_return_masks_in_the_full_image_frame(sam_dir):
    H = W = 64
    img = np.full((H, W, 3), 255, np.uint8)
    s = SamAmgSettings(points_per_side=2, crop_n_layers=1, pred_iou_thresh=0.0, stability_score_thresh=0.0,
                       box_nms_thresh=1.0, crop_nms_thresh=1.0)
    ms = SamOnnxMaskGenerator(sam_dir, s).generate(img)
    crops, layers = generate_crop_boxes(H, W, 1, s.crop_overlap_ratio)
    assert crops[0] == [0, 0, 64, 64] and layers == [0, 1, 1, 1, 1]
    allowed = set()
    for (x0, y0, x1, y1) in crops:
        for gx, gy in build_point_grid(2) * [x1 - x0, y1 - y0]:
            for tag, r in RADIUS.items():
                full = disc(H, W, gx + x0, gy + y0, r)
                full[:, :x0] = full[:, x1:] = False
                full[:y0] = full[y1:] = False
                allowed.add((tag, full.tobytes()))
    got = as_set(ms)
    assert got <= allowed
    assert len(got) > len(RADIUS) * 4  # masks of the inner crops came back too


# -- model directory and settings errors ----------------------------------------------------------------

def test_single_mask_decoder_is_refused(make_sam_dir):
    with pytest.raises(ModelError, match="return-single-mask"):
        SamOnnxMaskGenerator(make_sam_dir(n_masks=1))


def test_missing_model_files(sam_dir, tmp_path):
    with pytest.raises(ModelError, match="does not exist"):
        SamOnnxMaskGenerator(tmp_path / "nope")
    broken = tmp_path / "broken"
    shutil.copytree(sam_dir, broken)
    (broken / "decoder.onnx").unlink()
    with pytest.raises(ModelError, match="decoder.onnx is missing"):
        SamOnnxMaskGenerator(broken)
    shutil.copy(broken / "encoder.onnx", broken / "decoder.onnx")  # an ONNX file without SAM's inputs
    with pytest.raises(ModelError, match="missing inputs"):
        SamOnnxMaskGenerator(broken)
    (broken / "config.json").unlink()
    with pytest.raises(ModelError, match="no config.json"):
        SamOnnxMaskGenerator(broken)


def test_bad_config_and_embedding_mismatch(sam_dir, tmp_path):
    d = tmp_path / "m"
    shutil.copytree(sam_dir, d)
    (d / "config.json").write_text(json.dumps({"format": "something-else"}))
    with pytest.raises(ModelError, match="not a SAM ONNX config"):
        SamOnnxMaskGenerator(d)
    (d / "config.json").write_text(json.dumps({"format": "lego-sam-onnx/1", "image_size": 64}))
    with pytest.raises(ModelError, match="pixel_mean"):
        SamOnnxMaskGenerator(d)
    cfg = SamOnnxConfig(image_size=tiny_sam.S, embedding_shape=(tiny_sam.C, 2, 2))
    cfg.save(d)
    with pytest.raises(ModelError, match="embeddings of shape"):
        SamOnnxMaskGenerator(d).generate(np.zeros((8, 8, 3), np.uint8))


def test_settings_and_inputs_are_validated(sam_dir):
    with pytest.raises(ConfigError, match="points_per_side"):
        SamAmgSettings(points_per_side=0)
    with pytest.raises(ConfigError, match="pred_iou_thresh"):
        SamAmgSettings(pred_iou_thresh=1.5)
    with pytest.raises(ConfigError, match="device"):
        SamOnnxMaskGenerator(sam_dir, device="tpu")
    with pytest.raises(ImageError, match=r"\[H, W, 3\]"):
        SamOnnxMaskGenerator(sam_dir).generate(np.zeros((8, 8), np.uint8))
