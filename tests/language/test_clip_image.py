"""`lego.language.clip_onnx`: CLIP image preprocessing and the ONNX image tower, on the tiny fixture."""

from __future__ import annotations

import re
import shutil

import numpy as np
import pytest

from fixtures.tiny_clip import tiny_clip_dir  # noqa: F401 (fixture)
from lego.errors import ModelError
from lego.language.clip_onnx import ClipEncoder, clip_preprocess, square_pad
from lego.language.encoders import Crop, Encoder

MEAN = np.array([0.48145466, 0.4578275, 0.40821073], np.float32)
STD = np.array([0.26862954, 0.26130258, 0.27577711], np.float32)


@pytest.fixture(scope="module")
def enc(tiny_clip_dir):
    return ClipEncoder(tiny_clip_dir)


def _images(n: int, seed: int = 0) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [rng.random((20 + 7 * i, 30 + 3 * i, 3)).astype(np.float32) for i in range(n)]


def test_constant_image_normalises_to_mean_std():
    colour = np.array([0.2, 0.6, 1.0], np.float32)
    out = clip_preprocess(np.broadcast_to(colour, (50, 80, 3)), 32, MEAN, STD)
    assert out.shape == (3, 32, 32) and out.dtype == np.float32
    expected = (np.rint(colour * 255) / 255 - MEAN) / STD
    np.testing.assert_allclose(out, np.broadcast_to(expected[:, None, None], out.shape), atol=1e-6)


def test_short_side_resize_then_centre_crop():
    # 32 x 64 at size 32: no resampling, the crop keeps columns 16..47 (the green middle half)
    img = np.zeros((32, 64, 3), np.float32)
    img[:, :16, 0] = 1.0
    img[:, 16:48, 1] = 1.0
    img[:, 48:, 2] = 1.0
    out = clip_preprocess(img, 32, MEAN, STD) * STD[:, None, None] + MEAN[:, None, None]
    np.testing.assert_allclose(out[1], 1.0, atol=1e-6)
    np.testing.assert_allclose(out[[0, 2]], 0.0, atol=1e-6)
    # 128 x 64 (portrait) at size 32: short side 64 -> 32, long 128 -> 64, rows 16..47 kept; the
    # top/bottom quarters are black, the middle half white: away from the edges the values are exact
    tall = np.zeros((128, 64, 3), np.float32)
    tall[32:96] = 1.0
    out = clip_preprocess(tall, 32, MEAN, STD) * STD[:, None, None] + MEAN[:, None, None]
    np.testing.assert_allclose(out[:, 2:-2], 1.0, atol=1e-6)


def test_square_pad_uses_the_crop_background():
    image = np.full((10, 30, 3), 1.0, np.float32)  # white background
    mask = np.zeros((10, 30), bool)
    mask[2:8, 5:25] = True
    image[mask] = [0.5, 0.1, 0.1]
    padded = square_pad(Crop(image, 0, (0, 0, 30, 10), mask), fallback=MEAN)
    assert padded.shape == (30, 30, 3)
    np.testing.assert_array_equal(padded[10:20], image)
    np.testing.assert_array_equal(padded[:10], 1.0)
    np.testing.assert_array_equal(padded[20:], 1.0)
    full = np.ones((4, 2), bool)  # the mask fills the crop: pad with the fallback colour
    padded = square_pad(Crop(np.zeros((4, 2, 3), np.float32), 0, (0, 0, 2, 4), full), fallback=MEAN)
    np.testing.assert_allclose(padded[:, 0], np.broadcast_to(MEAN, (4, 3)))


def test_encoder_protocol_shapes_and_norms(enc):
    assert isinstance(enc, Encoder)
    assert enc.model_id == "clip-onnx:tiny-clip" and enc.dim == 16
    x = enc.encode_images(_images(5))
    assert x.dtype == np.float32 and x.shape == (5, 16)
    np.testing.assert_allclose(np.linalg.norm(x, axis=1), 1.0, atol=1e-5)
    t = enc.encode_texts(["a mug", "a bicycle"])
    assert t.shape == (2, 16)
    np.testing.assert_allclose(t, enc.text.encode(["a mug", "a bicycle"]))


def test_image_batching_and_determinism(tiny_clip_dir, enc):
    images = _images(7)
    whole = enc.encode_images(images)
    singles = np.concatenate([enc.encode_images([im]) for im in images])
    np.testing.assert_allclose(whole, singles, atol=1e-5)
    np.testing.assert_allclose(whole, ClipEncoder(tiny_clip_dir, batch_size=3).encode_images(images), atol=1e-5)
    np.testing.assert_array_equal(whole, enc.encode_images(images))


def test_crops_are_padded_unless_asked_not_to(tiny_clip_dir, enc):
    images = _images(3, seed=1)
    crops = [Crop(im, i, (0, 0, im.shape[1], im.shape[0]), np.ones(im.shape[:2], bool)) for i, im in enumerate(images)]
    unpadded = ClipEncoder(tiny_clip_dir, pad_crops=False).encode_crops(crops)
    np.testing.assert_allclose(unpadded, enc.encode_images(images), atol=1e-6)
    padded = enc.encode_crops(crops)
    assert padded.shape == (3, 16) and not np.allclose(padded, unpadded, atol=1e-3)


def test_bad_image_is_refused(enc):
    with pytest.raises(ModelError, match=r"\[h, w, 3\]"):
        enc.encode_images([np.zeros((4, 4), np.float32)])


@pytest.mark.parametrize("missing", ["image.onnx", "text.onnx"])
def test_missing_file_is_a_model_error(tiny_clip_dir, tmp_path, missing):
    bad = shutil.copytree(tiny_clip_dir, tmp_path / "m")
    (bad / missing).unlink()
    with pytest.raises(ModelError, match=re.escape(missing)):
        ClipEncoder(bad)


def test_image_size_must_match_config(tiny_clip_dir, tmp_path):
    bad = shutil.copytree(tiny_clip_dir, tmp_path / "m")
    cfg = (bad / "config.json").read_text().replace('"image_size": 32', '"image_size": 64')
    (bad / "config.json").write_text(cfg)
    with pytest.raises(ModelError, match="image height 32 but config.json says 64"):
        ClipEncoder(bad)
