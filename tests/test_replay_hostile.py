"""``hydra-replay`` and its reader on hostile recordings: a file cut in its header or footer, deeply
nested JSON on each topic, decompression bombs and halves that never pair, out-of-range fields and
frames whose PNG is not the size they declare. Each ends as one ``hydra-replay: error:`` line
naming the file, the record and the field, exit 2; or, for a file cut short, as a replay up to
the cut that says so.
"""

import dataclasses
import json
import math
import tracemalloc

import pytest

pytest.importorskip("foxglove", reason="recording needs foxglove-sdk (the [server] extra)")

from hydra_server.serving.recording import replay
from hydra_server.serving.recording.reader import Recording, RecordingError
from hydra_server.serving.wire import WireError
from hydra_server.testing import fuzz_recordings as fr
from hydra_server.testing.fuzz import nested_json

PLANS = 5  # what fr.record_session records


@pytest.fixture
def good(small_recording):
    return small_recording


def run(*argv) -> int:
    return replay.main([str(a) for a in argv])


def one_error(capsys) -> str:
    err = capsys.readouterr().err
    lines = [x for x in err.splitlines() if x.startswith("hydra-replay")]
    assert len(lines) == 1 and lines[0].startswith("hydra-replay: error: "), err
    assert "Traceback" not in err and "internal error" not in err, err
    return lines[0]


def edited(good, path, topic, edit):
    """A copy of ``good`` whose first ``topic`` message is ``edit(data)``."""
    messages = fr.read_messages(good)
    i = next(i for i, m in enumerate(messages) if m.topic == topic)
    messages[i] = dataclasses.replace(messages[i], data=edit(messages[i].data))
    path.write_bytes(fr.write_messages(messages))
    return path, messages[i].log_time


# --- 1. cut in the header or the footer ----------------------------------------------------------
@pytest.mark.parametrize("end", ["header", "footer"])
def test_a_file_cut_in_its_header_or_footer_reads_up_to_the_cut(good, tmp_path, end):
    data = good.read_bytes()
    cuts = range(1, 120) if end == "header" else range(len(data) - 100, len(data))
    path = tmp_path / "cut.mcap"
    for k in cuts:
        path.write_bytes(data[:k])
        try:
            rec = Recording([path])
            plans = list(rec)
        except RecordingError as e:  # the magic itself cut: nothing to read
            assert k < 8, (k, e)
            continue
        assert rec.cut_short == ["cut.mcap"], k
        assert len(plans) == (0 if end == "header" else PLANS), k


def test_head_and_tail_cuts_through_the_command(good, tmp_path, capsys):
    data = good.read_bytes()
    head, tail = tmp_path / "head.mcap", tmp_path / "tail.mcap"
    head.write_bytes(data[:100])  # head -c 100
    tail.write_bytes(data[:-10])  # head -c -10
    assert run(head, "--checkpoint", "preset:tiny") == 2
    line = one_error(capsys)
    assert "no complete plans (input and answer) in head.mcap: head.mcap is cut short at record " in line, line
    assert "run past the end of the file" in line, line
    assert run(tail, "--checkpoint", "preset:tiny") == 0
    out = capsys.readouterr().out
    assert f"{PLANS} plans of tail.mcap" in out and "cut short (read up to the cut): tail.mcap" in out, out


# --- 2. deeply nested JSON -----------------------------------------------------------------------
@pytest.mark.parametrize("topic", fr.TOPICS)
def test_deeply_nested_json_is_one_line_exit_2(good, tmp_path, topic, capsys):
    path, t = edited(good, tmp_path / "deep.mcap", topic, lambda data: nested_json(100_000))
    assert run(path, "--checkpoint", "preset:tiny") == 2
    line = one_error(capsys)
    assert "deep.mcap: " in line and f"at log time {t}: {topic}: nested 100001 deep, beyond the limit of 32 " \
                                      f"(MAX_DEPTH)" in line, line


# --- 3. decompression bombs and halves that never pair ------------------------------------------
def traced_peak(fn):
    """(what ``fn()`` raised or returned, the peak of Python allocations while it ran)."""
    tracemalloc.start()
    try:
        out = fn()
    except ValueError as e:
        out = e
    finally:
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
    return out, peak


