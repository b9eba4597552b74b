"""The one way a camera frame becomes the model's S x S input, shared by serving and training.

Frames within 4:3 either way are resized to the square input with area interpolation (the mild
anisotropic squash a 4:3 camera gets); serving refuses a wider or taller frame, training data is
centre-cropped to 4:3 first. The size a PNG or JPEG file declares is read from its header
(:func:`encoded_size`), so every reader can refuse an oversized frame before a decoder allocates
it. NumPy and OpenCV only: no torch, so decode threads start no OpenMP team and the robot side
could use it too.
"""

from __future__ import annotations

import struct

import cv2
import numpy as np

__all__ = ["JPEG_SOI", "MAX_ASPECT", "MAX_FRAME_PIXELS", "PNG_SIGNATURE", "centre_crop", "encoded_size", "jpeg_size", "png_size",
           "to_model_size", "within_aspect"]

# Aspect ratios within 4:3 either way are resized to the model's square input.
MAX_ASPECT = 4.0 / 3.0
# The largest frame a reader of files decodes (bag images, dataset frames): a camera's is a few
# megapixels, and a JPEG header may declare 65535 x 65535 in a few bytes. 64 Mpx = 8192 x 8192,
# 192 MiB of BGR.
MAX_FRAME_PIXELS = 8192 * 8192
# How an encoded frame starts, and the JPEG markers that carry its size: a reader can check the
# size a file declares before a decoder allocates it.
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
JPEG_SOI = b"\xff\xd8\xff"
# Start-of-frame markers carrying the image size (all SOFn except DHT C4, JPG C8 and DAC CC).
JPEG_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}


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


def png_size(data: bytes) -> tuple[int, int] | None:
    """(width, height) from a PNG's IHDR chunk, or None when it has none."""
    # IHDR is always the first chunk: length(4) "IHDR" width(4) height(4), big-endian.
    if len(data) < 24 or data[12:16] != b"IHDR":
        return None
    w, h = struct.unpack(">II", data[16:24])
    return w, h


def jpeg_size(data: bytes) -> tuple[int, int] | None:
    """(width, height) from the first start-of-frame segment, walking the segment headers only."""
    i, n = 2, len(data)
    while i + 4 <= n:
        if data[i] != 0xFF:
            return None
        marker = data[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        if marker in (0x01,) or 0xD0 <= marker <= 0xD7:  # standalone markers, no length
            i += 2
            continue
        if marker in (0xD9, 0xDA):  # end of image / start of scan before any frame header
            return None
        (length,) = struct.unpack(">H", data[i + 2:i + 4])
        if length < 2:
            return None
        if marker in JPEG_SOF:
            if i + 9 > n:
                return None
            h, w = struct.unpack(">HH", data[i + 5:i + 9])
            return w, h
        i += 2 + length
    return None


def encoded_size(data: bytes) -> tuple[int, int] | None:
    """(width, height) a PNG or JPEG file declares, read from its header alone; None for any
    other file or a header without a size."""
    if data.startswith(PNG_SIGNATURE):
        return png_size(data)
    if data.startswith(JPEG_SOI):
        return jpeg_size(data)
    return None
