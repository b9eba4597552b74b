"""Every limit a recording is read within (docs/recording.md), at its boundary: at the limit the
file reads, one past it fails with a message naming the limit. Large limits are lowered with
monkeypatch to a real message's size, so the boundary is the real code path's.
"""

import dataclasses
import json

import pytest

pytest.importorskip("foxglove", reason="recording needs foxglove-sdk (the [server] extra)")

from hydra_client import bounded_json
from hydra_server.serving.recording import mcap_records, plan_input, reader
from hydra_server.serving.recording.reader import Recording
from hydra_server.serving.wire import WireError
from hydra_server.testing import fuzz_recordings as fr


@pytest.fixture
def good(small_recording):
    return small_recording


@pytest.fixture(scope="module")
def first_plan(small_recording):
    """The messages of the recording's first plan: its stats, its frames, its input."""
    messages = fr.read_messages(small_recording)
    t = next(m.log_time for m in messages if m.topic == fr.TOPICS[0])
    mine = [m for m in messages if m.log_time == t and m.topic in fr.TOPICS]
    return (next(m for m in mine if m.topic == fr.TOPICS[1]), [m for m in mine if m.topic == fr.TOPICS[2]],
            next(m for m in mine if m.topic == fr.TOPICS[0]))


def plans(tmp_path, messages) -> list:
    path = tmp_path / "f.mcap"
    path.write_bytes(fr.write_messages(messages))
    return list(Recording([path]))


def refused(tmp_path, messages, *words) -> str:
    with pytest.raises(ValueError) as e:
        plans(tmp_path, messages)
    assert all(w in str(e.value) for w in words), e.value
    return str(e.value)


# --- bounded_json ------------------------------------------------------------------------------
def test_json_depth_at_the_limit_reads_one_past_fails():
    d = bounded_json.MAX_DEPTH
    assert bounded_json.loads("[" * d + "]" * d, max_bytes=1 << 20) is not None
    with pytest.raises(bounded_json.JSONLimitError, match=rf"nested {d + 1} deep, beyond the limit of {d} "
                                                          r"\(MAX_DEPTH\)"):
        bounded_json.loads("[" * (d + 1) + "]" * (d + 1), max_bytes=1 << 20)


def test_json_elements_at_the_limit_read_one_past_fails():
    n = bounded_json.MAX_ELEMENTS
    assert len(bounded_json.loads(json.dumps([0] * n), max_bytes=1 << 20)) == n
    assert len(bounded_json.loads(json.dumps({str(i): "a,b[" for i in range(n)}), max_bytes=1 << 22)) == n
    with pytest.raises(bounded_json.JSONLimitError, match=rf"{n + 1} elements exceed the limit of {n} "
                                                          r"\(MAX_ELEMENTS\)"):
        bounded_json.loads(json.dumps([0] * (n + 1)), max_bytes=1 << 20)


def test_json_integer_digits_and_bytes_at_the_limit():
    d = bounded_json.MAX_INT_DIGITS
    assert bounded_json.loads("9" * d, max_bytes=100) == int("9" * d)
    with pytest.raises(bounded_json.JSONLimitError, match=rf"{d + 1} digits exceeds the limit of {d} "
                                                          r"\(MAX_INT_DIGITS\)"):
        bounded_json.loads("9" * (d + 1), max_bytes=100)
    assert bounded_json.loads(b'"ab"', max_bytes=4) == "ab"
    with pytest.raises(bounded_json.JSONLimitError, match="5 bytes exceed the limit of 4"):
        bounded_json.loads(b'"abc"', max_bytes=4)


# --- the MCAP records --------------------------------------------------------------------------
def read_file(tmp_path, data: bytes, topics=(fr.TOPICS[0],)) -> list:
    path = tmp_path / "m.mcap"
    path.write_bytes(data)
    with open(path, "rb") as f:
        return list(mcap_records.McapFile(f).messages(set(topics)))


