"""Mutators for fuzzing a reader of files, and the loop that runs a reader over them.

Each mutator takes a real, valid file (its bytes, or a JSON document it holds) and yields
:class:`Mutant` s: a name that says what was done (and reproduces it with the same seed) and the
bytes. Byte level: :func:`truncations` (every cut near the start and the end, where headers and
footers are, and spaced ones between), :func:`bit_flips`, :func:`insertions`, :func:`deletions`,
:func:`overwrites` (length-field values: 0, all ones, 2^31, 2^63), all at once in
:func:`byte_mutants`. JSON level: :func:`json_mutants` (a value nested past any depth limit,
oversized, of the wrong type, non-finite or huge, a key dropped or added) and :func:`nested_json`.
:func:`run` calls a target on each mutant and sorts the outcomes: it returned, it refused with an
expected exception (a reader's ValueError), or it crashed (anything else: a finding).

Reader-independent, standard library only: any reader's tests and benchmarks can use it.
"""
from __future__ import annotations

import json
import random
import re
import resource
import struct
import sys
import traceback
from collections import Counter
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field

__all__ = ["FuzzReport", "Mutant", "bit_flips", "byte_mutants", "deletions", "insertions", "json_mutants", "kind",
           "nested_json", "overwrites", "peak_rss_bytes", "run", "truncations"]

# Values a corrupted length or count field takes in practice, little-endian as MCAP, safetensors
# and most binary headers store them.
_INTERESTING = (b"\x00", b"\xff", b"\x7f", b"\x80", b"\x00" * 4, b"\xff" * 4, struct.pack("<I", 1 << 31),
                b"\x00" * 8, b"\xff" * 8, struct.pack("<Q", 1 << 63), struct.pack("<Q", 1 << 32))
# Stand-ins of the wrong type, or out of any sane range, for a JSON value.
_WRONG = (None, True, False, 0, -1, 2 ** 70, 1e308, -1e300, float("nan"), float("inf"), "", "x" * 64, [], {},
          [None], {"": None})


@dataclass(frozen=True)
class Mutant:
    """One mutated file: what was done to it, and its bytes."""

    name: str
    data: bytes


