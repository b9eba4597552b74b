"""``hydra-replay``: recorded plans planned again; the recording's own checkpoint reproduces them,
another one diverges, and bad input is a clear exit 2.

The recording comes from a real server (tiny random-weight model, ``preset:tiny``) answering real
HydraClient calls: seeded, unseeded and deadline-cut DLP plans, a path follower, CEM, and a seeded
Drive session (whose generator moves on from plan to plan).
"""

import base64
import json
import os
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("foxglove", reason="recording needs foxglove-sdk (the [server] extra)")
from mcap.reader import make_reader  # noqa: E402
from mcap.writer import Writer  # noqa: E402

from hydra_client import HydraClient, observation  # noqa: E402
from hydra_server.model.loading import load_model  # noqa: E402
from hydra_server.serving.recording import replay  # noqa: E402
from hydra_server.serving.recording import plan_input  # noqa: E402
from hydra_server.serving.recording.recorder import CHANNELS  # noqa: E402
from hydra_server.serving.wire import WireError  # noqa: E402
from hydra_server.testing.server_thread import ServerThread  # noqa: E402

TIMEOUT = 20.0
ROOT = Path(__file__).resolve().parents[1]


def history(n=3, seed=0):
    rng = np.random.default_rng(seed)
    t = time.monotonic()
    return [observation(t - (n - 1 - i) * 0.25, rng.integers(0, 255, (16, 16, 3), dtype=np.uint8),
                        (0.1 * i, 0.05 * i, 0.1 * i), (0.4, 0.0)) for i in range(n)]


def drive(client, plans=2):
    session = client.drive(goal_xy=(3.0, 0.0), goal_frame="odom", iterations=2, candidates=4, seed=7)
    rng = np.random.default_rng(0)
    try:
        end, i = time.monotonic() + TIMEOUT, 0
        while session.stats().plans_accepted < plans and time.monotonic() < end:
            session.send_observation(observation(time.monotonic(), rng.integers(0, 255, (16, 16, 3), dtype=np.uint8),
                                                 (0.1 * i, 0.0, 0.0), (0.3, 0.0)))
            i += 1
            time.sleep(0.25)
    finally:
        session.close()


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    """(the .mcap file, how many plans it holds)."""
    d = tmp_path_factory.mktemp("rec")
    srv = ServerThread(load_model("preset:tiny", "cpu").model, record_dir=str(d))
    client = HydraClient(srv.address, timeout=TIMEOUT, robot_id="rp")
    try:
        for i in range(2):
            client.plan(history(seed=i), goal_xy=(2.0, 0.5), iterations=2, candidates=4, seed=i + 1)
        client.plan(history(seed=5), goal_xy=(1.0, -0.5), iterations=2, candidates=4)  # unseeded
        cut = client.plan(history(seed=6), goal_xy=(1.5, 0.0), iterations=3, candidates=4, budget_ms=1, seed=3)
        assert cut.iterations_done < cut.iterations_requested
        client.follow_path(history(), path=[(0.5, 0.0), (1.0, 0.2)], mode="cfg", candidates=4)
        client.plan(history(seed=2), goal_xy=(1.0, 0.3), planner="cem", iterations=2, candidates=6, seed=4)
        drive(client)
    finally:
        client.close()
        srv.stop(grace=1.0)
    (f,) = d.glob("hydra-*.mcap")
    return f, srv.server.recorder.written


def run(*argv) -> int:
    return replay.main([str(a) for a in argv])


def test_same_checkpoint_reproduces_every_plan(recording, tmp_path, capsys):
    f, n = recording
    out = tmp_path / "same.json"
    assert run(f, "--checkpoint", "preset:tiny", "--json", out, "--per-plan") == 0
    doc = json.loads(out.read_text())
    assert doc["summary"]["plans"] == len(doc["plans"]) == n >= 8
    assert {r["rpc"] for r in doc["plans"]} == {"Plan", "FollowPath", "Drive"}
    for r in doc["plans"]:
        assert r["end_distance_m"] < 1e-5 and r["mean_pose_distance_m"] < 1e-5, r
        assert r["first_action_dv"] < 1e-5 and r["first_action_dw"] < 1e-5, r
        rec, rep = r["recorded"], r["replayed"]
        assert rep["iterations_done"] == rec["iterations_done"]  # the cut one too: to what it finished
        assert set(rec["cost"]) == set(rep["cost"])
        assert all(abs(rep["cost"][k] - v) < 1e-4 for k, v in rec["cost"].items()), r
        assert rec["plan_ms"] > 0 and rep["plan_ms"] > 0
    table = capsys.readouterr().out
    assert "| end-point distance (m) | 0.000 |" in table and f"| {n - 1} |" in table


