"""A ``hydra-server --record`` file read back: each plan's input (``/hydra/plan_input``) paired
with what the server answered (``/hydra/plan_stats``), for ``hydra-replay``.

The file may come from anywhere and may be cut short: a plan's two messages pair on their shared
log time (a plan missing either half is skipped and counted), a file without a footer is read up
to where it ends, plans are read one at a time as they are replayed, and everything read is
checked and bounded (JSON only). Frames (``/hydra/frame``) resolve from a bounded table of the
last :data:`.plan_input.MAX_FRAMES` frames, more than the recorder ever counts on; a frame missing
from it is an error naming the plan and the digest. Details: docs/recording.md §3.
"""

from __future__ import annotations

import json
import math
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

from . import plan_input as _input

__all__ = ["RecordedPlan", "RecordingError", "Recording", "INPUT_TOPIC", "STATS_TOPIC", "FRAME_TOPIC", "MAX_PLANS"]

INPUT_TOPIC, STATS_TOPIC, FRAME_TOPIC = "/hydra/plan_input", "/hydra/plan_stats", "/hydra/frame"
# Plans one replay reads at most: a day of one robot's Drive at 4 Hz is ~350 k; a replay of that
# many is a batch job, not this tool. Past it the rest of the file is left unread.
MAX_PLANS = 100_000
# Halves waiting for their other half, per file, before the oldest counts as skipped.
_MAX_PENDING = 8
# A plan_stats message is h actions and poses and a few numbers: kilobytes.
_MAX_STATS_BYTES = 1 << 20
# Channels may carry a prefix (hydra-replay --out-mcap writes /replay/hydra/...).
_SUFFIX = "/hydra/plan_input"


class RecordingError(ValueError):
    """A file that is not a readable recording with plan inputs (the message says what was expected)."""


@dataclass
class RecordedPlan:
    """One recorded plan: its input and what the server answered."""

    file: str  # the file's name (no folder)
    log_time_ns: int
    inputs: _input.PlanInput
    robot_id: str
    poses: list[list[float]]  # (h, 3) the winner, robot frame
    actions: list[list[float]]  # (h, 2)
    cost: dict[str, float]
    timing_ms: dict[str, float]
    iterations_done: int
    iterations_requested: int


def _numbers(d: dict, key: str, field: str) -> list[float]:
    v = d.get(key)
    if not isinstance(v, list) or not v or not all(isinstance(x, (int, float)) and not isinstance(x, bool)
                                                  and math.isfinite(x) for x in v):
        raise _input.field_error(f"{field}.{key}", "expected a non-empty list of finite numbers")
    return [float(x) for x in v]


def _mapping(d: dict, key: str, field: str) -> dict[str, float]:
    v = d.get(key)
    if not isinstance(v, dict) or not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v.values()):
        raise _input.field_error(f"{field}.{key}", "expected an object of numbers")
    return {str(k)[:64]: float(x) for k, x in list(v.items())[:64]}


def _stats(data: bytes, field: str) -> dict:
    if len(data) > _MAX_STATS_BYTES:
        raise _input.field_error(field, f"{len(data)} bytes exceeds the limit of {_MAX_STATS_BYTES}")
    try:
        d = json.loads(data)
    except (ValueError, UnicodeDecodeError) as e:
        raise _input.field_error(field, f"not JSON: {e}") from None
    if not isinstance(d, dict):
        raise _input.field_error(field, "expected a JSON object")
    x, y, yaw = (_numbers(d, k, field) for k in ("x", "y", "yaw"))
    v, w = _numbers(d, "v", field), _numbers(d, "w", field)
    if not len(x) == len(y) == len(yaw) == len(v) == len(w):
        raise _input.field_error(field, "x, y, yaw, v and w differ in length")
    its = [d.get(k) for k in ("iterations_done", "iterations_requested")]
    if not all(isinstance(i, int) and 0 <= i <= 1 << 20 for i in its):
        raise _input.field_error(field, "iterations_done / iterations_requested: expected integers >= 0")
    return {"poses": [list(p) for p in zip(x, y, yaw)], "actions": [list(a) for a in zip(v, w)],
            "cost": _mapping(d, "cost", field), "timing_ms": _mapping(d, "timing_ms", field),
            "iterations_done": its[0], "iterations_requested": its[1], "robot_id": str(d.get("robot_id", ""))[:128]}