def test_a_record_at_max_record_bytes_reads_one_past_fails(tmp_path, monkeypatch):
    monkeypatch.setattr(mcap_records, "MAX_RECORD_BYTES", 4096)
    channel = fr.channel_record(1, fr.TOPICS[0])
    at = fr.message_record(1, 5, b"x" * (4096 - 22))  # 22: the message's own header
    (m,) = read_file(tmp_path, fr.mcap_file(channel, at))
    assert len(m.data) == 4096 - 22 and m.log_time == 5 and m.index == 0
    with pytest.raises(mcap_records.McapFormatError, match=r"4097 bytes exceed the limit of 4096 \(MAX_RECORD_BYTES\)"):
        read_file(tmp_path, fr.mcap_file(channel, fr.message_record(1, 5, b"x" * (4096 - 21))))


def test_a_chunk_declaring_max_record_bytes_reads_one_past_fails(tmp_path, monkeypatch):
    monkeypatch.setattr(mcap_records, "MAX_RECORD_BYTES", 4096)
    channel = fr.channel_record(1, fr.TOPICS[0])
    records = channel + fr.message_record(1, 5, b"y" * (4096 - len(channel) - 31))
    assert len(records) == 4096
    (m,) = read_file(tmp_path, fr.mcap_file(fr.chunk_record(records, compression="zstd")))
    assert m.data == b"y" * (4096 - len(channel) - 31)
    with pytest.raises(mcap_records.McapFormatError, match=r"declares 4097 bytes uncompressed, over the limit of 4096 "
                                                           r"\(MAX_RECORD_BYTES\)"):
        read_file(tmp_path, fr.mcap_file(fr.chunk_record(records + b"\0", compression="zstd")))


def test_a_file_decompressing_to_max_file_decompressed_bytes_reads_one_past_fails(tmp_path, monkeypatch):
    channel = fr.channel_record(1, fr.TOPICS[0])
    chunk = channel + fr.message_record(1, 5, b"z" * 1000)
    monkeypatch.setattr(mcap_records, "MAX_FILE_DECOMPRESSED_BYTES", 3 * len(chunk))
    three = [fr.chunk_record(chunk, compression="lz4")] * 3
    assert len(read_file(tmp_path, fr.mcap_file(*three))) == 3
    with pytest.raises(mcap_records.McapFormatError, match=r"record 4 \(Chunk\) at byte \d+: the file decompresses to "
                                                           r"more than \d+ bytes \(MAX_FILE_DECOMPRESSED_BYTES\)"):
        read_file(tmp_path, fr.mcap_file(*three, fr.chunk_record(b"\0", compression="lz4")))


def test_channels_and_topics_at_their_limits(tmp_path):
    n, t = mcap_records.MAX_CHANNELS, mcap_records.MAX_TOPIC_BYTES
    assert read_file(tmp_path, fr.mcap_file(*(fr.channel_record(i, f"/c{i}") for i in range(n)))) == []
    with pytest.raises(mcap_records.McapFormatError, match=rf"more than {n} channels \(MAX_CHANNELS\)"):
        read_file(tmp_path, fr.mcap_file(*(fr.channel_record(i, f"/c{i}") for i in range(n + 1))))
    long = "/" + "t" * (t - 1)
    (m,) = read_file(tmp_path, fr.mcap_file(fr.channel_record(1, long), fr.message_record(1, 5, b"{}")), (long,))
    assert m.topic == long
    with pytest.raises(mcap_records.McapFormatError, match=rf"a topic of {t + 1} bytes exceeds the limit of {t} "
                                                           r"\(MAX_TOPIC_BYTES\)"):
        read_file(tmp_path, fr.mcap_file(fr.channel_record(1, long + "t")))


# --- the messages ------------------------------------------------------------------------------
@pytest.mark.parametrize("module, name, which", [
    (plan_input, "MAX_INPUT_BYTES", "input"), (reader, "MAX_STATS_BYTES", "stats"),
    (reader, "MAX_FRAME_MESSAGE_BYTES", "frame")])