def truncations(data: bytes, *, edge: int = 120, middle: int = 16) -> Iterator[Mutant]:
    """``data`` cut at every offset in its first and last ``edge`` bytes (headers, footers) and at
    ``middle`` evenly spaced offsets between."""
    n = len(data)
    cuts = set(range(min(edge, n))) | set(range(max(0, n - edge), n))
    lo, hi = min(edge, n), max(0, n - edge)
    if hi > lo:
        cuts |= {lo + (hi - lo) * (i + 1) // (middle + 1) for i in range(middle)}
    for k in sorted(cuts):
        yield Mutant(f"truncate@{k}", data[:k])


def bit_flips(data: bytes, rng: random.Random, n: int, *, bits: int = 1) -> Iterator[Mutant]:
    """``n`` copies of ``data``, each with ``bits`` random bits flipped."""
    for _ in range(n):
        out = bytearray(data)
        at = sorted(rng.randrange(len(data) * 8) for _ in range(bits))
        for b in at:
            out[b // 8] ^= 1 << (b % 8)
        yield Mutant("flip@" + ",".join(map(str, at)), bytes(out))


def insertions(data: bytes, rng: random.Random, n: int, *, max_len: int = 16) -> Iterator[Mutant]:
    """``n`` copies of ``data``, each with 1..``max_len`` random bytes inserted at a random offset."""
    for _ in range(n):
        at, extra = rng.randrange(len(data) + 1), rng.randbytes(rng.randint(1, max_len))
        yield Mutant(f"insert@{at}+{len(extra)}", data[:at] + extra + data[at:])


def deletions(data: bytes, rng: random.Random, n: int, *, max_len: int = 16) -> Iterator[Mutant]:
    """``n`` copies of ``data``, each with 1..``max_len`` bytes removed at a random offset."""
    for _ in range(n):
        at = rng.randrange(len(data))
        k = rng.randint(1, max_len)
        yield Mutant(f"delete@{at}-{k}", data[:at] + data[at + k:])


def overwrites(data: bytes, rng: random.Random, n: int) -> Iterator[Mutant]:
    """``n`` copies of ``data``, each with a length-field value (:data:`_INTERESTING`) written over
    it at a random offset."""
    for _ in range(n):
        value = rng.choice(_INTERESTING)
        at = rng.randrange(max(1, len(data) - len(value) + 1))
        yield Mutant(f"overwrite@{at}={value.hex()}", data[:at] + value + data[at + len(value):])


def byte_mutants(data: bytes, rng: random.Random, n: int, *, edge: int = 120) -> Iterator[Mutant]:
    """Every truncation of :func:`truncations` (``edge``), then ``n`` of the other byte mutators,
    interleaved."""
    yield from truncations(data, edge=edge)
    kinds = (lambda: bit_flips(data, rng, 1, bits=rng.choice((1, 1, 2, 8))),
             lambda: insertions(data, rng, 1), lambda: deletions(data, rng, 1), lambda: overwrites(data, rng, 1))
    for i in range(n):
        yield from kinds[i % len(kinds)]()


def nested_json(depth: int, *, prefix: bytes = b'{"x":', closed: bool = False) -> bytes:
    """``prefix`` and ``depth`` opening brackets (closed again with ``closed``): what a recursive
    parser cannot read."""
    return prefix + b"[" * depth + (b"]" * depth + (b"}" if prefix.startswith(b"{") else b"") if closed else b"")


def _paths(doc, path=()) -> Iterator[tuple]:
    """The path (keys and indices) of every value in ``doc``, the root's included; long lists
    contribute their first few items."""
    yield path
    if isinstance(doc, dict):
        for k, v in doc.items():
            yield from _paths(v, path + (k,))
    elif isinstance(doc, list):
        for i, v in enumerate(doc[:4]):
            yield from _paths(v, path + (i,))


def _replaced(doc, path: tuple, value):
    """A copy of ``doc`` with the value at ``path`` replaced (``_DROP``: removed)."""
    if not path:
        return value
    head, rest = path[0], path[1:]
    out = dict(doc) if isinstance(doc, dict) else list(doc)
    if rest or value is not _DROP:
        out[head] = _replaced(doc[head], rest, value)
    else:
        del out[head]
    return out


_DROP = object()
_MARK = "\x00fuzz-mark\x00"


def _dump(doc) -> bytes:
    return json.dumps(doc).encode()  # NaN and Infinity as Python writes them: a reader meets them


def json_mutants(doc, rng: random.Random, n: int, *, deep: int = 100_000, big: int = 1 << 20) -> Iterator[Mutant]:
    """``n`` mutations of the JSON document ``doc``, each at a random value: nested ``deep``
    levels (as text: no encoder writes that), a string or list of ``big`` items, a value of the
    wrong type or out of range (:data:`_WRONG`), the key removed, an unknown key added."""
    paths = list(_paths(doc))
    for _ in range(n):
        path = rng.choice(paths)
        where = "/".join(map(str, path)) or "."
        kind = rng.choice(("nest", "nest_closed", "big_string", "big_list", "wrong", "wrong", "wrong", "drop", "add"))
        if kind.startswith("nest"):
            text = _dump(_replaced(doc, path, _MARK))
            mark = json.dumps(_MARK).encode()
            depth = rng.choice((33, 1000, deep))
            yield Mutant(f"json:{kind}{depth}@{where}",
                         text.replace(mark, nested_json(depth, prefix=b"", closed=kind == "nest_closed"), 1))
        elif kind == "big_string":
            yield Mutant(f"json:big_string@{where}", _dump(_replaced(doc, path, "A" * big)))
        elif kind == "big_list":
            yield Mutant(f"json:big_list@{where}", _dump(_replaced(doc, path, [0] * big)))
        elif kind == "wrong":
            value = rng.choice(_WRONG)
            yield Mutant(f"json:wrong@{where}={str(value)[:12]}", _dump(_replaced(doc, path, value)))
        elif kind == "drop" and path:
            yield Mutant(f"json:drop@{where}", _dump(_replaced(doc, path, _DROP)))
        else:
            parent = path[:-1] if path and not isinstance(_at(doc, path), dict) else path
            target = _at(doc, parent)
            if isinstance(target, dict):
                yield Mutant(f"json:add@{where}", _dump(_replaced(doc, parent, {**target, "fuzz_extra": [1, "x"]})))
            else:
                yield Mutant(f"json:wrong@{where}=[]", _dump(_replaced(doc, path, [])))


def _at(doc, path: tuple):
    for k in path:
        doc = doc[k]
    return doc


# --- running a target over mutants --------------------------------------------------------------
def peak_rss_bytes() -> int:
    """This process's peak resident memory so far (Linux reports KiB, macOS bytes)."""
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak if sys.platform == "darwin" else peak * 1024


@dataclass
class FuzzReport:
    """What a run found: outcome counts (``ok``, ``rejected``, ``crash``), per mutator kind too,
    and each crash as (mutant name, exception, the traceback's last lines)."""

    counts: Counter = field(default_factory=Counter)
    kinds: Counter = field(default_factory=Counter)  # (mutator kind, outcome) -> cases
    crashes: list[tuple[str, str, str]] = field(default_factory=list)
    messages: Counter = field(default_factory=Counter)  # refusals by their first words, to see what was hit

    @property
    def cases(self) -> int:
        return sum(self.counts.values())

    def merge(self, other: FuzzReport) -> None:
        self.counts.update(other.counts)
        self.kinds.update(other.kinds)
        self.crashes += other.crashes
        self.messages.update(other.messages)


def kind(name: str) -> str:
    """A mutant's mutator, from its name: what comes before ``@``, without numbers."""
    return re.sub(r"\[\d+\]|\d+$", "", name.split("@", 1)[0])


def run(mutants: Iterable[Mutant], target: Callable[[Mutant], object], *,
        rejects: tuple[type[BaseException], ...] = (ValueError,)) -> FuzzReport:
    """``target(mutant)`` for each mutant: ``ok`` when it returns, ``rejected`` when it raises one
    of ``rejects``, ``crash`` for any other exception (kept with its traceback's tail)."""
    report = FuzzReport()
    for m in mutants:
        try:
            target(m)
            outcome = "ok"
        except rejects as e:
            outcome = "rejected"
            report.messages[" ".join(str(e).split(": ")[-1].split()[:4])] += 1
        except Exception as e:  # noqa: BLE001 -- a finding: kept, and the run goes on
            outcome = "crash"
            tail = "".join(traceback.format_exception(e)[-3:])
            report.crashes.append((m.name, f"{type(e).__name__}: {str(e)[:200]}", tail))
        report.counts[outcome] += 1
        report.kinds[(kind(m.name), outcome)] += 1
    return report