def _reader(f):
    """(a reader of the open MCAP file ``f``, whether it is whole). A file without its summary and
    footer (the server stopped mid-file: each plan is flushed as written, so the plans before are
    intact) is read front to back, up to where it ends."""
    from mcap.exceptions import McapError
    from mcap.reader import NonSeekingReader, SeekingReader

    try:
        reader = SeekingReader(f)
        reader.get_summary()  # reads the footer: a file cut short fails here
        return reader, True
    except (McapError, ValueError, OSError):
        f.seek(0)
        return NonSeekingReader(f), False


def _topics(reader, whole: bool, path: Path) -> tuple[str, str, str]:
    """The plan-input topic of the file (``/hydra/plan_input``, or one with a prefix), its stats
    topic and its frame topic."""
    summary = reader.get_summary() if whole else None
    if summary is None or not summary.channels:
        return INPUT_TOPIC, STATS_TOPIC, FRAME_TOPIC  # no summary (cut short): look for the plain names
    topics = {c.topic for c in summary.channels.values()}
    inputs = sorted(t for t in topics if t.endswith(_SUFFIX))
    if INPUT_TOPIC in topics:
        inputs = [INPUT_TOPIC]
    if not inputs:
        shown = ", ".join(sorted(topics)[:8]) or "none"
        raise RecordingError(f"{path.name}: no {INPUT_TOPIC} channel (channels: {shown}): expected a recording "
                             f"by hydra-server --record that stores each plan's input")
    if len(inputs) > 1:
        raise RecordingError(f"{path.name}: several plan-input channels ({', '.join(inputs)}): expected one")
    prefix = inputs[0][:-len(_SUFFIX)]
    return inputs[0], prefix + STATS_TOPIC, prefix + FRAME_TOPIC


