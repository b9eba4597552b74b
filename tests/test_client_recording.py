"""``client.drive(record=PATH)``: the robot's side of a drive session as MCAP, bounded, never stalling.

A real server (tiny model) answers a real DriveSession; the files are read back with the ``mcap``
reader, independent of the writer.
"""

import base64
import json
import logging
import time
from collections import Counter

import cv2
import numpy as np
import pytest

pytest.importorskip("mcap", reason="recording needs mcap (the [record] extra)")
pytest.importorskip("torch", reason="the server needs torch (the [server] extra)")
from mcap.reader import make_reader  # noqa: E402

import torch  # noqa: E402

from hydra_client import Deadman, HydraClient, observation  # noqa: E402
from hydra_client.recording import session_recorder as recording_mod  # noqa: E402
from hydra_client.recording import CHANNELS  # noqa: E402
from hydra_server.model.config import get_preset  # noqa: E402
from hydra_server.model.hydra import HydraModel  # noqa: E402
from hydra_server.testing.server_thread import ServerThread  # noqa: E402

TIMEOUT = 20.0
RATE = 50.0  # control loop, Hz


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return HydraModel(get_preset("tiny")).eval()


@pytest.fixture(scope="module")
def served(model):
    srv = ServerThread(model)
    client = HydraClient(srv.address, timeout=TIMEOUT, robot_id="rec")
    yield client
    client.close()
    srv.stop()


def drive(session, seconds, *, send_every=12, min_plans=1, until=lambda: True):
    """A robot loop at RATE: an observation every ``send_every`` ticks, command() every tick; runs
    ``seconds`` and on until ``min_plans`` plans were accepted and ``until()`` (at most TIMEOUT). Returns the
    observations sent, the commands and the slowest command() call in seconds."""
    rng = np.random.default_rng(0)
    sent, commands, slowest = 0, [], 0.0
    start = time.monotonic()
    tick = 0
    while True:
        now = time.monotonic()
        if now - start > TIMEOUT or (now - start > seconds and session.stats().plans_accepted >= min_plans
                                     and until()):
            break
        if tick % send_every == 0:
            raw = tick % (2 * send_every) == 0  # both a JPEG the client encodes and raw RGB
            session.send_observation(observation(now, rng.integers(0, 255, (16, 16, 3), dtype=np.uint8),
                                                 (0.01 * tick, 0.0, 0.001 * tick), (0.3, 0.0),
                                                 image_format="raw" if raw else "jpeg"))
            sent += 1
        t0 = time.perf_counter()
        commands.append(session.command(now))
        slowest = max(slowest, time.perf_counter() - t0)
        tick += 1
        time.sleep(max(0.0, start + tick / RATE - time.monotonic()))
    return sent, commands, slowest


def read(path):
    with open(path, "rb") as f:
        return [(sch, ch, msg) for sch, ch, msg in make_reader(f).iter_messages(log_time_order=True)]


def by_topic(msgs, topic):
    return [json.loads(msg.data) for _, ch, msg in msgs if ch.topic == topic]


def test_drive_recorded_per_channel(served, tmp_path):
    path = tmp_path / "runs" / "drive.mcap"  # the directory is created
    session = served.drive(goal_xy=(3.0, 0.0), goal_frame="odom", iterations=1, candidates=4, record=str(path))
    try:
        sent, commands, _ = drive(session, 1.0, min_plans=2)
        stats = session.stats()
    finally:
        session.close()
    rec = session.recorder
    assert rec.failed is None and rec.dropped == 0 and rec.files == [path]
    msgs = read(path)
    counts = Counter(ch.topic for _, ch, _ in msgs)
    assert set(counts) <= set(CHANNELS)
    assert counts["/client/camera"] == counts["/client/odom"] == counts["/client/observation"] == sent
    assert sent == stats.observations_sent + stats.observations_superseded
    assert counts["/client/command"] == len(commands)
    assert counts["/client/plan"] == counts["/client/plan_info"] == stats.plans_received >= stats.plans_accepted >= 2
    assert counts["/client/goal"] == 1
    schemas = {ch.topic: (sch.name, sch.encoding, ch.message_encoding) for sch, ch, _ in msgs}
    assert schemas["/client/camera"] == ("foxglove.CompressedImage", "jsonschema", "json")
    assert schemas["/client/odom"] == ("foxglove.PoseInFrame", "jsonschema", "json")
    assert schemas["/client/plan"] == schemas["/client/goal"] == ("foxglove.PosesInFrame", "jsonschema", "json")
    assert schemas["/client/command"] == ("hydra.ClientCommand", "jsonschema", "json")
    # Every message is what its channel's schema says, every field of it documented there.
    jsonschema = pytest.importorskip("jsonschema")
    for sch, _, msg in msgs:
        schema, data = json.loads(sch.data), json.loads(msg.data)
        jsonschema.validate(data, schema)
        assert set(data) == set(schema["properties"]) and schema["title"] == sch.name
    # The frames decode (JPEG as sent, raw ones encoded by the writer) to the robot's 16 x 16 images.
    for img in by_topic(msgs, "/client/camera"):
        assert img["format"] == "jpeg" and img["frame_id"] == "camera"
        bgr = cv2.imdecode(np.frombuffer(base64.b64decode(img["data"]), np.uint8), cv2.IMREAD_COLOR)
        assert bgr.shape == (16, 16, 3)
    goal = by_topic(msgs, "/client/goal")[0]
    assert goal["frame_id"] == "odom" and goal["poses"][0]["position"]["x"] == 3.0
    # The commands are the ones command() returned, in order, each with its source.
    cmds = by_topic(msgs, "/client/command")
    assert [(c["v"], c["w"]) for c in cmds] == [(float(v), float(w)) for v, w in commands]
    assert {c["source"] for c in cmds} <= {"plan", "deadman"} and "plan" in {c["source"] for c in cmds}
    assert cmds[0]["source"] == "deadman" and (cmds[0]["v"], cmds[0]["w"]) == (0.0, 0.0)  # before any plan
    infos = by_topic(msgs, "/client/plan_info")
    assert sum(i["outcome"] == "accepted" for i in infos) == stats.plans_accepted
    assert all(len(i["v"]) == len(i["w"]) == 4 and i["frame_id"] == "odom" for i in infos)
    plans = by_topic(msgs, "/client/plan")
    assert all(len(p["poses"]) == 5 and p["frame_id"] == "odom" for p in plans)  # origin + 4 poses
    stamps = {o["stamp"] for o in by_topic(msgs, "/client/observation")}
    assert {i["observation_stamp"] for i in infos} <= stamps
    assert "connected" in {e["event"] for e in by_topic(msgs, "/client/events")}


