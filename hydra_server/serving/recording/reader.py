"""A ``hydra-server --record`` file read back: each plan's input (``/hydra/plan_input``) paired
with what the server answered (``/hydra/plan_stats``), for ``hydra-replay``.

The file may come from anywhere and may be cut short: a plan's two messages pair on their shared
log time (a plan missing either half is skipped and counted), a file without a footer is read up
to where it ends, plans are read one at a time as they are replayed, and everything read is
checked and bounded before it is allocated: records and chunks by :mod:`.mcap_records`, JSON by
:mod:`hydra_client.bounded_json`, the halves waiting for their other half by
:data:`MAX_PENDING` and :data:`MAX_PENDING_BYTES` (the limits: docs/recording.md §6). Frames (``/hydra/frame``) resolve from a bounded table of the
last :data:`.plan_input.MAX_FRAMES` frames, more than the recorder ever counts on; a frame missing
from it is an error naming the plan and the digest. Details: docs/recording.md §3.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

from hydra_client import bounded_json

from . import plan_input as _input
from .mcap_records import CutShort, McapFile, McapFormatError

__all__ = ["RecordedPlan", "RecordingError", "Recording", "INPUT_TOPIC", "STATS_TOPIC", "FRAME_TOPIC", "MAX_PLANS",
           "MAX_PENDING", "MAX_PENDING_BYTES", "MAX_STATS_BYTES", "MAX_FRAME_MESSAGE_BYTES"]

INPUT_TOPIC, STATS_TOPIC, FRAME_TOPIC = "/hydra/plan_input", "/hydra/plan_stats", "/hydra/frame"
# Plans one replay reads at most: a day of one robot's Drive at 4 Hz is ~350 k; a replay of that
# many is a batch job, not this tool. Past it the rest of the file is left unread.
MAX_PLANS = 100_000
# Halves waiting for their other half, per file, before the oldest counts as skipped: a plan's
# two messages are written one after the other (its stats, then its frames and input).
MAX_PENDING = 8
# ... and the bytes they may hold (their messages, the frames a waiting input references), beside
# the newest: one plan input at its largest.
MAX_PENDING_BYTES = _input.MAX_INPUT_BYTES
# A plan_stats message is h actions and poses and a few numbers: kilobytes.
MAX_STATS_BYTES = 1 << 20
# A /hydra/frame message: the PNG as base64 (4/3 of it) and a few fields.
MAX_FRAME_MESSAGE_BYTES = 2 * _input.MAX_FRAME_PNG_BYTES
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
    """An object of numbers; null (what the writers make of a non-finite number) leaves the entry out."""
    v = d.get(key)
    if not isinstance(v, dict) or not all(x is None or isinstance(x, (int, float)) and not isinstance(x, bool)
                                          for x in v.values()):
        raise _input.field_error(f"{field}.{key}", "expected an object of numbers")
    return {str(k)[:64]: float(x) for k, x in list(v.items())[:64] if x is not None}


def _json(data: bytes, field: str, limit: int, name: str):
    """A message's JSON, within ``limit`` bytes (the constant ``name``) and bounded_json's depth
    and element bounds."""
    if len(data) > limit:
        raise _input.field_error(field, f"{len(data)} bytes exceeds the limit of {limit} ({name})")
    try:
        return bounded_json.loads(data, max_bytes=limit)
    except bounded_json.JSONLimitError as e:
        raise _input.field_error(field, str(e)) from None
    except ValueError as e:
        raise _input.field_error(field, f"not JSON: {e}") from None


def _stats(data: bytes, field: str) -> dict:
    d = _json(data, field, MAX_STATS_BYTES, "MAX_STATS_BYTES")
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


def _topics(topics: set[str] | None, path: Path) -> tuple[str, str, str]:
    """The plan-input topic of the file (``/hydra/plan_input``, or one with a prefix), its stats
    topic and its frame topic, from the ``topics`` its summary lists."""
    if not topics:
        return INPUT_TOPIC, STATS_TOPIC, FRAME_TOPIC  # no summary (cut short): look for the plain names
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
            raise ValueError(f"limit={limit!r} is invalid: expected 1..{MAX_PLANS} (MAX_PLANS)")
        self.paths, self.limit, self.skipped = [Path(p) for p in paths], limit, 0
        self.cut_short: list[str] = []
        self.cut_at: dict[str, str] = {}  # file name -> where it ends (the record cut), of those cut short
        if not self.paths:
            raise RecordingError("no recording given: expected one or more .mcap files")
        self._files = [self._check(p) for p in self.paths]  # (topics, whole)
        self.topics = [topics for topics, _ in self._files]

    @staticmethod
    def _check(p: Path) -> tuple[tuple[str, str, str], bool]:
        """(the file's plan-input, stats and frame topics, whether it ends in a footer and summary)."""
        if not p.is_file():
            raise RecordingError(f"{p}: no such file: expected an .mcap recording (hydra-server --record DIR)")
        try:
            with open(p, "rb") as f:
                m = McapFile(f)
                try:
                    topics = m.summary_topics()
                except McapFormatError:  # its end is damaged: read front to back, as a file cut short
                    return _topics(None, p), False
                return _topics(topics, p), m.whole
        except CutShort as e:
            raise RecordingError(f"{p.name}: cut short: {e}") from None
        except McapFormatError as e:
            raise RecordingError(f"{p.name}: {e}: expected a recording by hydra-server --record") from None
        except OSError as e:
            raise RecordingError(f"{p.name}: cannot read it ({e.strerror or e})") from None

    def __iter__(self) -> Iterator[RecordedPlan]:
        n = 0
        for p, ((input_topic, stats_topic, frame_topic), whole) in zip(self.paths, self._files):
            pending = _Pending()
            frames = _Frames()  # each file stands alone
            try:
                with open(p, "rb") as f:
                    m = McapFile(f)
                    m.whole = whole
                    # File order: the order the plans were written in, one after the other; a
                    # plan's new frames before its input.
                    for msg in m.messages({input_topic, stats_topic, frame_topic}):
                        t = msg.log_time
                        if msg.topic == frame_topic:
                            frames.add(msg.data, f"{p.name}: frame at log time {t}: {frame_topic}")
                            continue
                        if msg.topic == input_topic:
                            inputs = self._inputs(p.name, t, msg.data, frames)
                            half = pending.add(t, "inputs", inputs, len(msg.data) + sum(map(len, inputs[1].values())))
                        else:
                            half = pending.add(t, "stats", msg.data, len(msg.data))
                        if half is not None:
                            yield self._plan(p.name, t, half)
                            n += 1
                            if n >= self.limit:
                                return
            except CutShort as e:
                if whole:
                    raise RecordingError(f"{p.name}: unreadable MCAP: {e}") from None
                self.cut_at[p.name] = str(e)
            except McapFormatError as e:
                raise RecordingError(f"{p.name}: unreadable MCAP: {e}") from None
            except OSError as e:
                raise RecordingError(f"{p.name}: cannot read it ({e.strerror or e})") from None
            if not whole:
                self.cut_short.append(p.name)  # the plans before the cut are replayed
            self.skipped += pending.dropped + len(pending.halves)

    @staticmethod
    def _inputs(name: str, t: int, data: bytes, frames: _Frames) -> tuple[dict, dict[str, bytes]]:
        """A plan input's JSON and the frames it references that the file held before it."""
        msg = _json(data, f"{name}: plan at log time {t}: {INPUT_TOPIC}", _input.MAX_INPUT_BYTES, "MAX_INPUT_BYTES")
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


class _Pending:
    """Plans' halves waiting for their other half: at most :data:`MAX_PENDING` of them and
    :data:`MAX_PENDING_BYTES` beside the newest; past either the oldest is dropped (counted)."""

    def __init__(self):
        self.halves: dict[int, dict] = {}  # log time -> {"inputs" | "stats": value}, oldest first
        self.sizes: dict[int, int] = {}
        self.bytes = 0
        self.dropped = 0

    def add(self, t: int, key: str, value, size: int) -> dict | None:
        """The plan of log time ``t`` once both its halves are in (then no longer waiting)."""
        half = self.halves.setdefault(t, {})
        half[key] = value
        self.sizes[t] = self.sizes.get(t, 0) + size
        self.bytes += size
        if len(half) == 2:
            self._drop(t)
            return half
        while len(self.halves) > 1 and (len(self.halves) > MAX_PENDING or self.bytes > MAX_PENDING_BYTES):
            self._drop(next(iter(self.halves)))
            self.dropped += 1
        return None

    def _drop(self, t: int) -> None:
        del self.halves[t]
        self.bytes -= self.sizes.pop(t)


class _Frames:
    """The frames of one file read so far: digest -> PNG bytes, the last ``MAX_FRAMES`` added or
    used (``MAX_FRAME_BYTES`` at most)."""

    def __init__(self):
        self.table: OrderedDict[str, bytes] = OrderedDict()
        self.bytes = 0

    def add(self, data: bytes, where: str) -> None:
        from ..wire import WireError as E

        msg = _json(data, where, MAX_FRAME_MESSAGE_BYTES, "MAX_FRAME_MESSAGE_BYTES")
        try:
            digest, png = _input.decode_frame(msg)
        except E as e:
            raise E(f"{where}: {e.field}", e.message) from None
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
