"""``--record``: plans written to MCAP a Foxglove reader opens, bounded, never stalling a reply.

A real server (tiny model) answers real HydraClient calls; the files are read back with the
``mcap`` reader, independent of the writer.
"""

import base64
import io
import json
import os
import threading
import time
from collections import Counter
from pathlib import Path

import cv2
import numpy as np
import pytest

pytest.importorskip("foxglove", reason="recording needs foxglove-sdk (the [server] extra)")
from mcap.reader import make_reader  # noqa: E402

import torch  # noqa: E402

from hydra_client import HydraClient, observation  # noqa: E402
from hydra_server.model.config import get_preset  # noqa: E402
from hydra_server.model.hydra import HydraModel  # noqa: E402
from hydra_server.serving.config import ServerConfig  # noqa: E402
from hydra_server.serving.recording import plan_input  # noqa: E402
from hydra_server.serving.recording import recorder as recorder_mod  # noqa: E402
from hydra_server.serving.recording.recorder import CHANNELS, PlanRecord, Recorder  # noqa: E402
from hydra_server.testing.server_thread import ServerThread  # noqa: E402

TIMEOUT = 20.0


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return HydraModel(get_preset("tiny")).eval()


def history(n=3, size=16, seed=0):
    rng = np.random.default_rng(seed)
    t = time.monotonic()
    return [observation(t - (n - 1 - i) * 0.25, rng.integers(0, 255, (size, size, 3), dtype=np.uint8),
                        (0.1 * i, 0.05 * i, 0.1 * i), (0.4, 0.0)) for i in range(n)]


def serve_and_plan(model, n_plans, **fields):
    """Start a recording server, make ``n_plans`` Plan calls (and one FollowPath), stop it."""
    srv = ServerThread(model, **fields)
    client = HydraClient(srv.address, timeout=TIMEOUT, robot_id="rec")
    try:
        for i in range(n_plans):
            p = client.plan(history(seed=i), goal_xy=(2.0, 0.5), iterations=2, candidates=4, seed=i + 1)
            assert np.isfinite(p.actions).all()
        client.follow_path(history(), path=[(0.5, 0.0), (1.0, 0.2)], mode="cfg", candidates=4)
    finally:
        client.close()
        srv.stop(grace=1.0)
    return srv.server


def read(path, log_time_order=True):
    with open(path, "rb") as f:
        reader = make_reader(f)
        msgs = [(sch, ch, msg) for sch, ch, msg in reader.iter_messages(log_time_order=log_time_order)]
    return msgs


