"""A recorded frame's PNG checked whole before a decoder sees it: every chunk's length and CRC,
the image data a complete zlib stream of exactly the size its header implies (decompressed
within that size), every row's filter valid. So a corrupt frame is one error naming its field,
never libpng's own complaints on stderr ("IDAT: incorrect data check") beside it; the decoder is
handed the critical chunks only (no ancillary chunk to warn about). The recorder writes 8-bit,
non-interlaced PNGs (OpenCV's encoder): nothing else is accepted.
"""
from __future__ import annotations

import struct
import zlib

__all__ = ["SIGNATURE", "checked_png"]

SIGNATURE = b"\x89PNG\r\n\x1a\n"
_CHANNELS = {0: 1, 2: 3, 3: 1, 4: 2, 6: 4}  # colour type -> samples a pixel
_CRITICAL = (b"IHDR", b"PLTE", b"IDAT", b"IEND")


def _chunks(data: bytes):
    """(type, data) of each chunk up to IEND; ValueError for one cut, with a bad CRC, or unknown
    and critical."""
    pos = len(SIGNATURE)
    while True:
        if pos + 12 > len(data):
            raise ValueError(f"the PNG ends at byte {len(data)} before its IEND chunk")
        n, kind = struct.unpack_from(">I4s", data, pos)
        end = pos + 12 + n
        if end > len(data):
            raise ValueError(f"PNG chunk {kind!r} at byte {pos}: its {n} bytes run past the end")
        if zlib.crc32(memoryview(data)[pos + 4:end - 4]) != struct.unpack_from(">I", data, end - 4)[0]:
            raise ValueError(f"PNG chunk {kind!r} at byte {pos}: its CRC does not match")
        if kind[:1].isupper() and kind not in _CRITICAL:
            raise ValueError(f"PNG chunk {kind!r} at byte {pos}: an unknown critical chunk")
        yield kind, data[pos + 8:end - 4]
        if kind == b"IEND":
            return
        pos = end


def _chunk(kind: bytes, body: bytes) -> bytes:
    return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))


def checked_png(data: bytes) -> bytes:
    """``data`` (a PNG) with its critical chunks only, after checking it whole (module doc);
    ValueError saying what is wrong."""
    if not data.startswith(SIGNATURE):
        raise ValueError("not a PNG (no PNG signature)")
    kept = {kind: [] for kind in _CRITICAL}
    for kind, body in _chunks(data):
        if kind in kept:
            kept[kind].append(body)
    if len(kept[b"IHDR"]) != 1 or len(kept[b"IHDR"][0]) != 13:
        raise ValueError("expected one 13-byte IHDR chunk")
    w, h, depth, colour, _, _, interlace = struct.unpack(">IIBBBBB", kept[b"IHDR"][0])
    if depth != 8 or interlace or colour not in _CHANNELS:
        raise ValueError(f"a {depth}-bit{' interlaced' if interlace else ''} PNG of colour type {colour}: expected an "
                         f"8-bit, non-interlaced one (as the recorder writes)")
    row = w * _CHANNELS[colour] + 1  # a filter byte, then the row's samples
    size = row * h
    d = zlib.decompressobj()
    try:
        raw = d.decompress(b"".join(kept[b"IDAT"]), size + 1)
        if len(raw) == size and not d.eof:
            raw += d.decompress(d.unconsumed_tail, 1)
    except zlib.error as e:
        raise ValueError(f"its image data does not decompress ({e})") from None
    if len(raw) != size or not d.eof or d.unused_data:
        raise ValueError(f"its image data is not the {size} bytes a {w}x{h} image holds, as one zlib stream")
    if max(raw[::row], default=0) > 4:
        raise ValueError("a row has an unknown filter type")
    return SIGNATURE + b"".join(_chunk(kind, body) for kind in _CRITICAL for body in kept[kind])
