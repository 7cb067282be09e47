"""Eq. (10): floor/ceil pixel bounds, clamping to the image, 64x64 resize, no crop for no detection."""

import math

import numpy as np
import pytest

from ccisac_camera import crops
from ccisac_msgs_py.types import ContractError, Detection


def test_bounds_follow_eq_10():
    xc, yc, w, h = 0.5003, 0.3001, 0.0311, 0.0457
    x0, x1, y0, y1 = crops.crop_bounds((xc, yc, w, h), 960, 540)
    assert (x0, x1) == (math.floor(960 * (xc - w / 2)), math.ceil(960 * (xc + w / 2)))
    assert (y0, y1) == (math.floor(540 * (yc - h / 2)), math.ceil(540 * (yc + h / 2)))


def test_bounds_are_clamped_to_the_image():
    expected = (0, math.ceil(960 * 0.06), math.floor(540 * 0.94), 540)
    assert crops.crop_bounds((0.01, 0.99, 0.1, 0.1), 960, 540) == expected


def test_crop_content_and_size():
    rng = np.random.default_rng(0)
    img = rng.integers(0, 256, (540, 960, 3), dtype=np.uint8)
    det = Detection(stamp_ns=5, detected=True, x_c=0.25, y_c=0.5, w=64 / 960, h=64 / 540, score=0.9)
    crop = crops.make_crop(img, det)
    assert crop.image.shape == (64, 64, 3) and crop.stamp_ns == 5
    # a 64x64 box is taken as is: the crop equals the pixels of eq. (10)
    assert np.array_equal(crop.image, img[238:302, 208:272])
    small = Detection(stamp_ns=5, detected=True, x_c=0.5, y_c=0.5, w=10 / 960, h=8 / 540, score=0.9)
    assert crops.make_crop(img, small).image.shape == (64, 64, 3)


def test_no_detection_has_no_crop():
    img = np.zeros((540, 960, 3), np.uint8)
    assert crops.make_crop(img, Detection.none(3)) is None


def test_bad_box_is_rejected():
    with pytest.raises(ContractError, match="box_xywh"):
        crops.crop_bounds((0.5, 0.5, float("nan"), 0.1), 960, 540)
    with pytest.raises(ContractError, match="rgb"):
        crops.crop_pixels(np.zeros((10, 10)), (0.5, 0.5, 0.1, 0.1))
