"""Eq. (10) of the paper: the UAV crop i_c cut from the frame with the detector box, resized for V2EDA.

    i_c = I[ floor(W_I x_b) : ceil(W_I x_e),  floor(H_I y_b) : ceil(H_I y_e) ]
    x_b = x_c - w/2,  x_e = x_c + w/2,  y_b = y_c - h/2,  y_e = y_c + h/2

with the normalised box ``[x_c, y_c, w, h]`` of eq. (9). The pixel bounds are clamped to the image
(a box that reaches over the border is cut at the border) and the crop is resized to
``types.CROP_SIZE_PX`` squared (64x64, docs/reference.md section 2) with OpenCV's area interpolation when
shrinking and bilinear when enlarging. A box that leaves no pixel inside the image has no crop.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from ccisac_msgs_py.types import CROP_SIZE_PX, ContractError, Crop, Detection


def crop_bounds(box_xywh, width_px: int, height_px: int) -> tuple[int, int, int, int]:
    """Eq. (10) pixel bounds ``(x0, x1, y0, y1)`` (half-open, clamped to the image) of a normalised box."""
    xc, yc, w, h = (float(v) for v in box_xywh)
    if not all(math.isfinite(v) for v in (xc, yc, w, h)) or w <= 0 or h <= 0:
        raise ContractError(f"box_xywh: expected finite values with w, h > 0, got {box_xywh}")
    x0 = math.floor(width_px * (xc - w / 2))
    x1 = math.ceil(width_px * (xc + w / 2))
    y0 = math.floor(height_px * (yc - h / 2))
    y1 = math.ceil(height_px * (yc + h / 2))
    return max(0, x0), min(width_px, x1), max(0, y0), min(height_px, y1)


def crop_pixels(rgb: np.ndarray, box_xywh) -> np.ndarray | None:
    """The raw eq. (10) crop (h, w, 3) of an RGB frame (H, W, 3), or None if nothing is inside the image."""
    img = np.asarray(rgb)
    if img.ndim != 3 or img.shape[2] != 3:
        raise ContractError(f"rgb: expected an (H, W, 3) image, got shape {img.shape}")
    x0, x1, y0, y1 = crop_bounds(box_xywh, img.shape[1], img.shape[0])
    if x1 <= x0 or y1 <= y0:
        return None
    return img[y0:y1, x0:x1]


def make_crop(rgb: np.ndarray, detection: Detection, size_px: int = CROP_SIZE_PX) -> Crop | None:
    """Eq. (10) crop of ``detection`` resized to ``size_px`` squared; None for "no detection"."""
    if not detection.detected:
        return None
    patch = crop_pixels(rgb, detection.box_xywh)
    if patch is None:
        return None
    enlarge = patch.shape[0] < size_px or patch.shape[1] < size_px
    resized = cv2.resize(np.ascontiguousarray(patch, dtype=np.uint8), (size_px, size_px),
                         interpolation=cv2.INTER_LINEAR if enlarge else cv2.INTER_AREA)
    return Crop(stamp_ns=detection.stamp_ns, image=resized)
