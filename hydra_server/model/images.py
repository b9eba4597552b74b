"""The one way a camera frame becomes the model's S x S input, shared by serving and training.

Frames within 4:3 either way are resized to the square input with area interpolation (the mild
anisotropic squash a 4:3 camera gets); serving refuses a wider or taller frame, training data is
centre-cropped to 4:3 first. NumPy and OpenCV only: no torch, so decode threads start no OpenMP
team and the robot side could use it too.
"""

from __future__ import annotations

import cv2
import numpy as np

__all__ = ["MAX_ASPECT", "within_aspect", "centre_crop", "to_model_size"]

# Aspect ratios within 4:3 either way are resized to the model's square input.
MAX_ASPECT = 4.0 / 3.0


def within_aspect(width: int, height: int) -> bool:
    """Whether a ``width`` x ``height`` frame may be squashed to the square input."""
    return max(width, height) / min(width, height) <= MAX_ASPECT + 1e-9


def centre_crop(image: np.ndarray) -> np.ndarray:
    """(H, W, C) -> its centre, cropped to at most 4:3 either way (a view; unchanged within it)."""
    h, w = image.shape[:2]
    if w > h * MAX_ASPECT:
        cw = int(round(h * MAX_ASPECT))
        x0 = (w - cw) // 2
        return image[:, x0:x0 + cw]
    if h > w * MAX_ASPECT:
        ch = int(round(w * MAX_ASPECT))
        y0 = (h - ch) // 2
        return image[y0:y0 + ch]
    return image


def to_model_size(image: np.ndarray, size: int) -> np.ndarray:
    """uint8 (H, W, 3) -> (size, size, 3) by area interpolation (the input itself when already
    that size). Per channel, so RGB and BGR give the same pixels."""
    if image.shape[0] != size or image.shape[1] != size:
        return cv2.resize(image, (size, size), interpolation=cv2.INTER_AREA)
    return image
