"""Mutated copies of real files for the reader fuzz tests (tests/test_fuzz_readers.py).

Every mutator takes a ``random.Random`` and returns ``(label, value)``; a corpus is seeded, so a
run makes the same files every time and a label names a case to rerun. Byte mutators: truncation,
bit flips, overwritten runs, inserted and duplicated chunks, extreme integers at aligned offsets.
Structure mutators (JSON trees, YAML text): wrong types, oversized and deeply nested values,
missing and unknown keys.
"""

from __future__ import annotations

import json
import random
import resource
from collections.abc import Callable, Iterator
from typing import Any

__all__ = ["NESTED_DEPTH", "OVERSIZED", "byte_mutation", "corpus", "json_mutation", "peak_rss_mib", "text_mutation"]

OVERSIZED = 1 << 20  # characters of an oversized string
NESTED_DEPTH = 100_000  # brackets of a deeply nested value
_EXTREMES = (0, 1, 0x7F, 0x80, 0xFF, 0x7FFF, 0xFFFF, 0x7FFFFFFF, 0xFFFFFFFF, 2**63 - 1, 2**64 - 1)


def peak_rss_mib() -> float:
    """This process's peak resident memory so far (Linux reports KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _truncate(data: bytes, rng: random.Random) -> tuple[str, bytes]:
    cut = rng.choice((rng.randrange(min(len(data), 64) + 1), rng.randrange(len(data) + 1),
                      max(0, len(data) - rng.randrange(1, 65))))
    return f"truncate@{cut}", data[:cut]


def _bit_flips(data: bytes, rng: random.Random) -> tuple[str, bytes]:
    out = bytearray(data)
    where = []
    for _ in range(rng.randint(1, 8)):
        i = rng.randrange(len(out))
        out[i] ^= 1 << rng.randrange(8)
        where.append(i)
    return f"bitflip@{','.join(map(str, where))}", bytes(out)


def _overwrite(data: bytes, rng: random.Random) -> tuple[str, bytes]:
    i, n = rng.randrange(len(data)), rng.randint(1, 64)
    fill = rng.choice((b"\x00", b"\xff", bytes([rng.randrange(256)])))
    return f"overwrite@{i}+{n}", data[:i] + fill * n + data[i + n:]


def _insert(data: bytes, rng: random.Random) -> tuple[str, bytes]:
    i = rng.randrange(len(data) + 1)
    return f"insert@{i}", data[:i] + rng.randbytes(rng.randint(1, 256)) + data[i:]


def _duplicate(data: bytes, rng: random.Random) -> tuple[str, bytes]:
    i = rng.randrange(len(data))
    chunk = data[i:i + rng.randint(1, 4096)]
    return f"duplicate@{i}", data[:i] + chunk * rng.randint(2, 16) + data[i:]


def _extreme_int(data: bytes, rng: random.Random) -> tuple[str, bytes]:
    width = rng.choice((2, 4, 8))
    if len(data) < width:
        return _bit_flips(data, rng)
    i = rng.randrange(0, len(data) - width + 1, width) if rng.random() < 0.7 else rng.randrange(len(data) - width + 1)
    value = rng.choice(_EXTREMES) % (1 << (8 * width))
    return f"int{8 * width}@{i}={value:#x}", data[:i] + value.to_bytes(width, rng.choice(("little", "big"))) + data[i + width:]


_BYTE_MUTATORS = (_truncate, _bit_flips, _bit_flips, _overwrite, _insert, _duplicate, _extreme_int)


def byte_mutation(data: bytes, rng: random.Random) -> tuple[str, bytes]:
    """One random byte-level mutation of ``data`` (never ``data`` itself unless it is empty)."""
    if not data:
        return "empty", b""
    label, out = rng.choice(_BYTE_MUTATORS)(data, rng)
    return (label, out) if out != data else _bit_flips(data, rng)


def _hostile_value(rng: random.Random) -> tuple[str, Any]:
    return rng.choice((
        ("null", None), ("true", True), ("int", 7), ("negative", -1), ("huge-int", 2**63), ("float", 0.5),
        ("nan", float("nan")), ("inf", float("inf")), ("string", "x"), ("empty-string", ""),
        ("oversized-string", "A" * OVERSIZED), ("list", [1, "a", None]), ("empty-list", []),
        ("dict", {"k": [1]}), ("long-list", list(range(100_000))),
    ))


def _paths(tree: Any, prefix: tuple = ()) -> Iterator[tuple]:
    yield prefix
    if isinstance(tree, dict):
        for k, v in tree.items():
            yield from _paths(v, (*prefix, k))
    elif isinstance(tree, list):
        for i, v in enumerate(tree[:16]):
            yield from _paths(v, (*prefix, i))


def json_mutation(tree: Any, rng: random.Random) -> tuple[str, Any]:
    """A copy of a JSON tree with one node replaced by a hostile value, removed, or joined by an
    unknown key; or the whole tree nested ``NESTED_DEPTH`` deep (returned as text: the
    ``json`` module cannot write what its reader cannot read)."""
    if rng.random() < 0.06:
        return "nested", "[" * NESTED_DEPTH + "]" * NESTED_DEPTH
    tree = json.loads(json.dumps(tree))
    path = rng.choice(list(_paths(tree)))
    what, value = _hostile_value(rng)
    if not path:
        return f"root={what}", value
    parent = tree
    for key in path[:-1]:
        parent = parent[key]
    action = rng.random()
    if action < 0.15 and isinstance(parent, dict):
        del parent[path[-1]]
        return f"del:{'/'.join(map(str, path))}", tree
    if action < 0.25 and isinstance(parent, dict):
        parent["unknown_field"] = value
        return f"add:{'/'.join(map(str, path[:-1]))}/unknown_field={what}", tree
    parent[path[-1]] = value
    return f"set:{'/'.join(map(str, path))}={what}", tree


def text_mutation(text: str, rng: random.Random) -> tuple[str, str]:
    """A YAML- or JSON-ish text mutated as text: a line dropped, duplicated or cut, a value
    replaced by a hostile one, a deep nesting or an oversized line inserted, or bytes mutated."""
    lines = text.splitlines(keepends=True) or [""]
    i = rng.randrange(len(lines))
    kind = rng.randrange(7)
    if kind == 0:
        return f"drop-line{i}", "".join(lines[:i] + lines[i + 1:])
    if kind == 1:
        return f"dup-line{i}", "".join(lines[:i + 1] + lines[i:i + 1] * rng.randint(2, 50) + lines[i + 1:])
    if kind == 2:
        head, sep, _ = lines[i].partition(":")
        value = rng.choice(("[", "{", "]", "*anchor", "&a [*a, *a]", "!!python/object:os.system", "-1",
                            "1e999", "~", "'unterminated", "[" * 2000, "x" * 100_000))
        return f"value-line{i}", "".join(lines[:i] + [f"{head}{sep or ':'} {value}\n"] + lines[i + 1:])
    if kind == 3:
        return f"nested-line{i}", "".join(lines[:i] + ["x: " + "[" * 5000 + "\n"] + lines[i:])
    if kind == 4:
        return f"tab-line{i}", "".join(lines[:i] + ["\t" + lines[i]] + lines[i + 1:])
    if kind == 5:
        return f"cut-line{i}", "".join(lines[:i]) + lines[i][:rng.randrange(len(lines[i]) + 1)]
    label, out = byte_mutation(text.encode(), rng)
    return label, out.decode("utf-8", "replace")


def corpus(make: Callable[[random.Random], tuple[str, Any]], n: int, seed: int) -> Iterator[tuple[int, str, Any]]:
    """``n`` cases ``(index, label, value)`` from ``make``, seeded by ``(seed, index)``: case i
    is the same whatever ``n`` is, so a long run extends a short one."""
    for i in range(n):
        label, value = make(random.Random(seed * 1_000_003 + i))
        yield i, label, value