def test_plans_recorded_per_channel(model, tmp_path):
    server = serve_and_plan(model, 3, record_dir=str(tmp_path))
    files = sorted(tmp_path.glob("hydra-*.mcap"))
    assert len(files) == 1 and server.recorder.written == 4 and server.recorder.dropped == 0
    msgs = read(files[0])
    counts = Counter(ch.topic for _, ch, _ in msgs)
    # 3 Plan + 1 FollowPath, the warm-up not recorded; each distinct frame once: the FollowPath
    # plans on the first Plan's three frames.
    assert counts == {**{c: 4 for c in CHANNELS}, "/hydra/frame": 9}
    schemas = {ch.topic: (sch.name, sch.encoding, ch.message_encoding) for sch, ch, _ in msgs}
    assert schemas["/hydra/camera"] == ("foxglove.CompressedImage", "protobuf", "protobuf")
    assert schemas["/hydra/robot"] == ("foxglove.SceneUpdate", "protobuf", "protobuf")
    assert schemas["/hydra/candidates"] == ("foxglove.SceneUpdate", "protobuf", "protobuf")
    assert schemas["/hydra/plan_stats"] == ("hydra.PlanStats", "jsonschema", "json")
    assert schemas["/hydra/plan_input"] == ("hydra.PlanInput", "jsonschema", "json")
    assert schemas["/hydra/frame"] == ("hydra.Frame", "jsonschema", "json")
    # One timeline: each plan's messages share its log time (its new frames too: 3, 3, 3, 0).
    times = Counter(msg.log_time for _, _, msg in msgs)
    assert len(times) == 4 and list(times.values()) == [len(CHANNELS) + 2] * 3 + [len(CHANNELS) - 1]
    stats = [json.loads(msg.data) for _, ch, msg in msgs if ch.topic == "/hydra/plan_stats"]
    assert [s["rpc"] for s in stats] == ["Plan"] * 3 + ["FollowPath"]
    for s in stats:
        assert len(s["v"]) == len(s["w"]) == len(s["x"]) == len(s["y"]) == len(s["yaw"]) == 4
        assert "total" in s["cost"] and s["timing_ms"]["total"] > 0
        assert s["candidates"] >= 1 and s["robot_id"] == "rec"
    inputs = [json.loads(msg.data) for _, ch, msg in msgs if ch.topic == "/hydra/plan_input"]
    assert [(i["rpc"], i["planner"], i["seed"]) for i in inputs] == [("Plan", "dlp", 1), ("Plan", "dlp", 2),
                                                                     ("Plan", "dlp", 3), ("FollowPath", "cfg", 0)]
    assert inputs[0]["options"]["iterations"] == 2 and inputs[0]["options"]["candidates"] == 4
    assert all(i["generator_state"] for i in inputs)  # the unseeded FollowPath too: replayable draws
    first = inputs[0]["history"]
    assert len(first) == 3 and first[-1]["pose"] == pytest.approx([0.2, 0.1, 0.2])
    assert [h["frame"] for h in inputs[3]["history"]] == [h["frame"] for h in first]
    frames = {f["digest"]: f for f in (json.loads(msg.data) for _, ch, msg in msgs if ch.topic == "/hydra/frame")}
    assert len(frames) == 9 and set(frames) == {h["frame"] for i in inputs for h in i["history"]}
    f0 = frames[first[0]["frame"]]
    png = cv2.imdecode(np.frombuffer(base64.b64decode(f0["image"]), np.uint8), cv2.IMREAD_COLOR)
    assert png.shape == (16, 16, 3) and f0["shape"] == [3, 16, 16]
    rgb = np.ascontiguousarray(cv2.cvtColor(png, cv2.COLOR_BGR2RGB).transpose(2, 0, 1))
    assert plan_input.frame_digest(rgb) == first[0]["frame"] and len(first[0]["frame"]) == 32
    # Each frame before the first plan input that references it (file order).
    order = [(ch.topic, json.loads(msg.data)) for _, ch, msg in read(files[0], log_time_order=False)
             if ch.topic in ("/hydra/frame", "/hydra/plan_input")]
    written = set()
    for topic, d in order:
        if topic == "/hydra/frame":
            written.add(d["digest"])
        else:
            assert {h["frame"] for h in d["history"]} <= written
    assert inputs[0]["goal"]["position"] == pytest.approx([2.0, 0.5]) and inputs[3]["goal"]["path"]
    for _, ch, msg in msgs:
        if ch.topic == "/hydra/camera":  # the JPEG inside the protobuf message decodes to the S x S frame
            start, end = msg.data.index(b"\xff\xd8"), msg.data.rindex(b"\xff\xd9") + 2
            img = cv2.imdecode(np.frombuffer(msg.data[start:end], np.uint8), cv2.IMREAD_COLOR)
            assert img.shape == (16, 16, 3)


