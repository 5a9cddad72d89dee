"""vipcdata.streaming.pair_kernels against brute-force numpy: the one-pass composition (composite,
light, background), the thresholded silhouette and the box of packed silhouette rows."""

import cv2
import numpy as np

from vipcdata.images import composite
from vipcdata.streaming.pair_kernels import brightest_at_least, compose_crop, packed_box


def random_case(rng, size=40, h=17, w=29, channels=4):
    planes = rng.integers(0, 256, (channels, h, w), dtype=np.uint8)
    background = rng.integers(0, 256, (3, size, size), dtype=np.uint8)
    sil = (rng.random((size, size)) < 0.5).astype(np.uint8)
    y0, x0 = int(rng.integers(0, size - h + 1)), int(rng.integers(0, size - w + 1))
    return planes, background, sil, y0, x0


def test_compose_crop_without_light_is_composite_then_background_outside_the_silhouette():
    rng = np.random.default_rng(0)
    for channels in (4, 3):
        planes, background, sil, y0, x0 = random_case(rng, channels=channels)
        h, w = planes.shape[1:]
        alpha = planes[3] if channels == 4 else np.full((h, w), 255, np.uint8)
        out = background.copy()
        compose_crop(planes, alpha, out, y0, x0, sil, np.ones(3, np.float32), np.float32(0),
                     np.float32(0), np.linspace(-1, 1, 40, dtype=np.float32))
        obj = composite(planes, "black")  # (3, h, w): cv2's rounding of c a / 255
        crop = (slice(None), slice(y0, y0 + h), slice(x0, x0 + w))
        merged = np.minimum(obj.astype(int) + background[crop] * (1 - sil[crop[1:]]), 255)
        assert np.array_equal(out[crop], merged)
        untouched = np.ones(out.shape, bool)
        untouched[crop] = False
        assert np.array_equal(out[untouched], background[untouched])


def test_compose_crop_lights_as_the_float_field_rounds():
    rng = np.random.default_rng(1)
    planes, background, sil, y0, x0 = random_case(rng, h=31, w=23)
    h, w = planes.shape[1:]
    gains = rng.uniform(0.4, 2.1, 3).astype(np.float32)
    coords = np.linspace(-1, 1, 40, dtype=np.float32)
    rows, columns = np.float32(0.25), np.float32(-0.2)
    out = background.copy()
    compose_crop(planes, planes[3], out, y0, x0, sil, gains, rows, columns, coords)
    obj = (planes[:3].astype(np.int64) * planes[3] + 127) // 255
    field = 1 + float(rows) * coords[y0:y0 + h, None].astype(np.float64) + \
        float(columns) * coords[x0:x0 + w].astype(np.float64)
    field = field * gains[:, None, None]
    lit = np.clip(np.floor(obj * field + 0.5), 0, 255)
    crop = (slice(None), slice(y0, y0 + h), slice(x0, x0 + w))
    ref = np.minimum(lit + background[crop] * (1 - sil[crop[1:]]), 255)
    diff = np.abs(out[crop].astype(int) - ref)
    assert diff.max() <= 1  # float32 against float64 at halves
    assert (diff == 0).mean() > 0.999
    assert (lit > obj).any() and (lit < obj).any() and (lit == 255).any()  # a real light


def test_brightest_at_least_is_any_channel_at_the_level():
    image = np.random.default_rng(3).integers(0, 256, (3, 37, 37), dtype=np.uint8)
    for level in (0, 1, 26, 200, 255):
        sil = brightest_at_least(image, level)
        assert sil.dtype == np.uint8
        assert np.array_equal(sil, (image >= level).any(0).astype(np.uint8))


def test_packed_box_is_bounding_rect():
    rng = np.random.default_rng(2)
    for width in (64, 61, 8, 224):
        cases = [np.zeros((width, width), np.uint8)]  # empty
        one = np.zeros((width, width), np.uint8)
        one[width - 1, width - 1] = 1
        cases.append(one)
        for _ in range(30):
            mask = np.zeros((width, width), np.uint8)
            y, x = rng.integers(0, width, 2)
            hh, ww = rng.integers(1, width + 1, 2)
            mask[y:y + hh, x:x + ww] = rng.random(mask[y:y + hh, x:x + ww].shape) < 0.3
            cases.append(mask)
        cases.append(np.ones((width, width), np.uint8))
        for mask in cases:
            assert packed_box(np.packbits(mask, axis=-1), width) == cv2.boundingRect(mask)