@pytest.fixture(scope="module")
def other_checkpoint(tmp_path_factory):
    import torch

    from hydra_server.model.checkpoint import save_checkpoint
    from hydra_server.model.config import get_preset
    from hydra_server.model.hydra import HydraModel

    torch.manual_seed(1)
    return save_checkpoint(HydraModel(get_preset("tiny")).eval(), tmp_path_factory.mktemp("ck") / "other.safetensors")


def test_another_checkpoint_diverges_and_writes_a_comparison_mcap(recording, other_checkpoint, tmp_path, capsys):
    f, n = recording
    out, mcap = tmp_path / "other.json", tmp_path / "replayed.mcap"
    assert run(f, "--checkpoint", other_checkpoint, "--json", out, "--out-mcap", mcap) == 0
    doc = json.loads(out.read_text())
    assert doc["checkpoint"] == "other.safetensors" and "/" not in json.dumps(doc["recording"])
    s = doc["summary"]
    assert s["end_distance_m"]["median"] > 0 and s["end_distance_m"]["max"] >= s["end_distance_m"]["p90"]
    for key in ("mean_pose_distance_m", "first_action_dv", "first_action_dw"):
        assert set(s[key]) == {"median", "p90", "max"}
    assert {"total", "geo", "prior", "ent", "vq"} <= set(s["cost"])
    assert set(s["cost"]["total"]) == {"recorded_median", "replayed_median", "abs_diff_median", "abs_diff_max"}
    assert s["plan_ms"]["recorded"]["median"] > 0 and s["plan_ms"]["replayed"]["median"] > 0
    table = capsys.readouterr().out
    for label in ("end-point distance (m)", "first action abs dw (rad/s)", "| total |", "| recorded |", "| replayed |"):
        assert label in table
    # The comparison file: every channel under /replay, one message per plan, at the recorded log times.
    with open(mcap, "rb") as fh:
        msgs = list(make_reader(fh).iter_messages())
    with open(f, "rb") as fh:
        recorded_frames = sum(1 for _ in make_reader(fh).iter_messages(topics=["/hydra/frame"]))
    assert Counter(ch.topic for _, ch, _ in msgs) == {**{"/replay" + c: n for c in CHANNELS},
                                                      "/replay/hydra/frame": recorded_frames}
    with open(f, "rb") as fh:
        recorded_times = {m.log_time for _, ch, m in make_reader(fh).iter_messages(topics=["/hydra/plan_input"])}
    assert {m.log_time for _, _, m in msgs} == recorded_times
    # ... and itself replayable: the same checkpoint reproduces what it holds.
    again = tmp_path / "again.json"
    assert run(mcap, "--checkpoint", other_checkpoint, "--json", again) == 0
    assert json.loads(again.read_text())["summary"]["end_distance_m"]["max"] < 1e-5


def test_plans_batched_across_robots_replay_alone(tmp_path):
    """Batched plans (one model pass for several robots) are recorded with their own draws: alone,
    replay gives the same plans (batched and alone agree to float rounding, tests/test_batching.py)."""
    from concurrent.futures import ThreadPoolExecutor

    srv = ServerThread(load_model("preset:tiny", "cpu").model, record_dir=str(tmp_path / "rec"),
                       batch_max_robots=4, batch_window_ms=300)
    clients = [HydraClient(srv.address, timeout=TIMEOUT, robot_id=f"b{r}") for r in range(3)]
    try:
        with ThreadPoolExecutor(3) as pool:  # the middle one unseeded: the server seeds it while recording
            list(pool.map(lambda r: clients[r].plan(history(seed=10 + r), goal_xy=(1.5, r - 1.0), iterations=2,
                                                    candidates=4, seed=None if r == 1 else r + 1), range(3)))
        reg = srv.server.metrics.registry
        assert reg.get_sample_value("hydra_batch_robots_sum") > reg.get_sample_value("hydra_batch_robots_count")
    finally:
        for c in clients:
            c.close()
        srv.stop(grace=1.0)
    out = tmp_path / "b.json"
    assert run(*sorted((tmp_path / "rec").glob("*.mcap")), "--checkpoint", "preset:tiny", "--json", out) == 0
    doc = json.loads(out.read_text())
    assert len(doc["plans"]) == 3 and doc["summary"]["end_distance_m"]["max"] < 1e-4


