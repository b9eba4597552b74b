"""Recordings fuzzed: mutants of a real ``hydra-server --record`` file (:mod:`.fuzz`) run through
the reader (:class:`~hydra_server.serving.recording.reader.Recording`) and through ``hydra-replay``
in this process. :func:`record_session` makes the seed recording, :func:`corpus` its byte, JSON
and hand-made hostile mutants, :func:`read_recording` and :func:`replay_command` are the targets
(the reader may only end or raise ValueError; the command may only exit 0 or 2 with one
``hydra-replay: error:`` line and nothing else on stderr), and :func:`run_corpus` runs both with
the peak resident memory against :func:`replay_memory_bound`. The corpus: docs/recording.md §6.5.
"""
from __future__ import annotations

import contextlib
import io
import json
import random
import struct
import sys
import tempfile
import zlib
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

from .fuzz import (
    FuzzReport,
    Mutant,
    byte_mutants,
    json_mutants,
    nested_json,
    peak_rss_bytes,
    run,
)

__all__ = ["TOPICS", "CommandFailure", "CorpusRun", "channel_record", "chunk_record", "corpus", "in_temp_file",
           "mcap_file", "message_record", "plain_file", "read_messages", "read_recording", "record", "record_session",
           "replay_command", "replay_memory_bound", "run_corpus", "specials", "write_messages"]

TOPICS = ("/hydra/plan_input", "/hydra/plan_stats", "/hydra/frame")
_MAGIC = b"\x89MCAP0\r\n"


def record_session(directory: Path) -> Path:
    """A small real recording in ``directory`` (created): its one ``hydra-*.mcap`` file."""
    import time

    import numpy as np

    from hydra_client import HydraClient, observation

    from ..model.loading import load_model
    from .server_thread import ServerThread

    def history(seed: int, n: int = 3):
        rng = np.random.default_rng(seed)
        t = time.monotonic()
        return [observation(t - (n - 1 - i) * 0.25, rng.integers(0, 255, (16, 16, 3), dtype=np.uint8),
                            (0.1 * i, 0.05 * i, 0.1 * i), (0.4, 0.0)) for i in range(n)]

    srv = ServerThread(load_model("preset:tiny", "cpu").model, record_dir=str(directory))
    client = HydraClient(srv.address, timeout=20.0, robot_id="fuzz")
    try:
        client.plan(history(0), goal_xy=(2.0, 0.5), iterations=2, candidates=4, seed=1)
        client.plan(history(1), goal_xy=(1.0, -0.5), iterations=2, candidates=4)  # unseeded
        client.plan(history(2), goal_xy=(1.5, 0.0), iterations=3, candidates=4, budget_ms=1, seed=3)
        client.follow_path(history(3), path=[(0.5, 0.0), (1.0, 0.2)], mode="cfg", candidates=4)
        client.plan(history(4), goal_xy=(1.0, 0.3), planner="cem", iterations=2, candidates=6, seed=4)
    finally:
        client.close()
        srv.stop(grace=1.0)
    (f,) = Path(directory).glob("hydra-*.mcap")
    return f


# --- files written with the mcap package (a reader of its own) -----------------------------------
@dataclass(frozen=True)
class _Message:
    topic: str
    schema: tuple[str, str, bytes]  # name, encoding, data
    encoding: str
    log_time: int
    data: bytes


def read_messages(path: Path) -> list[_Message]:
    """Every message of a (valid) recording, in file order."""
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        return [_Message(ch.topic, (sch.name, sch.encoding, sch.data) if sch else ("", "", b""), ch.message_encoding,
                         m.log_time, m.data) for sch, ch, m in make_reader(f).iter_messages(log_time_order=False)]