class Recording:
    """The plans of MCAP files ``paths``, in file order and by log time within a file, read as
    they are iterated (one plan in memory at a time; at most ``limit``). Constructing it checks
    every file (exists, is MCAP, has plan inputs): :class:`RecordingError`. Iterating raises
    ``WireError`` for a bad field, named with the file and plan; ``skipped`` counts the plans
    missing a half, ``cut_short`` names the files that end mid-record."""

    def __init__(self, paths, *, limit: int = MAX_PLANS):
        if not (isinstance(limit, int) and 1 <= limit <= MAX_PLANS):
            raise ValueError(f"limit={limit!r} is invalid: expected 1..{MAX_PLANS}")
        self.paths, self.limit, self.skipped = [Path(p) for p in paths], limit, 0
        self.cut_short: list[str] = []
        if not self.paths:
            raise RecordingError("no recording given: expected one or more .mcap files")
        self.topics = [self._check(p) for p in self.paths]

    @staticmethod
    def _check(p: Path) -> tuple[str, str, str]:
        from mcap.exceptions import McapError

        if not p.is_file():
            raise RecordingError(f"{p}: no such file: expected an .mcap recording (hydra-server --record DIR)")
        with open(p, "rb") as f:
            if f.read(8) != b"\x89MCAP0\r\n":
                raise RecordingError(f"{p.name}: not an MCAP file (no MCAP magic): expected a recording by "
                                     f"hydra-server --record")
            f.seek(0)
            try:
                return _topics(*_reader(f), p)
            except McapError as e:
                raise RecordingError(f"{p.name}: unreadable MCAP ({type(e).__name__}: {e})") from None

    def __iter__(self) -> Iterator[RecordedPlan]:
        from mcap.exceptions import EndOfFile, McapError

        n = 0
        for p, (input_topic, stats_topic, frame_topic) in zip(self.paths, self.topics):
            # A plan's two messages share a log time and are read one after the other; a few
            # waiting halves at most (the rest of a plan cut short).
            pending: dict[int, dict] = {}
            frames = _Frames()  # each file stands alone
            with open(p, "rb") as f:
                reader, whole = _reader(f)
                try:
                    # File order: the order the plans were written in, one after the other; a
                    # plan's new frames before its input.
                    for _, channel, msg in reader.iter_messages(topics=[input_topic, stats_topic, frame_topic],
                                                                log_time_order=False):
                        t = msg.log_time
                        if channel.topic == frame_topic:
                            frames.add(msg.data, f"{p.name}: frame at log time {t}: {frame_topic}")
                            continue
                        half = pending.setdefault(t, {})
                        if channel.topic == input_topic:
                            half["inputs"] = self._inputs(p.name, t, msg.data, frames)
                        else:
                            half["stats"] = msg.data
                        if len(half) == 2:
                            del pending[t]
                            yield self._plan(p.name, t, half)
                            n += 1
                            if n >= self.limit:
                                return
                        while len(pending) > _MAX_PENDING:
                            del pending[next(iter(pending))]
                            self.skipped += 1
                except (EndOfFile, McapError) as e:
                    if whole:
                        raise RecordingError(f"{p.name}: unreadable MCAP ({type(e).__name__}: {e})") from None
                    self.cut_short.append(p.name)  # the plans before the cut are replayed
            self.skipped += len(pending)

    @staticmethod
    def _inputs(name: str, t: int, data: bytes, frames: "_Frames") -> tuple[dict, dict[str, bytes]]:
        """A plan input's JSON and the frames it references that the file held before it."""
        where = f"{name}: plan at log time {t}: {INPUT_TOPIC}"
        if len(data) > _input.MAX_INPUT_BYTES:
            raise _input.field_error(where, f"{len(data)} bytes exceeds the limit of {_input.MAX_INPUT_BYTES}")
        try:
            msg = json.loads(data)
        except (ValueError, UnicodeDecodeError) as e:
            raise _input.field_error(where, f"not JSON: {e}") from None
        return msg, frames.used(_input.frame_refs(msg))

    @staticmethod
    def _plan(name: str, t: int, half: dict) -> RecordedPlan:
        where = f"{name}: plan at log time {t}"
        msg, frames = half["inputs"]
        from ..wire import WireError as E

        try:
            inputs = _input.decode(msg, frames)
        except E as e:
            raise E(f"{where}: {INPUT_TOPIC}: {e.field}", e.message) from None
        s = _stats(half["stats"], f"{where}: {STATS_TOPIC}")
        return RecordedPlan(file=name, log_time_ns=int(t), inputs=inputs, robot_id=s["robot_id"], poses=s["poses"],
                            actions=s["actions"], cost=s["cost"], timing_ms=s["timing_ms"],
                            iterations_done=s["iterations_done"], iterations_requested=s["iterations_requested"])


class _Frames:
    """The frames of one file read so far: digest -> PNG bytes, the last ``MAX_FRAMES`` added or
    used (``MAX_FRAME_BYTES`` at most)."""

    def __init__(self):
        self.table: OrderedDict[str, bytes] = OrderedDict()
        self.bytes = 0

    def add(self, data: bytes, where: str) -> None:
        from ..wire import WireError as E

        limit = 2 * _input.MAX_FRAME_PNG_BYTES  # the PNG as base64 and a few fields
        if len(data) > limit:
            raise _input.field_error(where, f"{len(data)} bytes exceeds the limit of {limit}")
        try:
            digest, png = _input.decode_frame(json.loads(data))
        except (ValueError, UnicodeDecodeError) as e:
            if isinstance(e, E):
                raise E(f"{where}: {e.field}", e.message) from None
            raise _input.field_error(where, f"not JSON: {e}") from None
        self.bytes += len(png) - len(self.table.get(digest, b""))
        self.table[digest] = png
        self.table.move_to_end(digest)
        while len(self.table) > _input.MAX_FRAMES or self.bytes > _input.MAX_FRAME_BYTES:
            self.bytes -= len(self.table.popitem(last=False)[1])

    def used(self, digests: list[str]) -> dict[str, bytes]:
        """The PNGs of ``digests`` the table holds (each now the most recently used)."""
        out = {}
        for d in digests:
            if d in self.table:
                self.table.move_to_end(d)
                out[d] = self.table[d]
        return out