def test_a_recording_cut_short_replays_up_to_the_cut(recording, tmp_path):
    f, n = recording
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(f.read_bytes()[:int(f.stat().st_size * 0.6)])  # the server died mid-file: no footer
    out = tmp_path / "cut.json"
    assert run(cut, "--checkpoint", "preset:tiny", "--json", out) == 0
    doc = json.loads(out.read_text())
    assert doc["cut_short"] == ["cut.mcap"] and 1 <= len(doc["plans"]) < n
    assert doc["summary"]["end_distance_m"]["max"] < 1e-5


def test_planner_overrides(recording, tmp_path):
    f, n = recording
    out = tmp_path / "o.json"
    assert run(f, "--checkpoint", "preset:tiny", "--planner", "dlp", "--iterations", "1", "--candidates", "3",
               "--weight", "prior=0.5", "--seed", "11", "--limit", "3", "--json", out) == 0
    doc = json.loads(out.read_text())
    assert doc["overrides"] == {"planner": "dlp", "iterations": 1, "candidates": 3, "weights": {"prior": 0.5},
                                "seed": 11}
    assert len(doc["plans"]) == 3
    assert all(r["replayed"]["planner"] == "dlp" and r["replayed"]["iterations_requested"] == 1 for r in doc["plans"])


def stats_only_mcap(path):
    with open(path, "wb") as fh:
        w = Writer(fh)
        w.start()
        schema = w.register_schema("hydra.PlanStats", "jsonschema", b"{}")
        ch = w.register_channel("/hydra/plan_stats", "json", schema)
        w.add_message(ch, log_time=1, data=b"{}", publish_time=1)
        w.finish()
    return path


def corrupt_input(recording, path, edit, topics=("/hydra/plan_input", "/hydra/plan_stats", "/hydra/frame"),
                  frame_edit=None):
    """A copy of the recording (``topics`` only) whose first plan input is ``edit``-ed (and first
    frame ``frame_edit``-ed)."""
    f, _ = recording
    with open(f, "rb") as src, open(path, "wb") as dst:
        reader = make_reader(src)
        w = Writer(dst)
        w.start()
        ids, first = {}, True
        for sch, ch, msg in reader.iter_messages(topics=list(topics), log_time_order=False):
            if ch.topic not in ids:
                ids[ch.topic] = w.register_channel(ch.topic, ch.message_encoding,
                                                   w.register_schema(sch.name, sch.encoding, sch.data))
            data = msg.data
            if ch.topic == "/hydra/plan_input" and first:
                d = json.loads(data)
                edit(d)
                data, first = json.dumps(d).encode(), False
            elif ch.topic == "/hydra/frame" and frame_edit is not None:
                d = json.loads(data)
                frame_edit(d)
                data, frame_edit = json.dumps(d).encode(), None
            w.add_message(ids[ch.topic], log_time=msg.log_time, data=data, publish_time=msg.publish_time)
        w.finish()
    return path


def _jpeg_frame(d):  # inline, as recordings from before frames were stored once per file
    d["history"][0].pop("frame")
    d["history"][0]["image"] = base64.b64encode(b"\xff\xd8\xff" + b"0" * 20).decode()


def recorded_frames(path, topic="/hydra/frame"):
    """digest -> the frame message (JSON) of each frame in ``path``, in file order."""
    with open(path, "rb") as fh:
        return {d["digest"]: d for d in (json.loads(m.data) for _, _, m in
                                         make_reader(fh).iter_messages(topics=[topic], log_time_order=False))}


def _other_pixels(recording):
    frames = list(recorded_frames(recording[0]).values())
    return lambda d: d.update(image=frames[-1]["image"])