def write_messages(messages: list[_Message], *, compression: str = "zstd", chunk_size: int = 1 << 20) -> bytes:
    """``messages`` as an MCAP file (the mcap package's writer), chunks compressed so."""
    from mcap.writer import CompressionType, Writer

    out = io.BytesIO()
    w = Writer(out, chunk_size=chunk_size, compression=CompressionType[compression.upper() or "NONE"])
    w.start()
    schemas: dict[tuple, int] = {}
    channels: dict[str, int] = {}
    for m in messages:
        if m.topic not in channels:
            if m.schema not in schemas:
                schemas[m.schema] = w.register_schema(*m.schema)
            channels[m.topic] = w.register_channel(m.topic, m.encoding, schemas[m.schema])
        w.add_message(channels[m.topic], log_time=m.log_time, data=m.data, publish_time=m.log_time)
    w.finish()
    return out.getvalue()


# --- files made record by record (what no writer makes) ------------------------------------------
def record(opcode: int, body: bytes) -> bytes:
    return struct.pack("<BQ", opcode, len(body)) + body


def _string(s: str | bytes) -> bytes:
    b = s.encode() if isinstance(s, str) else s
    return struct.pack("<I", len(b)) + b


def channel_record(cid: int, topic: str | bytes) -> bytes:
    return record(0x04, struct.pack("<HH", cid, 0) + _string(topic) + _string("json") + struct.pack("<I", 0))


def message_record(cid: int, t: int, data: bytes) -> bytes:
    return record(0x05, struct.pack("<HIQQ", cid, 0, t, t) + data)


def chunk_record(records: bytes, *, compression: str = "", declared: int | None = None, stored: bytes | None = None,
           crc: int | None = None) -> bytes:
    """A Chunk record of ``records``, compressed so (``stored``: these bytes instead), declaring
    ``declared`` bytes uncompressed and the CRC ``crc`` (defaults: the truth; 0 = none when
    ``declared`` is given)."""
    if stored is None:
        if compression == "zstd":
            import zstandard

            stored = zstandard.ZstdCompressor().compress(records)
        elif compression == "lz4":
            import lz4.frame

            stored = lz4.frame.compress(records)
        else:
            stored = records
    size = len(records) if declared is None else declared
    if crc is None:
        crc = zlib.crc32(records) if declared is None else 0
    return record(0x06, struct.pack("<QQQI", 0, 0, size, crc) + _string(compression)
                   + struct.pack("<Q", len(stored)) + stored)


def mcap_file(*records: bytes, footer: bool = True) -> bytes:
    """Magic, a Header, ``records``, DataEnd and (with ``footer``) a Footer without a summary."""
    body = _MAGIC + record(0x01, _string("") + _string("fuzz")) + b"".join(records) + record(0x0F, b"\0" * 4)
    return body + (record(0x02, b"\0" * 20) + _MAGIC if footer else b"")


