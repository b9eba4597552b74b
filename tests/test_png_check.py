"""hydra_server.serving.recording.png_check: a recorded frame's PNG checked whole before OpenCV
decodes it (corrupt ones through hydra-replay: tests/test_replay_hostile.py)."""

import struct
import zlib

import cv2
import numpy as np
import pytest

from hydra_server.serving.recording.png_check import checked_png


def png(image, **params):
    ok, buf = cv2.imencode(".png", image, [v for kv in params.items() for v in kv])
    assert ok
    return buf.tobytes()


def chunk(kind: bytes, body: bytes) -> bytes:
    return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))


@pytest.fixture
def image():
    return np.random.default_rng(0).integers(0, 255, (16, 16, 3), dtype=np.uint8)


def test_a_recorded_png_passes_and_decodes_the_same(image):
    data = png(image)
    assert checked_png(data) == data  # OpenCV writes the critical chunks only
    with_text = data[:33] + chunk(b"tEXt", b"k\0v") + data[33:]  # after IHDR
    out = checked_png(with_text)
    assert out == data and np.array_equal(cv2.imdecode(np.frombuffer(out, np.uint8), cv2.IMREAD_COLOR), image)


@pytest.mark.parametrize("edit, message", [
    (lambda d: d[:-12], "before its IEND chunk"),  # IEND is the last 12 bytes
    (lambda d: d[:8] + d[8:33].replace(b"IHDR", b"IHDX") + d[33:], "CRC does not match"),
    (lambda d: d[:33] + chunk(b"ABCD", b"") + d[33:], "an unknown critical chunk"),
    (lambda d: b"GIF89a" + d[6:], "no PNG signature"),
])
def test_a_damaged_png_is_refused(image, edit, message):
    with pytest.raises(ValueError, match=message):
        checked_png(edit(png(image)))


def test_only_8_bit_pngs(image):
    with pytest.raises(ValueError, match="a 16-bit PNG of colour type 2: expected an 8-bit"):
        checked_png(png(image.astype(np.uint16) * 257))