def test_drive_plans_recorded(model, tmp_path):
    srv = ServerThread(model, record_dir=str(tmp_path))
    client = HydraClient(srv.address, timeout=TIMEOUT)
    session = client.drive(goal_xy=(3.0, 0.0), goal_frame="odom", iterations=1, candidates=4)
    rng = np.random.default_rng(0)
    try:
        end = time.monotonic() + TIMEOUT
        i = 0
        while session.stats().plans_accepted < 2 and time.monotonic() < end:
            now = time.monotonic()
            session.send_observation(observation(now, rng.integers(0, 255, (16, 16, 3), dtype=np.uint8),
                                                 (0.1 * i, 0.0, 0.0), (0.3, 0.0)))
            i += 1
            time.sleep(0.25)
        assert session.stats().plans_accepted >= 2
    finally:
        session.close()
        client.close()
        srv.stop(grace=1.0)
    msgs = [(ch.topic, json.loads(msg.data)) for f in tmp_path.glob("*.mcap") for _, ch, msg in read(f)
            if ch.topic in ("/hydra/plan_stats", "/hydra/plan_input", "/hydra/frame")]
    stats = [d for topic, d in msgs if topic == "/hydra/plan_stats"]
    assert len(stats) == srv.server.recorder.written >= 2 and {s["rpc"] for s in stats} == {"Drive"}
    # The sliding window: each distinct frame stored once, not once per plan that saw it.
    refs = [h["frame"] for topic, d in msgs if topic == "/hydra/plan_input" for h in d["history"]]
    frames = [d["digest"] for topic, d in msgs if topic == "/hydra/frame"]
    assert len(frames) == len(set(frames)) == len(set(refs)) < len(refs)


def test_rotation_and_retention(model, tmp_path):
    stale = tmp_path / "hydra-20000101T000000-0.mcap"  # an earlier run's file counts too
    stale.write_bytes(b"old")
    os.utime(stale, (0, 0))
    server = serve_and_plan(model, 6, record_dir=str(tmp_path), record_max_mb=0.004, record_max_files=2)
    rec = server.recorder
    assert rec.written == 7 and rec.failed is None
    files = sorted(tmp_path.glob("hydra-*.mcap"), key=lambda p: int(p.stem.rsplit("-", 1)[1]))
    assert len(files) == 2 and not stale.exists()  # rotated more than twice, the oldest deleted
    assert int(files[-1].stem.rsplit("-", 1)[1]) >= 2
    kept = sum(Counter(ch.topic for _, ch, _ in read(f))["/hydra/plan_stats"] for f in files)
    assert 1 <= kept < 7
    for f in files:  # each file stands alone: its own schemas and channels, the frames its plans use
        assert {ch.topic for _, ch, _ in read(f)} == set(CHANNELS)
        assert_frames_before_use(f)


def assert_frames_before_use(path):
    """Every frame a plan input of ``path`` references is in the file before it, and only once."""
    written = []
    for _, ch, msg in read(path, log_time_order=False):
        d = json.loads(msg.data) if ch.topic in ("/hydra/frame", "/hydra/plan_input") else None
        if ch.topic == "/hydra/frame":
            written.append(d["digest"])
        elif d is not None:
            assert {h["frame"] for h in d["history"]} <= set(written)
    assert len(written) == len(set(written))
    return written


def test_docs_table_lists_every_channel():
    table = (Path(__file__).resolve().parents[1] / "docs" / "recording.md").read_text()
    for c in CHANNELS:
        assert f"\n| `{c}` |" in table


def sliding_records(n_plans, k=3, size=16, seed=0):
    """PlanRecords of a Drive-like stream: plan i saw frames i..i+k-1 (newest last)."""
    from hydra_server.serving.recording.plan_input import PlanInput

    rng = np.random.default_rng(seed)
    frames = [rng.integers(0, 255, (3, size, size), dtype=np.uint8) for _ in range(n_plans + k - 1)]
    out = []
    for i in range(n_plans):
        r = _record(i)
        r.log_time_ns = 1_000_000_000 + i
        window = range(i, i + k)
        r.inputs = PlanInput(
            rpc="Drive", request_id=str(i), planner="dlp", options={}, constraints=None, seed=0, generator_state=None,
            budget_ms=None, precision="fp32", image_size=size, context_length=k, horizon=4,
            stamps=[0.25 * j for j in window], images=[frames[j].copy() for j in window],
            poses=[np.array([0.1 * j, 0.0, 0.0]) for j in window], actions=[np.array([0.3, 0.0]) for _ in window],
            goal_position=np.array([3.0, 0.0]))
        out.append(r)
    return frames, out


