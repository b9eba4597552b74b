"""JSON from a file that may come from anywhere, parsed within named bounds, and JSON written to
the standard. :func:`loads` checks a text's size, nesting depth and element count with a scan of
its structural characters (C-speed byte operations, then a loop over at most the allowed brackets)
before the parser sees it, so no input drives Python's recursive parser into ``RecursionError`` or
builds more objects than the bounds allow. :func:`dumps` never writes ``NaN`` or ``Infinity``
(not JSON: Foxglove and other readers refuse them): a non-finite number is written as null.
Standard library only, so every reader (and the robot's writer) can use it.
"""
from __future__ import annotations

import json
import math
from itertools import accumulate

__all__ = ["MAX_DEPTH", "MAX_ELEMENTS", "MAX_INT_DIGITS", "JSONLimitError", "dumps", "loads"]

# Containers inside containers. Every record the project writes nests 4 deep at most (a plan
# input's goal.path points); Python's parser recurses once per level (~1000 levels end in
# RecursionError), so anything deeper is refused before it is parsed.
MAX_DEPTH = 32
# Elements of one text: its commas and opening brackets, outside strings (about its number of
# values: each value past a container's first takes a comma). A plan input holds ~3500 at most (1000 goal-path points, 64 observations),
# a plan's stats ~5000 (5 x a horizon of 1000); each parsed value costs ~30-100 bytes of Python
# objects, so this bounds a parse at a few MB whatever the text's size.
MAX_ELEMENTS = 1 << 16
# Digits of one integer literal: a seed (2^64) has 20. Python 3.10 converts long literals in
# quadratic time; 3.11 refuses more than 4300 digits.
MAX_INT_DIGITS = 40

_STRUCTURE = b'"[]{},'
_NOT_STRUCTURE = bytes(b for b in range(256) if b not in _STRUCTURE)
_STEP = {ord("["): 1, ord("{"): 1, ord("]"): -1, ord("}"): -1}


class JSONLimitError(ValueError):
    """A text over one of the bounds (the message names the bound and the value)."""


def _parse_int(text: str) -> int:
    digits = len(text.lstrip("-"))
    if digits > MAX_INT_DIGITS:
        raise JSONLimitError(f"an integer of {digits} digits exceeds the limit of {MAX_INT_DIGITS} (MAX_INT_DIGITS)")
    return int(text)


def check(data: bytes, *, max_depth: int = MAX_DEPTH, max_elements: int = MAX_ELEMENTS) -> None:
    """JSONLimitError when ``data`` (UTF-8 JSON text) nests deeper than ``max_depth`` or holds more
    than ``max_elements`` values, ValueError when its strings or brackets do not pair up; exact for
    valid JSON, and never below what a parser of an invalid text meets before its first error."""
    if b"\\" in data:  # escapes only matter inside strings: an escaped quote does not end one
        data = data.replace(b"\\\\", b"").replace(b'\\"', b"")
    s = data.translate(None, _NOT_STRUCTURE)
    quotes = s.count(b'"')
    if quotes % 2:
        raise ValueError("an unterminated string")
    # Each string is a key or a value: a text within the bounds has at most 2 strings a value.
    if quotes > 4 * (max_elements + 1):
        raise JSONLimitError(f"{quotes // 2} strings: more than {max_elements} elements (MAX_ELEMENTS)")
    if quotes:
        s = b"".join(s.split(b'"')[0::2])  # what lies outside the strings
    opened, closed = s.count(b"[") + s.count(b"{"), s.count(b"]") + s.count(b"}")
    if opened > max_depth:  # only then can it nest deeper than the limit
        # Within the element bound the brackets are at most 2 x MAX_ELEMENTS: a longer text is
        # measured on that many (its depth there is a lower bound), then refused for its elements.
        brackets = s.translate(None, b",")[:2 * max_elements + 2]
        depth = max(accumulate(_STEP[c] for c in brackets))
        if depth > max_depth:
            raise JSONLimitError(f"nested {depth}{'+' if len(brackets) < opened + closed else ''} deep, "
                                 f"beyond the limit of {max_depth} (MAX_DEPTH)")
    elements = opened + s.count(b",")
    if elements > max_elements:
        raise JSONLimitError(f"{elements} elements exceed the limit of {max_elements} (MAX_ELEMENTS)")
    if closed > opened:
        raise ValueError("more closing brackets than opening ones")


def loads(data: bytes | bytearray | memoryview | str, *, max_bytes: int, max_depth: int = MAX_DEPTH,
          max_elements: int = MAX_ELEMENTS):
    """``data`` (UTF-8 JSON) parsed, after checking it is at most ``max_bytes`` long and within the
    depth and element bounds (:func:`check`). ValueError otherwise, JSONLimitError for a bound;
    the caller names the field. ``NaN`` and ``Infinity`` literals are read (as floats): what
    they mean is for the field's own check."""
    raw = data.encode() if isinstance(data, str) else bytes(data)
    if len(raw) > max_bytes:
        raise JSONLimitError(f"{len(raw)} bytes exceed the limit of {max_bytes}")
    check(raw, max_depth=max_depth, max_elements=max_elements)
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as e:
        raise ValueError(f"not UTF-8 text ({e.reason} at byte {e.start})") from None
    return json.loads(text, parse_int=_parse_int)


def _finite(x):
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, dict):
        return {k: _finite(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_finite(v) for v in x]
    return x


def dumps(obj, **kwargs) -> str:
    """``json.dumps(obj, **kwargs)``, standard JSON: a non-finite float becomes null."""
    try:
        return json.dumps(obj, allow_nan=False, **kwargs)
    except ValueError:  # the rare message with a non-finite number: walked once more, and written
        return json.dumps(_finite(obj), allow_nan=False, **kwargs)