@pytest.mark.parametrize("case, expected", [
    ("missing", "no such file: expected an .mcap recording"),
    ("not_mcap", "not an MCAP file"),
    ("no_inputs", "no /hydra/plan_input channel"),
    ("image_size", "frames are 16x16 px but the checkpoint takes 64x64 (image_size)"),
    ("bad_pose", "history[1].pose[0]: expected a finite number"),
    ("jpeg_frame", "history[0].image: expected a PNG image (lossless)"),
    ("no_frames", "plan at log time"),
    ("bad_digest", "history[0].frame: expected a frame digest (32 lowercase hex digits)"),
    ("other_frame", "history[0].frame: frame 0123456789abcdef0123456789abcdef is missing: expected a "
                    "/hydra/frame message with this digest earlier in the same file"),
    ("tampered_frame", "history[0].frame: frame "),
    ("bad_frame_message", "frame at log time"),
    ("out_exists", "the file exists: expected a new file"),
    ("bad_iterations", "iterations=0 is invalid: expected an integer >= 1"),
])
def test_bad_input_is_a_clear_exit_2(case, expected, recording, tmp_path, capsys):
    f, _ = recording
    args = [f, "--checkpoint", "preset:tiny"]
    if case == "missing":
        args[0] = tmp_path / "nope.mcap"
    elif case == "not_mcap":
        args[0] = tmp_path / "x.mcap"
        args[0].write_text("not a recording")
    elif case == "no_inputs":
        args[0] = stats_only_mcap(tmp_path / "old.mcap")
    elif case == "image_size":
        args[2] = "preset:small"
    elif case == "bad_pose":
        args[0] = corrupt_input(recording, tmp_path / "c.mcap", lambda d: d["history"][1].update(pose=[float("nan"), 0, 0]))
    elif case == "jpeg_frame":
        args[0] = corrupt_input(recording, tmp_path / "c.mcap", _jpeg_frame)
    elif case == "no_frames":  # a frame the plan references is not in the file
        args[0] = corrupt_input(recording, tmp_path / "c.mcap", lambda d: None,
                                topics=("/hydra/plan_input", "/hydra/plan_stats"))
    elif case == "bad_digest":
        args[0] = corrupt_input(recording, tmp_path / "c.mcap", lambda d: d["history"][0].update(frame="abc"))
    elif case == "other_frame":
        args[0] = corrupt_input(recording, tmp_path / "c.mcap",
                                lambda d: d["history"][0].update(frame="0123456789abcdef" * 2))
    elif case == "tampered_frame":  # the first frame's pixels are another frame's
        args[0] = corrupt_input(recording, tmp_path / "c.mcap", lambda d: None, frame_edit=_other_pixels(recording))
    elif case == "bad_frame_message":
        args[0] = corrupt_input(recording, tmp_path / "c.mcap", lambda d: None,
                                frame_edit=lambda d: d.update(shape=[3, 16]))
    elif case == "out_exists":
        (tmp_path / "o.mcap").write_bytes(b"keep")
        args += ["--out-mcap", tmp_path / "o.mcap"]
    elif case == "bad_iterations":
        args += ["--iterations", "0"]
    assert run(*args) == 2
    err = capsys.readouterr().err
    assert err.startswith("hydra-replay: error: ") and expected in err and "Traceback" not in err, err
    if case == "no_frames":  # names the plan and the digest
        assert "/hydra/plan_input: history[0].frame: frame " in err and " is missing" in err, err
    if case == "tampered_frame":
        assert "do not hash to the digest" in err, err
    if case == "bad_frame_message":
        assert "/hydra/frame: shape: expected [3, S, S]" in err, err
    if case == "out_exists":
        assert (tmp_path / "o.mcap").read_bytes() == b"keep"


def test_console_entry_point(tmp_path):
    assert 'hydra-replay = "hydra_server.serving.recording.replay:cli"' in (ROOT / "pyproject.toml").read_text()
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    p = subprocess.run([sys.executable, "-m", "hydra_server.serving.recording.replay", str(tmp_path / "none.mcap"),
                        "--checkpoint", "demo"], capture_output=True, text=True, env=env, timeout=60)
    assert p.returncode == 2 and "no such file" in p.stderr and "Traceback" not in p.stderr


@pytest.mark.parametrize("edit, field", [
    (lambda d: d.update(history=[]), "history"),
    (lambda d: d.update(generator_state=base64.b64encode(b"x" * 10).decode()), "generator_state"),
    (lambda d: d.update(planner="rrt"), "planner"),
    (lambda d: d["options"].update(iterations=10_000), "options.iterations"),
    (lambda d: d["goal"].update(frame="odom"), "goal.frame"),
    (lambda d: d["history"][0].update(action=[1.0]), "history[0].action"),
    (lambda d: d["history"][1].update(stamp=d["history"][0]["stamp"]), "history[1].stamp"),
])
def test_plan_input_decode_names_the_bad_field(recording, edit, field):
    f, _ = recording
    with open(f, "rb") as fh:
        _, _, msg = next(make_reader(fh).iter_messages(topics=["/hydra/plan_input"]))
    frames = {d: base64.b64decode(m["image"]) for d, m in recorded_frames(f).items()}
    good = json.loads(msg.data)
    plan_input.decode(good, frames)  # the recorded one decodes
    bad = json.loads(msg.data)
    edit(bad)
    with pytest.raises(WireError) as e:
        plan_input.decode(bad, frames)
    assert e.value.field == field