def test_writer_failure_leaves_the_drive_alone(served, tmp_path, monkeypatch, caplog):
    calls = [0]
    original = recording_mod._Files.log

    def failing(self, topic, t, message):
        calls[0] += 1
        if calls[0] > 20:
            raise OSError(28, "No space left on device")
        original(self, topic, t, message)

    monkeypatch.setattr(recording_mod._Files, "log", failing)
    session = served.drive(goal_xy=(3.0, 0.0), goal_frame="odom", iterations=1, candidates=4,
                           record=tmp_path / "full.mcap")
    try:
        start = time.monotonic()
        sent, commands, slowest = drive(session, 1.5, min_plans=2)
        elapsed = time.monotonic() - start
        stats = session.stats()
    finally:
        session.close()
    rec = session.recorder
    assert rec.failed is not None and "No space left" in rec.failed and not rec.enabled
    assert sum("recording to" in r.getMessage() for r in caplog.records if r.levelname == "ERROR") == 1
    # The drive: plans kept coming and command() kept its rate with finite, bounded commands.
    assert stats.plans_accepted >= 2 and stats.observations_sent >= 2
    assert len(commands) >= 0.8 * RATE * elapsed and slowest < 0.05
    assert all(np.isfinite(c).all() and abs(c[0]) < 10 for c in commands)
    assert any(c != (0.0, 0.0) for c in commands[len(commands) // 2:])  # still driving after the failure
    read(tmp_path / "full.mcap")  # what was written before the failure is a readable file


def test_unwritable_path_disables_recording_not_the_drive(served, tmp_path, caplog):
    blocker = tmp_path / "a-file"
    blocker.write_text("not a directory")
    session = served.drive(goal_xy=(3.0, 0.0), goal_frame="odom", iterations=1, candidates=4,
                           record=blocker / "rec" / "x.mcap")
    try:
        _, commands, slowest = drive(session, 0.5)
        stats = session.stats()
    finally:
        session.close()
    rec = session.recorder
    assert rec.failed is not None and rec.written == 0 and rec.files == []
    assert sum("recording to" in r.getMessage() for r in caplog.records if r.levelname == "ERROR") == 1
    assert stats.plans_accepted >= 1 and slowest < 0.05 and any(c != (0.0, 0.0) for c in commands)


def test_slow_disk_drops_never_stalls(served, tmp_path, monkeypatch):
    original = recording_mod._Files.log

    def slow(self, topic, t, message):
        time.sleep(0.05)  # a disk far slower than the control rate
        original(self, topic, t, message)

    monkeypatch.setattr(recording_mod._Files, "log", slow)
    session = served.drive(goal_xy=(3.0, 0.0), goal_frame="odom", iterations=1, candidates=4,
                           record=tmp_path / "slow.mcap", record_queue=8)
    try:
        _, commands, slowest = drive(session, 0.8)
    finally:
        session.close()
    rec = session.recorder
    assert rec.dropped > 0 and rec.failed is None and slowest < 0.05
    assert rec.written < len(commands)  # the writer fell behind: records were dropped, not queued
    read(tmp_path / "slow.mcap")


def test_size_cap_rotates(served, tmp_path):
    path = tmp_path / "rot.mcap"
    session = served.drive(goal_xy=(3.0, 0.0), goal_frame="odom", iterations=1, candidates=4, record=path,
                           record_max_mb=0.025, record_max_files=3)
    try:
        drive(session, 1.0, send_every=2, until=lambda: not path.exists())  # rotated past max_files
    finally:
        session.close()
    rec = session.recorder
    assert rec.failed is None
    files = rec.files
    assert len(files) == 3 and files[-1].name.startswith("rot-") and not path.exists()  # oldest deleted
    assert sorted(tmp_path.glob("rot*.mcap")) == sorted(files)
    index = int(files[-1].stem.rsplit("-", 1)[1])
    assert index >= 3 and [f.name for f in files] == [f"rot-{i}.mcap" for i in range(index - 2, index + 1)]
    for f in files:  # each file stands alone: its schemas, its channels and the current goal
        msgs = read(f)
        assert by_topic(msgs, "/client/goal") and (len(msgs) > 10 or f == files[-1])
        assert f.stat().st_size <= 0.025 * 1024 * 1024 + 4096  # the cap, give or take a record


@pytest.mark.parametrize("record, match", [
    (42, "got int"), (b"x.mcap", "got bytes"), ("run.bag", "run.bag"), (".mcap", "'.mcap'"),
])
def test_bad_record_argument(served, record, match):
    with pytest.raises(ValueError, match=rf"record: expected a path to a \.mcap file.*{match}"):
        served.drive(goal_xy=(1.0, 0.0), record=record)


def test_existing_file_and_bad_limits(served, tmp_path):
    old = tmp_path / "old.mcap"
    old.write_bytes(b"keep me")
    with pytest.raises(ValueError, match="record: .*already exists"):
        served.drive(goal_xy=(1.0, 0.0), record=old)
    assert old.read_bytes() == b"keep me"
    with pytest.raises(ValueError, match="record_max_mb"):
        served.drive(goal_xy=(1.0, 0.0), record=tmp_path / "new.mcap", record_max_mb=0)


def test_missing_extra_names_it(served, tmp_path, monkeypatch):
    import builtins

    real = builtins.__import__

    def no_mcap(name, *args, **kwargs):
        if name == "mcap" or name.startswith("mcap."):
            raise ImportError("No module named 'mcap'")
        return real(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_mcap)
    with pytest.raises(ImportError, match=r"hydra-nav\[record\]"):
        served.drive(goal_xy=(1.0, 0.0), record=tmp_path / "x.mcap")


def test_robot_frame_goal_and_events_logged(served, tmp_path, caplog):
    caplog.set_level(logging.ERROR)
    session = served.drive(goal_xy=(1.0, 0.0), goal_frame="robot", iterations=1, candidates=4,
                           record=tmp_path / "g.mcap")
    try:
        drive(session, 0.3)
        session.set_goal((2.0, 0.0), frame="robot")  # anchored at the last pose: logged in odometry
    finally:
        session.close()
    goals = by_topic(read(tmp_path / "g.mcap"), "/client/goal")
    assert [g["frame_id"] for g in goals] == ["base_link", "odom"]


def test_client_import_loads_no_recorder():
    # mcap is the [record] extra: importing the client, or a session without record=, never needs it.
    import subprocess
    import sys

    code = ("import sys, hydra_client, hydra_client.recording; "
            "assert 'mcap' not in sys.modules, 'mcap imported'; print('ok')")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr


def test_server_loss_logs_link_events(model, tmp_path):
    srv = ServerThread(model)
    client = HydraClient(srv.address, timeout=TIMEOUT)
    session = client.drive(goal_xy=(3.0, 0.0), goal_frame="odom", iterations=1, candidates=4,
                           record=tmp_path / "loss.mcap", backoff_initial=0.05, backoff_max=0.1,
                           deadman=Deadman(max_decel_v=10.0, max_decel_w=40.0, link_timeout=0.3))
    try:
        drive(session, 0.3)
        srv.stop()  # the server dies mid-drive: the deadman ramps the robot down
        _, commands, _ = drive(session, 1.0, min_plans=0)
    finally:
        session.close()
        client.close()
        srv.stop()
    assert commands[-1] == (0.0, 0.0)
    msgs = read(tmp_path / "loss.mcap")
    events = [e["event"] for e in by_topic(msgs, "/client/events")]
    assert events[0] == "connected" and {"deadman_stop", "stream_ended", "reconnect"} <= set(events)
    assert by_topic(msgs, "/client/command")[-1]["source"] == "deadman"


def test_a_non_finite_reading_is_written_as_standard_json(tmp_path):
    """A NaN or infinite number (a robot's reading, a command) is null in the file: Foxglove and
    every strict JSON reader refuse the NaN and Infinity literals."""
    rec = recording_mod.SessionRecorder(tmp_path / "nan.mcap")
    rec.on_command(float("nan"), (float("inf"), 0.5), "policy", True)
    rec.on_event("note", "finite")
    rec.close()

    def refuse(constant):
        raise AssertionError(f"non-standard JSON {constant}")

    msgs = {ch.topic: json.loads(m.data, parse_constant=refuse) for _, ch, m in read(tmp_path / "nan.mcap")}
    assert msgs["/client/command"] == {"now": None, "v": None, "w": 0.5, "source": "policy", "link_ok": True}
    assert msgs["/client/events"] == {"event": "note", "detail": "finite"}
