"""hydra_client.bounded_json: JSON parsed within a depth and an element bound checked before the
parser runs (exact for valid JSON, never below what a parser of an invalid text meets), and JSON
written without the NaN and Infinity literals. The limits at their boundaries:
tests/test_recording_limits.py."""

import json
import math
import random
import sys

import pytest

from hydra_client import bounded_json as bj


@pytest.mark.parametrize("text, depth, elements", [
    ('{"a": [1, 2, {"b": "x\\"[[[,,,"}]}', 3, 5),   # brackets and commas inside strings do not count
    ('["\\\\", "[", "\\\\\\"["]', 1, 3),             # escaped backslashes before quotes
    ('"just a string"', 0, 0),
    ('[[], {}, [[]]]', 3, 7),
    ("12", 0, 0),
])
def test_structure_inside_strings_does_not_count(text, depth, elements):
    assert bj.loads(text, max_bytes=1000) == json.loads(text)
    if depth:
        with pytest.raises(bj.JSONLimitError, match="MAX_DEPTH"):
            bj.loads(text, max_bytes=1000, max_depth=depth - 1)
    bj.loads(text, max_bytes=1000, max_depth=depth)
    if elements:
        with pytest.raises(bj.JSONLimitError, match="MAX_ELEMENTS"):
            bj.loads(text, max_bytes=1000, max_elements=elements - 1)
    bj.loads(text, max_bytes=1000, max_elements=elements)


@pytest.mark.parametrize("text, message", [
    ('["unterminated', "an unterminated string"),
    ("]]]]", "more closing brackets"),
    (b'["\xff"]', "not UTF-8"),
    ("[1, 2", "Expecting"),
])
def test_invalid_text_is_a_value_error(text, message):
    with pytest.raises(ValueError, match=message):
        bj.loads(text, max_bytes=1000)


def test_what_passes_the_check_never_recurses_past_it():
    """Random texts of JSON's structural characters: whatever the check lets through, the parser
    reads (or refuses) without nesting deeper than the bound, here well under a lowered
    recursion limit."""
    rng = random.Random(0)
    alphabet = '[[[[{{]]}},,"""\\:0a '
    limit = sys.getrecursionlimit()
    sys.setrecursionlimit(200)
    try:
        for _ in range(3000):
            text = "".join(rng.choice(alphabet) for _ in range(rng.randrange(1, 400)))
            try:
                bj.loads(text, max_bytes=1000, max_depth=32)
            except bj.JSONLimitError:
                continue
            except ValueError:  # invalid JSON: refused, never a RecursionError
                continue
    finally:
        sys.setrecursionlimit(limit)


def test_dumps_writes_standard_json():
    doc = {"a": 1.5, "b": [math.nan, math.inf, -math.inf], "c": {"d": (1, math.nan)}}
    assert bj.dumps(doc) == '{"a": 1.5, "b": [null, null, null], "c": {"d": [1, null]}}'
    assert bj.dumps({"x": [1.0, 2]}, separators=(",", ":")) == json.dumps({"x": [1.0, 2]}, separators=(",", ":"))