@pytest.mark.parametrize("cap", [None, ("MAX_FRAMES", 8), ("MAX_FRAME_BYTES", 6000)])
def test_sliding_window_frames_stored_once(tmp_path, monkeypatch, cap):
    """20 plans over a sliding window of 3 frames: 22 frame messages, not 60; past the cap on
    digests (here 8) or on their bytes (here about 5 frames) the writer starts over and writes
    frames again, and the reader, on the same caps, still resolves every plan's frames exactly."""
    from hydra_server.serving.recording.reader import Recording

    if cap is not None:
        monkeypatch.setattr(plan_input, *cap)
    frames, records = sliding_records(20)
    path = tmp_path / "s.mcap"
    assert recorder_mod.write_mcap(path, records) == 20
    written = assert_frames_before_use(path) if cap is None else [
        json.loads(m.data)["digest"] for _, ch, m in read(path, log_time_order=False) if ch.topic == "/hydra/frame"]
    if cap is None:
        assert len(written) == 22
    else:
        assert 22 < len(written) < 60 and len(set(written)) == 22
    plans = list(Recording([path]))
    assert len(plans) == 20
    for i, p in enumerate(plans):
        assert all(np.array_equal(a, frames[i + j]) for j, a in enumerate(p.inputs.images))


def test_unwritable_dir_disables_recording_not_serving(model, tmp_path, caplog):
    blocker = tmp_path / "a-file"
    blocker.write_text("not a directory")
    server = serve_and_plan(model, 3, record_dir=str(blocker / "rec"))
    rec = server.recorder
    assert rec.failed is not None and rec.written == 0
    assert server.metrics.recording_errors._value.get() == 1
    assert sum("recording to" in r.getMessage() for r in caplog.records if r.levelname == "ERROR") == 1


def test_writer_error_midway(model, tmp_path, monkeypatch):
    calls = [0]
    original = recorder_mod._McapFiles.write

    def flaky(self, r):
        calls[0] += 1
        if calls[0] == 2:
            raise OSError(28, "No space left on device")
        return original(self, r)

    monkeypatch.setattr(recorder_mod._McapFiles, "write", flaky)
    server = serve_and_plan(model, 4, record_dir=str(tmp_path))  # every reply still checked
    rec = server.recorder
    assert rec.written == 1 and "No space left" in rec.failed
    assert server.metrics.recording_errors._value.get() == 1
    assert Counter(ch.topic for _, ch, _ in read(next(tmp_path.glob("*.mcap")))) == {**{c: 1 for c in CHANNELS},
                                                                                   "/hydra/frame": 3}


class FullDisk(io.BytesIO):
    """A file that takes ``room`` bytes, then fails as a full disk does."""

    def __init__(self, room):
        super().__init__()
        self.room = room

    def write(self, b):
        if self.tell() + len(b) > self.room:
            raise OSError(28, "No space left on device")
        return super().write(b)


def test_disk_full_midway(model, tmp_path, monkeypatch):
    # Room for about two plans (the plan inputs carry ~8 kB each: the generator state and the frames).
    monkeypatch.setattr(recorder_mod, "_create", lambda path: FullDisk(24000))
    server = serve_and_plan(model, 4, record_dir=str(tmp_path))  # every reply still checked
    rec = server.recorder
    assert rec.failed is not None and 1 <= rec.written < 5, (rec.written, rec.failed)
    assert server.metrics.recording_errors._value.get() == 1