def test_a_message_at_its_size_limit_reads_one_past_fails(tmp_path, monkeypatch, first_plan, module, name, which):
    stats, frames, inputs = first_plan
    size = {"input": len(inputs.data), "stats": len(stats.data), "frame": max(len(f.data) for f in frames)}[which]
    monkeypatch.setattr(module, name, size)
    assert len(plans(tmp_path, [stats, *frames, inputs])) == 1
    monkeypatch.setattr(module, name, size - 1)
    refused(tmp_path, [stats, *frames, inputs], f"{size} bytes exceeds the limit of {size - 1} ({name})")


def test_a_frame_png_at_its_limit_reads_one_past_fails(tmp_path, monkeypatch, first_plan):
    stats, frames, inputs = first_plan
    png = max(len(plan_input.decode_frame(json.loads(f.data))[1]) for f in frames)
    monkeypatch.setattr(plan_input, "MAX_FRAME_PNG_BYTES", png)
    assert len(plans(tmp_path, [stats, *frames, inputs])) == 1
    monkeypatch.setattr(plan_input, "MAX_FRAME_PNG_BYTES", png - 1)
    refused(tmp_path, [stats, *frames, inputs], f"image: {png} bytes exceeds the limit of {png - 1} "
                                                f"(MAX_FRAME_PNG_BYTES)")


def test_a_plans_decoded_pixels_at_the_limit_read_one_past_fails(tmp_path, monkeypatch, first_plan):
    stats, frames, inputs = first_plan
    n = sum(h["frame"] is not None for h in json.loads(inputs.data)["history"])
    pixels = n * 3 * 16 * 16
    monkeypatch.setattr(plan_input, "MAX_DECODED_BYTES", pixels)
    assert len(plans(tmp_path, [stats, *frames, inputs])) == 1
    monkeypatch.setattr(plan_input, "MAX_DECODED_BYTES", pixels - 1)
    refused(tmp_path, [stats, *frames, inputs], f"image_size: {n} frames of 3 x 16 x 16 decode to {pixels} bytes, "
                                                f"over the limit of {pixels - 1} (MAX_DECODED_BYTES)")


def test_history_at_max_history_decodes_one_past_fails(first_plan):
    _, _, inputs = first_plan
    msg = json.loads(inputs.data)
    n = plan_input.MAX_HISTORY
    msg["history"] = [{"stamp": float(i), "frame": None, "pose": None, "action": None} for i in range(n)]
    assert len(plan_input.decode(msg).stamps) == n
    msg["history"].append({"stamp": float(n), "frame": None, "pose": None, "action": None})
    with pytest.raises(WireError, match=f"expected 1..{n} observations, got {n + 1}"):
        plan_input.decode(msg)


def with_lone_stats(first_plan, k):
    """The first plan with ``k`` stats halves of other plans between its stats and its input."""
    stats, frames, inputs = first_plan
    lone = [dataclasses.replace(stats, log_time=stats.log_time + 1 + i) for i in range(k)]
    return [stats, *lone, *frames, inputs]


def test_max_pending_halves_wait_one_more_drops_the_oldest(tmp_path, first_plan):
    k = reader.MAX_PENDING - 1  # with the plan's own stats: MAX_PENDING halves waiting
    assert len(plans(tmp_path, with_lone_stats(first_plan, k))) == 1
    assert plans(tmp_path, with_lone_stats(first_plan, k + 1)) == []  # its stats were dropped


def test_max_pending_bytes_wait_one_more_byte_drops_the_oldest(tmp_path, monkeypatch, first_plan):
    stats = first_plan[0]
    monkeypatch.setattr(reader, "MAX_PENDING_BYTES", 4 * len(stats.data))
    assert len(plans(tmp_path, with_lone_stats(first_plan, 3))) == 1
    monkeypatch.setattr(reader, "MAX_PENDING_BYTES", 4 * len(stats.data) - 1)
    assert plans(tmp_path, with_lone_stats(first_plan, 3)) == []


def test_max_plans(good):
    assert Recording([good], limit=reader.MAX_PLANS).limit == reader.MAX_PLANS
    with pytest.raises(ValueError, match=rf"limit={reader.MAX_PLANS + 1} is invalid: expected 1..{reader.MAX_PLANS} "
                                         r"\(MAX_PLANS\)"):
        Recording([good], limit=reader.MAX_PLANS + 1)