def _repeat(unit: bytes, count: int) -> Iterator[bytes]:
    """``unit * count`` in pieces of about 1 MiB: a large payload never held whole."""
    block = max(1, (1 << 20) // len(unit))
    for start in range(0, count, block):
        yield unit * min(block, count - start)


def _streamed_chunk(pieces) -> bytes:
    """A zstd Chunk record of the records ``pieces`` (an iterable of bytes) make, compressed as a
    stream (no content size in its frame), its size and CRC counted on the way."""
    import zstandard

    out, size, crc = io.BytesIO(), 0, 0
    with zstandard.ZstdCompressor().stream_writer(out, closefd=False) as w:
        for piece in pieces:
            w.write(piece)
            size, crc = size + len(piece), zlib.crc32(piece, crc)
    stored = out.getvalue()
    return record(0x06, struct.pack("<QQQI", 0, 0, size, crc) + _string("zstd") + struct.pack("<Q", len(stored))
                  + stored)


def _message_head(cid: int, t: int, length: int) -> bytes:
    """A Message record's header, for ``length`` bytes of data that follow."""
    return struct.pack("<BQ", 0x05, 22 + length) + struct.pack("<HIQQ", cid, 0, t, t)


def specials(*, large: bool = False) -> Iterator[Mutant]:
    """Hand-made hostile files; ``large`` adds the ones at the limits' size (seconds each)."""
    inputs = channel_record(1, TOPICS[0])
    for cid, topic in enumerate(TOPICS, 1):
        deep = chunk_record(channel_record(cid, topic) + message_record(cid, 5, nested_json(100_000)), compression="zstd")
        yield Mutant(f"special:deep_json@{topic}", mcap_file(deep))
    yield Mutant("special:declares_1TiB", mcap_file(chunk_record(inputs, declared=1 << 40, stored=b"\0" * 64)))
    lying = _streamed_chunk(_repeat(b"\0", (256 if large else 16) << 20))
    declared = struct.pack("<Q", 1 << 20)
    yield Mutant("special:zstd_lies_about_size",  # the chunk's declared size (its 3rd field) made 1 MiB
                 mcap_file(lying[:25] + declared + lying[33:]))
    yield Mutant("special:lz4_lies_about_size", mcap_file(chunk_record(inputs * 4096, compression="lz4", declared=100)))
    yield Mutant("special:bad_zstd", mcap_file(chunk_record(inputs, compression="zstd", stored=b"garbage" * 8)))
    yield Mutant("special:unknown_compression", mcap_file(chunk_record(inputs, compression="brotli")))
    yield Mutant("special:bad_crc", mcap_file(chunk_record(inputs[:-1] + b"\1", crc=zlib.crc32(inputs))))
    yield Mutant("special:message_before_channel", mcap_file(message_record(1, 5, b"{}"), inputs))
    yield Mutant("special:channel_redefined", mcap_file(inputs, channel_record(1, TOPICS[1])))
    yield Mutant("special:huge_topic", mcap_file(channel_record(1, "/" * (1 << 20))))
    yield Mutant("special:many_channels", mcap_file(*(channel_record(i, f"/c{i}") for i in range(2000))))
    yield Mutant("special:record_past_end", mcap_file(struct.pack("<BQ", 0x05, 1 << 62)))
    yield Mutant("special:no_header", _MAGIC + inputs + record(0x02, b"\0" * 20) + _MAGIC)
    yield Mutant("special:magic_only", _MAGIC)
    yield Mutant("special:half_magic", _MAGIC[:5])
    yield Mutant("special:footer_only", _MAGIC + record(0x02, b"\0" * 20) + _MAGIC)
    # Halves that never pair: plan inputs without stats, each in a chunk of its own at its own log time.
    n, size = 9, (57 if large else 4) << 20
    for what, head, unit, count, tail in (("string", b'{"pad": "', b"A", size, b'"}'),
                                          ("list", b"[", b"0,", size // 2, b"0]")):
        length = len(head) + len(unit) * count + len(tail)
        halves = [_streamed_chunk([_message_head(1, 10 + i, length), head, *_repeat(unit, count), tail])
                  for i in range(n)]
        yield Mutant(f"special:unpaired_{what}_inputs", mcap_file(chunk_record(inputs), *halves))
    if large:
        from ..serving.recording.mcap_records import MAX_RECORD_BYTES
        from ..serving.recording.plan_input import MAX_INPUT_BYTES

        # One plan input at its size limit: the largest message a file may hold.
        head, tail = b'{"request_id": "', b'"}'
        pad = MAX_INPUT_BYTES - len(head) - len(tail)
        yield Mutant("special:largest_input", mcap_file(_streamed_chunk(
            [inputs, _message_head(1, 5, MAX_INPUT_BYTES), head, *_repeat(b"A", pad), tail])))
        # Chunks of an unknown record (skipped) at the record limit, past the file's limit in all.
        filler = _streamed_chunk([struct.pack("<BQ", 0x80, MAX_RECORD_BYTES - 32),
                                  *_repeat(b"\0", MAX_RECORD_BYTES - 32)])
        yield Mutant("special:file_decompression_bomb", mcap_file(*([filler] * 64)))


def plain_file(messages: list[_Message], *, chunk_bytes: int = 1 << 16) -> bytes:
    """``messages`` as an MCAP file of uncompressed chunks without CRCs (no summary), so that a
    flipped byte reaches the message it lands in."""
    ids: dict[str, int] = {}
    chunks, records = [], b""
    for m in messages:
        if m.topic not in ids:
            ids[m.topic] = len(ids) + 1
            records += channel_record(ids[m.topic], m.topic)
        records += message_record(ids[m.topic], m.log_time, m.data)
        if len(records) >= chunk_bytes:
            chunks.append(chunk_record(records, crc=0))
            records = b""
    return mcap_file(*chunks, chunk_record(records, crc=0))


def corpus(good: Path, *, seed: int = 0, byte_cases: int = 200, json_cases: int = 100, edge: int = 120,
           large: bool = False) -> Iterator[Mutant]:
    """Mutants of the recording ``good``: byte mutants of it as written and rewritten uncompressed
    without CRCs (``byte_cases`` each, beside every cut in the first and last ``edge`` bytes),
    ``json_cases`` JSON mutants shared among its plan-input, stats and frame messages, each topic's
    first message nested 100 000 deep, and :func:`specials`."""
    rng = random.Random(seed)
    data = good.read_bytes()
    messages = read_messages(good)
    yield from (Mutant("zstd:" + m.name, m.data) for m in byte_mutants(data, rng, byte_cases, edge=edge))
    plain = plain_file(messages)
    yield from (Mutant("plain:" + m.name, m.data) for m in byte_mutants(plain, rng, byte_cases, edge=edge))
    for topic in TOPICS:
        on = [i for i, m in enumerate(messages) if m.topic == topic]
        yield Mutant(f"{topic}:deep_json", write_messages(_edited(messages, on[0], nested_json(100_000))))
        for k in range(json_cases // len(TOPICS)):
            i = on[k % len(on)]
            (m,) = json_mutants(json.loads(messages[i].data), rng, 1, big=1 << 16)
            yield Mutant(f"{topic}[{i}]:{m.name}", write_messages(_edited(messages, i, m.data)))
    yield from specials(large=large)


def _edited(messages: list[_Message], i: int, data: bytes) -> list[_Message]:
    return messages[:i] + [_replace(messages[i], data)] + messages[i + 1:]


def _replace(m: _Message, data: bytes) -> _Message:
    return _Message(m.topic, m.schema, m.encoding, m.log_time, data)


# --- targets -------------------------------------------------------------------------------------
def read_recording(path: Path) -> int:
    """How many plans the reader reads from ``path``; raises ValueError for a bad file (only)."""
    from ..serving.recording.reader import Recording

    return sum(1 for _ in Recording([path]))


class CommandFailure(Exception):
    """hydra-replay broke its contract: an exit other than 0 or 2, a traceback, an internal error,
    or a failure that is not one error line."""


@contextlib.contextmanager
def _native_stderr(into: list[str]):
    """What native code (libpng, zstd, ...) writes to file descriptor 2 meanwhile, appended to
    ``into`` (Python's own sys.stderr is redirected apart)."""
    import os

    with tempfile.TemporaryFile() as f:
        sys.stderr.flush()
        saved = os.dup(2)
        os.dup2(f.fileno(), 2)
        try:
            yield
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            f.seek(0)
            into.append(f.read().decode(errors="replace"))


def replay_command(path: Path, *args: str, checkpoint: str = "preset:tiny") -> tuple[int, str]:
    """``hydra-replay PATH --checkpoint CHECKPOINT ARGS`` in this process: (exit code, stderr);
    CommandFailure when it broke its contract."""
    from ..serving.recording import replay

    out, err, native = io.StringIO(), io.StringIO(), []
    with _native_stderr(native), contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            rc = replay.main([str(path), "--checkpoint", checkpoint, *args])
        except BaseException as e:  # main must never raise
            raise CommandFailure(f"main raised {type(e).__name__}: {e}") from e
    text = err.getvalue() + "".join(native)
    errors = [line for line in text.splitlines() if line.startswith("hydra-replay: ")]
    if rc not in (0, 2) or "Traceback" in text or "internal error" in text:
        raise CommandFailure(f"exit {rc}: {text.strip()[-600:]}")
    if rc == 2 and (len(errors) != 1 or not errors[0].startswith("hydra-replay: error: ")):
        raise CommandFailure(f"exit 2 without exactly one error line: {text.strip()[-600:]}")
    if rc == 2 and path.name not in errors[0]:
        raise CommandFailure(f"an error that does not name the file: {errors[0]}")
    if rc == 0 and errors:
        raise CommandFailure(f"exit 0 with an error line: {errors[0]}")
    stray = [line for line in text.splitlines() if line and not line.startswith("hydra-replay: ")
             and "with RANDOM weights" not in line]  # the preset's own warning
    if stray:
        raise CommandFailure(f"stray output on stderr beside the error line: {stray[0][:200]}")
    return rc, text


def in_temp_file(target, directory: Path | None = None):
    """``target(path)`` as a :func:`.fuzz.run` target of mutants: each written in turn to
    ``mutant.mcap`` in ``directory`` (default: a temporary folder)."""
    folder = Path(directory or tempfile.mkdtemp(prefix="hydra-fuzz-"))
    path = folder / "mutant.mcap"

    def run(m: Mutant):
        path.write_bytes(m.data)
        try:
            return target(path)
        finally:
            path.unlink(missing_ok=True)
    return run


def replay_memory_bound() -> int:
    """What hydra-replay may hold beyond its baseline (the interpreter, torch, the model) on any
    file, from the limits alone, never the compression ratio: the frame table
    (``MAX_FRAME_BYTES``), the halves waiting for their other half (``MAX_PENDING_BYTES``), and
    8 x ``MAX_RECORD_BYTES`` for the record in hand (its decompressed chunk, the message copied
    out, its text and parse, its frames' PNG and pixels with the decoder's copies). 12 x
    ``MAX_RECORD_BYTES`` (960 MiB) at the shipped limits."""
    from ..serving.recording.mcap_records import MAX_RECORD_BYTES
    from ..serving.recording.plan_input import MAX_FRAME_BYTES
    from ..serving.recording.reader import MAX_PENDING_BYTES

    return MAX_FRAME_BYTES + MAX_PENDING_BYTES + 8 * MAX_RECORD_BYTES


@dataclass
class CorpusRun:
    """One corpus through the reader and the command: what each found, the process's resident
    memory before (after a warm-up replay of the good file) and at its peak, and the time taken."""

    reader: FuzzReport
    command: FuzzReport
    exits: Counter  # the command's exit codes
    baseline_rss: int
    peak_rss: int
    seconds: float

    @property
    def cases(self) -> int:
        return self.reader.cases


def run_corpus(good: Path, mutants, *, every: int = 1, checkpoint: str = "preset:tiny") -> CorpusRun:
    """Every mutant through :func:`read_recording`, and every ``every``-th one (every special)
    through :func:`replay_command`; resident memory measured around it."""
    import time

    replay_command(good, checkpoint=checkpoint)  # torch, the model, the planner: the baseline
    baseline, t0 = peak_rss_bytes(), time.perf_counter()
    reader, command, exits = FuzzReport(), FuzzReport(), Counter()
    folder = Path(tempfile.mkdtemp(prefix="hydra-fuzz-"))
    read = in_temp_file(read_recording, folder)

    def command_target(p: Path) -> None:
        exits[replay_command(p, checkpoint=checkpoint)[0]] += 1

    replay = in_temp_file(command_target, folder)
    for i, m in enumerate(mutants):
        reader.merge(run([m], read))
        if i % every == 0 or m.name.startswith("special:"):
            command.merge(run([m], replay, rejects=()))
    folder.rmdir()
    return CorpusRun(reader, command, exits, baseline, peak_rss_bytes(), time.perf_counter() - t0)