def test_unpaired_plan_inputs_are_bounded_in_bytes_and_elements(tmp_path):
    """Nine zstd-compressed plan inputs of 8 MiB that never pair (each a list of 4 M numbers):
    parsing them all kept 8 lists of 4 M items (GBs at the issue's 57 MiB); now the first is
    refused for its elements, having held a few copies of its own bytes at most."""
    size = 8 << 20
    text = b"[" + b"0," * (size // 2) + b"0]"
    path = tmp_path / "pending.mcap"
    path.write_bytes(fr.mcap_file(fr.chunk_record(fr.channel_record(1, fr.TOPICS[0])), *(
        fr.chunk_record(fr.message_record(1, 10 + i, text), compression="zstd") for i in range(9))))
    assert path.stat().st_size < size // 100
    out, peak = traced_peak(lambda: list(Recording([path])))
    assert peak < 4 * size, peak
    assert isinstance(out, WireError) and "elements exceed the limit of 65536 (MAX_ELEMENTS)" in str(out), out


def test_a_chunk_that_decompresses_past_its_declared_size_is_cut_there(tmp_path):
    """A zstd chunk declaring 1 MiB whose data holds 64 MiB (its frame says so): the decompressor
    stops at 1 MiB + 1 byte."""
    import zstandard

    bomb = zstandard.ZstdCompressor().compress(b"\0" * (64 << 20))
    path = tmp_path / "bomb.mcap"
    path.write_bytes(fr.mcap_file(fr.chunk_record(b"", compression="zstd", declared=1 << 20, stored=bomb)))
    out, peak = traced_peak(lambda: list(Recording([path])))
    assert peak < 8 << 20, peak
    assert isinstance(out, RecordingError), out
    assert "bomb.mcap: unreadable MCAP: record 1 (Chunk) at byte " in str(out), out
    assert "decompresses to more than the 1048576 bytes it declares" in str(out), out


def test_a_chunk_declaring_more_than_a_record_may_hold_is_refused_unread(tmp_path, capsys):
    path = tmp_path / "big.mcap"
    path.write_bytes(fr.mcap_file(fr.chunk_record(b"", declared=1 << 40, stored=b"\0" * 64)))
    assert run(path, "--checkpoint", "preset:tiny") == 2
    line = one_error(capsys)
    assert "big.mcap: unreadable MCAP: record 1 (Chunk) at byte 29: declares 1099511627776 bytes uncompressed, " \
           "over the limit of 83886080 (MAX_RECORD_BYTES)" in line, line


# --- 4. out-of-range budgets, frames whose PNG is not their shape --------------------------------
@pytest.mark.parametrize("budget", [math.nan, -1e300, 0.0, math.inf])
def test_a_non_finite_or_negative_budget_is_refused(good, tmp_path, budget, capsys):
    def edit(data):
        d = json.loads(data)
        d["budget_ms"] = budget
        return json.dumps(d).encode()  # NaN and Infinity as Python writes them

    path, t = edited(good, tmp_path / "budget.mcap", fr.TOPICS[0], edit)
    out = tmp_path / "out.mcap"
    assert run(path, "--checkpoint", "preset:tiny", "--out-mcap", out) == 2
    line = one_error(capsys)
    assert f"budget.mcap: plan at log time {t}: /hydra/plan_input: budget_ms: expected null or a finite time > 0 " \
           f"ms, got " in line, line
    assert not out.exists()


def test_a_frame_whose_png_is_not_its_shape_is_refused(good, tmp_path, capsys):
    def edit(data):
        d = json.loads(data)
        d["shape"] = [3, 32, 32]  # the PNG is 16 x 16
        return json.dumps(d).encode()

    path, t = edited(good, tmp_path / "shape.mcap", fr.TOPICS[2], edit)
    assert run(path, "--checkpoint", "preset:tiny") == 2
    line = one_error(capsys)
    assert f"shape.mcap: frame at log time {t}: /hydra/frame: shape: [3, 32, 32] but the PNG has 16x16 px" in line


def test_the_replayed_recording_is_standard_json(good, tmp_path):
    out = tmp_path / "out.mcap"
    assert run(good, "--checkpoint", "preset:tiny", "--out-mcap", out) == 0
    def refuse(constant):
        raise AssertionError(f"non-standard JSON {constant}")

    for m in fr.read_messages(out):
        if m.encoding == "json":
            json.loads(m.data, parse_constant=refuse)


# --- 5. no traceback reaches the user ------------------------------------------------------------
def test_an_internal_error_is_one_line_with_the_version(good, monkeypatch, capsys):
    def broken(*args, **kwargs):
        raise ZeroDivisionError("a bug")

    monkeypatch.setattr(replay, "replay_iter", broken)
    assert run(good, "--checkpoint", "preset:tiny") == 2
    err = capsys.readouterr().err
    assert "hydra-replay: internal error (ZeroDivisionError: a bug) in hydra-nav " in err and "Traceback" not in err


def _png_edit(how):
    """An edit of a /hydra/frame message that corrupts its PNG: a byte of the image data flipped
    (``crc``: the chunk's CRC left as it was; ``zlib``: the CRC made right again), or a row filter
    made unknown in a well-formed stream (``filter``)."""
    import base64
    import struct
    import zlib

    def edit(data):
        d = json.loads(data)
        png = bytearray(base64.b64decode(d["image"]))
        at = png.index(b"IDAT") - 4
        n = struct.unpack_from(">I", png, at)[0]
        body = bytes(png[at + 8:at + 8 + n])
        if how == "filter":
            raw = bytearray(zlib.decompress(body))
            raw[0] = 7
            body = zlib.compress(bytes(raw))
        else:
            body = body[:n // 2] + bytes([body[n // 2] ^ 0x40]) + body[n // 2 + 1:]
        crc = zlib.crc32(b"IDAT" + body) if how != "crc" else struct.unpack_from(">I", png, at + 8 + n)[0]
        png[at:at + 12 + n] = struct.pack(">I", len(body)) + b"IDAT" + body + struct.pack(">I", crc)
        d["image"] = base64.b64encode(bytes(png)).decode()
        return json.dumps(d).encode()
    return edit


@pytest.mark.parametrize("how, message", [
    ("crc", "PNG chunk b'IDAT' at byte 33: its CRC does not match"),
    ("zlib", "its image data does not decompress"),
    ("filter", "a row has an unknown filter type"),
])
def test_a_corrupt_png_is_one_line_and_nothing_from_libpng(good, tmp_path, how, message, capfd):
    """Found by the fuzzer (plain:flip@...): libpng printed "libpng error: IDAT: incorrect data
    check" on stderr beside the error line. The PNG is now checked whole before it is decoded."""
    path, _ = edited(good, tmp_path / "png.mcap", fr.TOPICS[2], _png_edit(how))
    assert run(path, "--checkpoint", "preset:tiny") == 2
    err = capfd.readouterr().err
    assert "libpng" not in err, err
    lines = [x for x in err.splitlines() if x.startswith("hydra-replay")]
    assert len(lines) == 1 and "png.mcap: plan at log time " in lines[0] and "/hydra/plan_input: history[" in lines[0]
    assert message in lines[0], lines[0]