def inline_frames(recording, path):
    """The recording as written before frames were stored once per file: each plan input carries
    its frames inline (PNG base64 ``image``), no /hydra/frame channel."""
    frames = {d: m["image"] for d, m in recorded_frames(recording[0]).items()}

    def inline(d):
        for h in d["history"]:
            h["image"] = frames[h.pop("frame")] if h.get("frame") else None
        g = d["goal"].pop("image_frame", None)
        d["goal"]["image"] = frames[g] if g else None

    f, _ = recording
    with open(f, "rb") as src, open(path, "wb") as dst:
        w = Writer(dst)
        w.start()
        ids = {}
        for sch, ch, msg in make_reader(src).iter_messages(topics=["/hydra/plan_input", "/hydra/plan_stats"],
                                                           log_time_order=False):
            if ch.topic not in ids:
                ids[ch.topic] = w.register_channel(ch.topic, ch.message_encoding,
                                                   w.register_schema(sch.name, sch.encoding, sch.data))
            data = msg.data
            if ch.topic == "/hydra/plan_input":
                d = json.loads(data)
                inline(d)
                data = json.dumps(d).encode()
            w.add_message(ids[ch.topic], log_time=msg.log_time, data=data, publish_time=msg.publish_time)
        w.finish()
    return path


def test_recordings_with_inline_frames_still_replay(recording, tmp_path):
    f, n = recording
    old, out = inline_frames(recording, tmp_path / "inline.mcap"), tmp_path / "inline.json"
    assert run(old, "--checkpoint", "preset:tiny", "--json", out) == 0
    doc = json.loads(out.read_text())
    assert len(doc["plans"]) == n and doc["summary"]["end_distance_m"]["max"] < 1e-5


def sliding_plans(client, n_plans, k=3, seed=0):
    """Plan calls over a sliding window of one stream (what a Drive session's plans see): plan i
    on frames i..i+k-1. Returns how many distinct frames they saw."""
    rng = np.random.default_rng(seed)
    t0 = time.monotonic() - 0.25 * (n_plans + k)
    stream = [observation(t0 + 0.25 * j, rng.integers(0, 255, (16, 16, 3), dtype=np.uint8), (0.1 * j, 0.0, 0.0),
                          (0.3, 0.0)) for j in range(n_plans + k - 1)]
    for i in range(n_plans):
        client.plan(stream[i:i + k], goal_xy=(2.0, 0.0), iterations=2, candidates=4, seed=i + 1)
    return len(stream)


def test_sliding_window_frames_stored_once_and_replayed(tmp_path):
    d = tmp_path / "rec"
    srv = ServerThread(load_model("preset:tiny", "cpu").model, record_dir=str(d))
    client = HydraClient(srv.address, timeout=TIMEOUT, robot_id="sw")
    try:
        distinct = sliding_plans(client, 12)
    finally:
        client.close()
        srv.stop(grace=1.0)
    (f,) = d.glob("hydra-*.mcap")
    with open(f, "rb") as fh:
        counts = Counter(ch.topic for _, ch, _ in make_reader(fh).iter_messages())
    assert counts["/hydra/plan_input"] == 12 and counts["/hydra/frame"] == distinct == 14  # not 12 x 3
    out = tmp_path / "sw.json"
    assert run(f, "--checkpoint", "preset:tiny", "--json", out) == 0
    doc = json.loads(out.read_text())
    assert len(doc["plans"]) == 12 and doc["summary"]["end_distance_m"]["max"] < 1e-5


def test_a_rotated_file_replays_on_its_own(tmp_path):
    """Past the size cap the next file writes again the frames its plans need: the last file alone
    replays every plan it holds."""
    d = tmp_path / "rec"
    srv = ServerThread(load_model("preset:tiny", "cpu").model, record_dir=str(d), record_max_mb=0.012,
                       record_max_files=20)
    client = HydraClient(srv.address, timeout=TIMEOUT, robot_id="rot")
    try:
        sliding_plans(client, 10)
    finally:
        client.close()
        srv.stop(grace=1.0)
    files = sorted(d.glob("hydra-*.mcap"), key=lambda p: int(p.stem.rsplit("-", 1)[1]))
    assert len(files) >= 2
    with open(files[-1], "rb") as fh:
        held = sum(1 for _ in make_reader(fh).iter_messages(topics=["/hydra/plan_input"]))
    out = tmp_path / "last.json"
    assert held >= 1 and run(files[-1], "--checkpoint", "preset:tiny", "--json", out) == 0
    doc = json.loads(out.read_text())
    assert len(doc["plans"]) == held and doc["summary"]["end_distance_m"]["max"] < 1e-5
    # ... and all of them together, each file on its own table of frames.
    assert run(*files, "--checkpoint", "preset:tiny", "--json", out) == 0
    assert len(json.loads(out.read_text())["plans"]) == 10