def _record(i=0):
    return PlanRecord(log_time_ns=time.time_ns(), rpc="Plan", request_id=str(i), robot_id="", planner="dlp",
                      image=np.zeros((3, 16, 16), np.uint8), history_poses=np.zeros((1, 3)),
                      newest_pose=np.zeros(3), goal_points=np.ones((1, 2)), poses=np.zeros((4, 3)),
                      actions=np.zeros((4, 2)), candidate_poses=np.zeros((2, 4, 3)),
                      candidate_costs=np.array([1.0, 2.0]))


def test_full_queue_drops_without_blocking(tmp_path, monkeypatch):
    release = threading.Event()
    monkeypatch.setattr(recorder_mod.Recorder, "_write", lambda self, r: release.wait(10))
    drops = []
    rec = Recorder(tmp_path, queue_size=4, on_drop=lambda: drops.append(1))
    try:
        t0 = time.perf_counter()
        accepted = [rec.submit(_record(i)) for i in range(200)]
        elapsed = time.perf_counter() - t0
        assert elapsed < 0.1  # 200 submits against a stuck writer: no waiting
        assert sum(accepted) <= 5 and rec.dropped == 200 - sum(accepted) == len(drops)
    finally:
        release.set()
        rec.close()
    assert rec.written == sum(accepted)


@pytest.mark.parametrize("field,value", [("record_max_mb", 0), ("record_max_mb", float("nan")),
                                         ("record_max_files", 0), ("record_max_files", 1.5),
                                         ("record_dir", ""), ("record_dir", 3)])
def test_config_validation(field, value):
    with pytest.raises(ValueError, match=rf"{field}={value!r}"):
        ServerConfig(**{field: value})


def test_cli_flags():
    from hydra_server.serving.cli import _config, _parser

    cfg = _config(_parser().parse_args(["--checkpoint", "demo", "--record", "/tmp/r", "--record-max-mb", "8",
                                        "--record-max-files", "3"]))
    assert (cfg.record_dir, cfg.record_max_mb, cfg.record_max_files) == ("/tmp/r", 8, 3)
    assert ServerConfig().record_dir is None


def test_frames_beyond_the_readers_table_are_a_clear_error(tmp_path, monkeypatch):
    """A file that counts on more frames than a reader keeps (a writer with a larger table): the
    plan that needs an evicted frame is an error naming the plan and the digest."""
    from hydra_server.serving.recording.reader import Recording
    from hydra_server.serving.wire import WireError

    _, records = sliding_records(6)
    path = tmp_path / "s.mcap"
    recorder_mod.write_mcap(path, records)
    monkeypatch.setattr(plan_input, "MAX_FRAMES", 2)  # fewer than one plan's 3 frames
    with pytest.raises(WireError) as e:
        list(Recording([path]))
    digest = json.loads(next(m.data for _, ch, m in read(path, log_time_order=False)
                             if ch.topic == "/hydra/frame"))["digest"]
    assert e.value.field == f"s.mcap: plan at log time {records[0].log_time_ns}: /hydra/plan_input: history[0].frame"
    assert f"frame {digest} is missing" in e.value.message and "2 frames" in e.value.message


def test_a_non_finite_cost_term_is_written_as_null_and_read_back_without_it(tmp_path):
    """Standard JSON only (never NaN or Infinity, which Foxglove refuses): a cost term a planner
    left non-finite is null in the file, and the reader leaves it out."""
    from hydra_server.serving.recording.reader import Recording

    _, records = sliding_records(1)
    records[0].cost_terms = {"total": float("nan"), "geo": 1.5, "prior": float("inf")}
    path = tmp_path / "nan.mcap"
    recorder_mod.write_mcap(path, records)

    def refuse(constant):
        raise AssertionError(f"non-standard JSON {constant}")

    (stats,) = [json.loads(m.data, parse_constant=refuse) for _, ch, m in read(path) if ch.topic == "/hydra/plan_stats"]
    assert stats["cost"] == {"total": None, "geo": 1.5, "prior": None}
    (plan,) = Recording([path])
    assert plan.cost == {"geo": 1.5}
