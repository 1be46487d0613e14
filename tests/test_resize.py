"""The core's image resize against Pillow's antialiased BILINEAR resize."""

from __future__ import annotations

import numpy as np
import pytest
from tempsample_rs import _core
from tempsample_rs.errors import InvalidArgumentError

Image = pytest.importorskip("PIL.Image")

#: Largest per-pixel difference from Pillow we accept. The kernel follows Pillow's
#: fixed-point steps and filters the width first, as Pillow does for the common cases (equal
#: to it on 224x224 -> 96x96 and 480x640 -> 224x224). Recent Pillow filters the height first
#: when the height shrinks much more than the width; the uint8 image between the passes then
#: rounds differently: 1 at most (about 3% of the pixels in a sweep of random sizes).
PIL_BOUND = 1


def pil_resize(img: np.ndarray, h: int, w: int) -> np.ndarray:
    mode = "L" if img.shape[2] == 1 else "RGB"
    pil = Image.fromarray(img[..., 0] if mode == "L" else img, mode)
    out = np.asarray(pil.resize((w, h), Image.BILINEAR))
    return out.reshape(h, w, img.shape[2])


def smooth_image(h: int, w: int, c: int, seed: int) -> np.ndarray:
    """Noise plus gradients: both sharp edges and smooth regions."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:h, 0:w]
    base = (x * 255 // max(w - 1, 1) + y * 128 // max(h - 1, 1))[..., None]
    noise = rng.integers(0, 256, size=(h, w, c))
    return ((base + noise) % 256).astype(np.uint8)


@pytest.mark.parametrize(
    "src, dst",
    [
        ((224, 224), (96, 96)),  # downscale 2.33x
        ((480, 640), (224, 224)),  # different factors per axis
        ((96, 96), (224, 224)),  # upscale
        ((100, 60), (100, 33)),  # one axis unchanged
        ((37, 53), (64, 20)),  # up one axis, down the other
        ((8, 8), (1, 1)),
    ],
)
@pytest.mark.parametrize("channels", [3, 1])
def test_matches_pillow_bilinear(src, dst, channels):
    img = smooth_image(*src, channels, seed=src[0] + dst[1])
    got = _core.resize_images(img, *dst)
    want = pil_resize(img, *dst)
    assert got.shape == want.shape
    diff = np.abs(got.astype(np.int16) - want.astype(np.int16))
    worst = int(diff.max())
    assert worst <= PIL_BOUND, f"max diff {worst} at {np.argwhere(diff == worst)[0]}"


@pytest.mark.parametrize("src, dst", [((224, 224), (96, 96)), ((480, 640), (224, 224))])
def test_equals_pillow_on_common_downscales(src, dst):
    img = smooth_image(*src, 3, seed=7)
    np.testing.assert_array_equal(_core.resize_images(img, *dst), pil_resize(img, *dst))


def test_batches_layouts_and_threads():
    imgs = np.stack([smooth_image(50, 70, 3, seed=i) for i in range(6)]).reshape(2, 3, 50, 70, 3)
    hwc = _core.resize_images(imgs, 20, 30, "hwc", threads=1)
    assert hwc.shape == (2, 3, 20, 30, 3)
    chw = _core.resize_images(imgs, 20, 30, "chw", threads=2)
    assert chw.shape == (2, 3, 3, 20, 30)
    np.testing.assert_array_equal(chw, np.moveaxis(hwc, -1, -3))
    np.testing.assert_array_equal(hwc[1, 2], pil_resize(imgs[1, 2], 20, 30))
    same = _core.resize_images(imgs, 50, 70, "chw")
    np.testing.assert_array_equal(same, np.moveaxis(imgs, -1, -3))


def test_bad_arguments_are_typed():
    img = np.zeros((4, 4, 3), np.uint8)
    with pytest.raises(InvalidArgumentError, match="layout"):
        _core.resize_images(img, 2, 2, "nhwc")
    with pytest.raises(InvalidArgumentError, match="at least 1"):
        _core.resize_images(img, 0, 2)
    with pytest.raises(InvalidArgumentError, match="H, W, C"):
        _core.resize_images(np.zeros((4, 4), np.uint8), 2, 2)
