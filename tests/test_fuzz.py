"""Hostile-input fuzzing of every hydra.v1 RPC against a real hydra-server (tiny model, in-process).

Property-based (hypothesis, derandomized: CI runs the same cases every time). For Plan,
FollowPath, Imagine (server streaming), Drive (bidi streaming) and GetModelInfo:

- structured requests: a random *valid* base request with 0..4 hostile mutations on top (wrong
  history lengths, non-increasing stamps, NaN/inf/huge values in every float field, huge or empty
  repeated fields, huge counts, corrupt/forged/odd JPEG, PNG and raw images, unknown enum values,
  odd strings, unknown fields), so mutations reach deep into validation and planning;
- sweeps (deterministic, no luck involved): every float, count, enum, image and string field of
  each request, one hostile value at a time, on a valid base request;
- raw bytes as the serialized message, through generic identity-serializer calls: random bytes,
  corrupted serializations of valid requests, other messages' bytes, hand-crafted wire-format
  edge cases (bad tags, overlong varints, deep groups, invalid UTF-8).

Every case must end within its deadline with OK and a well-formed, non-empty reply (finite
actions, poses and frames, no NaN cost terms), or with a status in ALLOWED (an INVALID_ARGUMENT
naming a field as ``"field: message"``); INTERNAL, UNKNOWN, UNIMPLEMENTED, ... are server bugs.
Violations are collected rather than raised at once (grouped by RPC, status and server-side
exception; each group keeps a repro: its first sweep case, else the smallest request seen; and
the server's traceback), and each test fails listing every group it hit, so one bug does not hide
the next. After every batch the server must still answer a valid Plan and report SERVING; the
last test checks the process RSS growth over the whole fuzz and prints the number of cases per
RPC and per status (shown even without ``-s``).

Runs 3055 fuzz cases (Plan 905, FollowPath 751, Imagine 613, Drive 666, GetModelInfo 120) in about
50 s on 2 busy CPU cores. HYDRA_FUZZ_SCALE=10 multiplies the random examples for a deeper local run.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import ctypes
import gc
import logging
import math
import os
import re
import struct
import threading
import time
from dataclasses import dataclass

import numpy as np
import pytest

pytest.importorskip("torch", reason="the server needs torch (the [server] extra)")

import cv2
import grpc
import torch
from google.protobuf import text_format
from google.protobuf.message import DecodeError, Message
from grpc_health.v1 import health_pb2, health_pb2_grpc
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st

from hydra_client._proto import hydra_pb2 as pb
from hydra_client._proto import hydra_pb2_grpc as pbg
from hydra_server.model.config import get_preset
from hydra_server.model.hydra import HydraModel
from hydra_server.serving.server import create_server

CONFIG = get_preset("tiny")
K, H, S = CONFIG.context_length, CONFIG.horizon, CONFIG.image_size
DEADLINE_S = 10.0  # every fuzz call's gRPC deadline
HANG_SLACK_S = 5.0  # a call still open this long past its deadline is a hang
MAX_MESSAGE_MB = 4  # the fixture server's message limit: bigger requests must be RESOURCE_EXHAUSTED
RSS_GROWTH_LIMIT_MIB = 200
SCALE = float(os.environ.get("HYDRA_FUZZ_SCALE", "1"))

ALLOWED = {grpc.StatusCode.INVALID_ARGUMENT, grpc.StatusCode.RESOURCE_EXHAUSTED, grpc.StatusCode.OUT_OF_RANGE,
           grpc.StatusCode.FAILED_PRECONDITION, grpc.StatusCode.DEADLINE_EXCEEDED}
# "history[2].image.encoded: ...", "options.weights: ...", "request: ...": a field path, a colon, text.
FIELD_MESSAGE = re.compile(r"[a-z_][a-z0-9_]*(\[\d+\])?(\.[a-z_][a-z0-9_]*(\[\d+\])?)*: \S")
PLANNER_NAMES = {"dlp", "cem", "mppi", "cfg", "sampling"}
SERVICE = "/hydra.v1.HydraPlanner/"

COUNTS: collections.Counter = collections.Counter()  # (rpc, "structured" | "bytes") -> cases run
STATUSES: collections.Counter = collections.Counter()  # (rpc, status name) -> cases
VIOLATIONS: dict[tuple, dict] = {}  # (rpc, code, signature) -> {"count", "size", "request", "details", "log"}
RSS: dict[str, int] = {}


def fuzz_settings(examples: int):
    return settings(max_examples=max(1, int(examples * SCALE)), deadline=None, derandomize=True, database=None,
                    phases=(Phase.explicit, Phase.generate), suppress_health_check=list(HealthCheck),
                    print_blob=False)


def rss_bytes() -> int:
    """This process's resident set (the server runs in it), after a garbage collection and after
    glibc has returned its freed heap pages: growth then means memory still held, not allocator
    caching of the last big decode."""
    gc.collect()
    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024
    raise RuntimeError("no VmRSS in /proc/self/status")


# --- the server ------------------------------------------------------------------------------------
class LogTap(logging.Handler):
    """Keeps the server's ERROR records (with tracebacks), to attach them to violations."""

    def __init__(self):
        super().__init__(logging.ERROR)
        self.records: collections.deque[tuple[int, str]] = collections.deque(maxlen=200)
        self.seq = 0
        self.setFormatter(logging.Formatter("%(name)s: %(message)s"))

    def emit(self, record):
        with contextlib.suppress(Exception):
            self.seq += 1
            self.records.append((self.seq, self.format(record)))

    def find(self, details: str, since: int) -> str:
        """The server's record for a failed call: by its request id, else the newest since ``since``."""
        m = re.search(r"request id ([0-9a-f]{12})", details or "")
        for seq, text in reversed(self.records):
            if (m and m.group(1) in text) or (not m and seq > since):
                return text
        return ""


class Served:
    """A HydraServer on its own event loop thread (as in production), plus a client channel."""

    def __init__(self):
        torch.manual_seed(0)
        self.model = HydraModel(CONFIG).eval()
        self.loop = asyncio.new_event_loop()
        self.thread = threading.Thread(target=self.loop.run_forever, daemon=True, name="fuzz-server-loop")
        self.thread.start()
        self.server, self.port = asyncio.run_coroutine_threadsafe(
            create_server(self.model, max_message_mb=MAX_MESSAGE_MB, reflection=False), self.loop).result(60)
        self.channel = grpc.insecure_channel(f"127.0.0.1:{self.port}",
                                             options=[("grpc.max_receive_message_length", 64 << 20),
                                                      ("grpc.max_send_message_length", 64 << 20)])
        self.stub = pbg.HydraPlannerStub(self.channel)

    def raw(self, method: str):
        """An identity-serializer call object for ``method`` (bytes in, bytes out)."""
        kind = {"Imagine": "unary_stream", "Drive": "stream_stream"}.get(method, "unary_unary")
        return getattr(self.channel, kind)(SERVICE + method, request_serializer=None, response_deserializer=None)

    def close(self):
        self.channel.close()
        with contextlib.suppress(Exception):
            asyncio.run_coroutine_threadsafe(self.server.stop(grace=0.5), self.loop).result(30)
        self.loop.call_soon_threadsafe(self.loop.stop)
        self.thread.join(10)


@pytest.fixture(scope="module")
def tap():
    handler = LogTap()
    loggers = [logging.getLogger("hydra_server"), logging.getLogger("grpc")]
    for lg in loggers:
        lg.addHandler(handler)
    yield handler
    for lg in loggers:
        lg.removeHandler(handler)


@pytest.fixture(scope="module")
def srv(tap):
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # 2 shared CI cores: intra-op threads only contend
    s = Served()
    try:
        yield s
    finally:
        s.close()
        torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def warm(srv, tap):
    """A warm-up batch through every RPC and code path the fuzz reaches (decoders, each planner,
    follow mode, image format), then the baseline RSS."""
    for planner in (0, 1, 2, 3):
        run_case(srv, tap, "Plan", base_plan(options=pb.PlanOptions(planner=planner, iterations=2, candidates=4)))
    for mode in (1, 2):
        run_case(srv, tap, "FollowPath", pb.FollowPathRequest(history=base_history(), path=[pb.Point2D(x=1.0)],
                                                              mode=mode, options=pb.PlanOptions(candidates=4)))
    for fmt in (1, 2, 3):
        run_case(srv, tap, "Imagine", pb.ImagineRequest(history=base_history(), actions=[pb.Velocity(v=0.3)] * 2,
                                                        nfe=2, format=fmt))
    run_case(srv, tap, "Drive", base_drive())
    run_case(srv, tap, "GetModelInfo", pb.GetModelInfoRequest())
    big = [pb.Image(encoded=b"\xff"), pb.Image(encoded=CORPUS_ENCODED[0][:20]),
           pb.Image(encoded=CORPUS_ENCODED[15]),  # 4096 x 4096: the largest decode the server allows
           pb.Image(raw=pb.RawImage(height=1024, width=1024, rgb=bytes(1024 * 1024 * 3)))]
    for image in big:
        for _ in range(2):
            run_case(srv, tap, "Plan", base_plan(hist=[pb.Observation(stamp=1.0, image=image)]))
            run_case(srv, tap, "Drive", [pb.DriveRequest(goal=pb.Goal(pose=pb.Pose2D(x=1.0))),
                                         pb.DriveRequest(observation=pb.Observation(stamp=1.0, image=image))])
    run_case(srv, tap, "Plan", pb.PlanRequest(robot_id="x" * (5 << 20)))  # over the message limit
    run_case(srv, tap, "Imagine", pb.ImagineRequest(history=base_history(), actions=[pb.Velocity(v=0.3)] * 64))
    for method in ("Plan", "FollowPath", "Imagine", "Drive", "GetModelInfo"):
        run_raw(srv, tap, method, [b"\x00"])
    COUNTS.clear()  # the warm-up is not part of the fuzz count
    STATUSES.clear()
    VIOLATIONS.clear()  # ... but what it found is found again below
    gc.collect()
    RSS["baseline"] = rss_bytes()
    return srv


# --- checking one case -----------------------------------------------------------------------------
def floats(arr: pb.FloatArray, shape_tail: tuple[int, ...]) -> np.ndarray:
    shape = tuple(arr.shape)
    assert len(shape) == 1 + len(shape_tail) and shape[1:] == shape_tail, f"shape {shape}"
    assert len(arr.data) == 4 * math.prod(shape), f"{len(arr.data)} bytes for shape {shape}"
    return np.frombuffer(arr.data, dtype="<f4").reshape(shape)


def check_plan_response(r: pb.PlanResponse, *, stamp: float | None = None, horizon: int = 0) -> None:
    actions = floats(r.actions, (2,))
    h = actions.shape[0]
    assert 1 <= h <= H, f"horizon {h}"
    if horizon:
        assert h == horizon, f"{h} steps, {horizon} requested"
    poses = floats(r.poses, (3,))
    assert poses.shape[0] == h
    assert np.isfinite(actions).all() and np.isfinite(poses).all(), "non-finite actions or poses"
    assert r.dt > 0 and math.isfinite(r.observation_stamp)
    if stamp is not None:
        assert r.observation_stamp == stamp, f"observation_stamp {r.observation_stamp}, newest {stamp}"
    assert r.valid_until == pytest.approx(r.observation_stamp + h * r.dt, rel=1e-9, abs=1e-9)
    assert r.planner in PLANNER_NAMES and r.request_id
    assert len(r.pose_codes) == h and len(r.action_codes) == h
    assert not any(math.isnan(v) for v in r.cost_terms.values()), f"NaN cost terms {dict(sorted(r.cost_terms.items()))}"
    assert 1 <= r.iterations_done <= max(1, r.iterations_requested)
    if r.HasField("candidate_costs"):
        m = floats(r.candidate_costs, ()).shape[0]
        assert m >= 1 and floats(r.candidate_poses, (h, 3)).shape[0] == m


def check_frames(frames: list, req: pb.ImagineRequest | None) -> None:
    assert frames, "an OK Imagine stream without frames"
    assert [f.step for f in frames] == list(range(1, len(frames) + 1)), "steps not 1..n"
    if req is not None:
        assert len(frames) == (req.steps or len(req.actions)), f"{len(frames)} frames"
    for f in frames:
        values = (f.stamp, f.pose.x, f.pose.y, f.pose.yaw, f.c_vq, f.c_ent)
        assert all(math.isfinite(v) for v in values), (
            f"non-finite frame {f.step}: stamp, pose x/y/yaw, c_vq, c_ent = {values}")
        kind = f.image.WhichOneof("data")
        if kind == "raw":
            assert (f.image.raw.height, f.image.raw.width, len(f.image.raw.rgb)) == (S, S, S * S * 3)
        else:
            assert kind == "encoded" and len(f.image.encoded) > 8, "no image"
        if req is not None:
            fmt = req.format
            assert (kind == "raw") == (fmt == pb.IMAGE_FORMAT_RAW)
            if fmt == pb.IMAGE_FORMAT_PNG:
                assert f.image.encoded.startswith(b"\x89PNG")
            elif fmt != pb.IMAGE_FORMAT_RAW:
                assert f.image.encoded.startswith(b"\xff\xd8")


def check_drive(responses: list, sent: int | None) -> None:
    last_stamp, last_received = -math.inf, 0
    for r in responses:
        check_plan_response(r.plan, horizon=0)
        assert r.plan.observation_stamp > last_stamp, "observation_stamp did not increase"
        assert r.observations_received >= last_received and r.observations_dropped <= r.observations_received
        if sent is not None:
            assert r.observations_received <= sent
        last_stamp, last_received = r.plan.observation_stamp, r.observations_received


def check_model_info(info: pb.ModelInfo) -> None:
    assert info.preset == CONFIG.name and info.proto_version == "hydra.v1"
    assert (info.context_length, info.horizon, info.image_size) == (K, H, S)
    assert info.trainable_parameters > 0 and list(info.planners)


def _summary(req) -> str:
    """A readable, bounded rendering of a request (image bytes abbreviated)."""
    if isinstance(req, list):
        return "[" + ", ".join(_summary(r) for r in req) + "]"
    if isinstance(req, (bytes, bytearray)):
        b = bytes(req)
        return f"bytes({len(b)}) {b[:160]!r}{'...' if len(b) > 160 else ''}"

    def fmt(msg, indent, as_one_line):
        if isinstance(msg, pb.Image):
            kind = msg.WhichOneof("data")
            if kind == "encoded":
                return f"encoded: <{len(msg.encoded)} bytes {msg.encoded[:12]!r}...>"
            if kind == "raw":
                return f"raw {{height: {msg.raw.height} width: {msg.raw.width} rgb: <{len(msg.raw.rgb)} bytes>}}"
        return None

    text = text_format.MessageToString(req, as_one_line=True, message_formatter=fmt)
    text = re.sub(r'"([^"\\]|\\.){80,}"', lambda m: m.group(0)[:40] + f'..." <{len(m.group(0))} chars>', text)
    return f"{type(req).__name__} {{{text[:1500]}{' ...' if len(text) > 1500 else ''}}}"


def _size(req) -> int:
    if isinstance(req, list):
        return sum(_size(r) for r in req)
    return len(req) if isinstance(req, (bytes, bytearray)) else req.ByteSize()


def _signature(details: str, log_text: str) -> str:
    """Groups violations by cause: the server exception's last line, else the details."""
    lines = [x for x in log_text.strip().splitlines() if x.strip()]
    key = lines[-1] if lines else (details or "")
    key = re.sub(r"[0-9a-f]{12}", "<id>", key)
    return re.sub(r"-?\d+(\.\d+)?(e[+-]?\d+)?", "N", key)[:200]


def record(rpc: str, problem: str, details: str, req, log_text: str = "", label: str | None = None) -> None:
    """Count a violation in its group; keep as the group's repro the first sweep case (``label``: the
    valid base and the one field changed), else the smallest request."""
    key = (rpc, problem, _signature(details, log_text))
    v = VIOLATIONS.setdefault(key, {"count": 0, "size": math.inf, "label": None})
    v["count"] += 1
    size = _size(req)
    if (label and not v["label"]) or (not v["label"] and not label and size < v["size"]):
        v.update(size=size, request=_summary(req), details=details, log=log_text, label=label)


def _outcome(tap, rpc: str, req, call, check, label: str | None = None) -> grpc.StatusCode:
    since = tap.seq
    t0 = time.monotonic()
    code, details, result = grpc.StatusCode.OK, "", None
    try:
        result = call()
    except grpc.RpcError as e:
        code, details = e.code(), e.details() or ""
    elapsed = time.monotonic() - t0
    STATUSES[(rpc, code.name)] += 1
    if elapsed > DEADLINE_S + HANG_SLACK_S:
        record(rpc, "HANG", f"the call took {elapsed:.1f} s with a {DEADLINE_S:.0f} s deadline", req, label=label)
    if code == grpc.StatusCode.OK:
        try:
            check(result)
        except Exception as e:  # noqa: BLE001 -- whatever is wrong with the reply is recorded
            first = (str(e).splitlines() or [""])[0]  # the message, not pytest's rewritten explanation
            record(rpc, "MALFORMED OK REPLY", f"{type(e).__name__}: {first}", req, label=label)
    elif code not in ALLOWED:
        record(rpc, code.name, details, req, tap.find(details, since), label=label)
    elif code == grpc.StatusCode.INVALID_ARGUMENT and not FIELD_MESSAGE.match(details):
        record(rpc, "INVALID_ARGUMENT WITHOUT A FIELD", details, req, label=label)
    return code


def run_case(srv, tap, rpc: str, req, label: str | None = None) -> grpc.StatusCode:
    """One structured case through the typed stub (``label``: a sweep case's description)."""
    COUNTS[(rpc, "structured")] += 1
    stub = srv.stub
    if rpc in ("Plan", "FollowPath"):
        newest = req.history[-1].stamp if len(req.history) else None
        return _outcome(tap, rpc, req, lambda: getattr(stub, rpc)(req, timeout=DEADLINE_S),
                        lambda r: check_plan_response(r, stamp=newest, horizon=req.options.horizon), label)
    if rpc == "Imagine":
        return _outcome(tap, rpc, req, lambda: list(stub.Imagine(req, timeout=DEADLINE_S)),
                        lambda frames: check_frames(frames, req), label)
    if rpc == "Drive":
        sent = sum(r.WhichOneof("update") == "observation" for r in req)
        return _outcome(tap, rpc, req, lambda: list(stub.Drive(iter(req), timeout=DEADLINE_S)),
                        lambda rs: check_drive(rs, sent), label)
    assert rpc == "GetModelInfo"
    return _outcome(tap, rpc, req, lambda: stub.GetModelInfo(req, timeout=DEADLINE_S), check_model_info,
                    label)


def run_raw(srv, tap, rpc: str, messages: list[bytes]) -> grpc.StatusCode:
    """One raw-bytes case: ``messages`` are sent as the serialized request(s) (Drive: the stream)."""
    COUNTS[(rpc, "bytes")] += 1
    call = srv.raw(rpc)
    if rpc in ("Plan", "FollowPath"):
        return _outcome(tap, rpc, messages[0], lambda: call(messages[0], timeout=DEADLINE_S),
                        lambda b: check_plan_response(pb.PlanResponse.FromString(b)))
    if rpc == "GetModelInfo":
        return _outcome(tap, rpc, messages[0], lambda: call(messages[0], timeout=DEADLINE_S),
                        lambda b: check_model_info(pb.ModelInfo.FromString(b)))
    if rpc == "Imagine":
        return _outcome(tap, rpc, messages[0], lambda: list(call(messages[0], timeout=DEADLINE_S)),
                        lambda bs: check_frames([pb.ImaginedFrame.FromString(b) for b in bs], None))
    assert rpc == "Drive"
    return _outcome(tap, rpc, messages, lambda: list(call(iter(messages), timeout=DEADLINE_S)),
                    lambda bs: check_drive([pb.DriveResponse.FromString(b) for b in bs], None))


def assert_still_serving(srv) -> None:
    r = srv.stub.Plan(base_plan(), timeout=DEADLINE_S)
    check_plan_response(r, stamp=base_history()[-1].stamp)
    health = health_pb2_grpc.HealthStub(srv.channel).Check(health_pb2.HealthCheckRequest(), timeout=DEADLINE_S)
    assert health.status == health_pb2.HealthCheckResponse.SERVING


def report(keys) -> str:
    """The violation groups ``keys``: each with its count, details, repro and server traceback."""
    out = []
    for key in sorted(keys):
        (rpc, problem, _sig), v = key, VIOLATIONS[key]
        repro = f"sweep case: {v['label']}\n    request: " if v["label"] else "smallest request: "
        out.append(f"--- {rpc}: {problem} x{v['count']}: {v['details']}\n    {repro}{v['request']}"
                   + (f"\n    server log:\n{v['log']}" if v.get("log") else ""))
    return "\n".join(out)


@contextlib.contextmanager
def batch(srv, *rpcs):
    """A batch of cases: afterwards the server still plans, and nothing violated the contract."""
    before = {k: v["count"] for k, v in VIOLATIONS.items()}
    try:
        yield
    finally:
        assert_still_serving(srv)
    hit = {k for k, v in VIOLATIONS.items() if v["count"] > before.get(k, 0)}
    n = sum(VIOLATIONS[k]["count"] - before.get(k, 0) for k in hit)
    assert not hit, f"{n} cases in {len(hit)} kind(s) of contract violation:\n{report(hit)}"


# --- images ----------------------------------------------------------------------------------------
def _enc(ext: str, img: np.ndarray, params=()) -> bytes:
    ok, buf = cv2.imencode(ext, img, list(params))
    assert ok
    return buf.tobytes()


def _noise(h, w, c=3, dtype=np.uint8, seed=0):
    hi = 65535 if dtype == np.uint16 else 255
    return np.random.default_rng(seed).integers(0, hi, (h, w, c) if c else (h, w), dtype=dtype)


# Well-formed files the server must accept (or refuse cleanly: aspect beyond 4:3, > 4096 px).
CORPUS_ENCODED = [
    _enc(".jpg", _noise(16, 16)), _enc(".jpg", _noise(16, 20)), _enc(".jpg", _noise(48, 64)),
    _enc(".jpg", _noise(1, 1)), _enc(".jpg", _noise(3, 4)), _enc(".jpg", _noise(4, 6)),
    _enc(".jpg", _noise(30, 40), (cv2.IMWRITE_JPEG_PROGRESSIVE, 1)), _enc(".jpg", _noise(16, 16, 0)),
    _enc(".jpg", _noise(16, 16), (cv2.IMWRITE_JPEG_QUALITY, 1)),
    _enc(".png", _noise(16, 16)), _enc(".png", _noise(12, 16, 4)), _enc(".png", _noise(16, 16, 3, np.uint16)),
    _enc(".png", _noise(16, 16, 0)), _enc(".png", _noise(1, 1)), _enc(".png", _noise(16, 64)),
    _enc(".png", np.zeros((4096, 4096, 3), np.uint8)),  # the largest accepted side, 48 MiB decoded
    _enc(".png", np.zeros((4096, 4097, 3), np.uint8)),  # a real file one pixel past the limit
]
SMALL_ENCODED = CORPUS_ENCODED[:3] + [CORPUS_ENCODED[9]]  # for valid bases: cheap to decode


def _forge_png(data: bytes, w: int, h: int) -> bytes:
    b = bytearray(data)
    b[16:24] = struct.pack(">II", w, h)  # IHDR width/height (the CRC is now wrong, too)
    return bytes(b)


def _forge_jpeg(data: bytes, w: int, h: int) -> bytes:
    b = bytearray(data)
    i = 2
    while i + 9 <= len(b):
        marker, (length,) = b[i + 1], struct.unpack(">H", b[i + 2:i + 4])
        if marker in (0xC0, 0xC1, 0xC2):
            b[i + 5:i + 9] = struct.pack(">HH", h, w)
            break
        i += 2 + length
    return bytes(b)


SIDES = [0, 1, 2, 15, 16, 17, 4095, 4096, 4097, 65535, 2**31 - 1, 2**32 - 1]


@st.composite
def forged_image(draw):
    w, h = draw(st.sampled_from(SIDES)), draw(st.sampled_from(SIDES))
    if draw(st.booleans()):
        return pb.Image(encoded=_forge_png(draw(st.sampled_from(CORPUS_ENCODED[9:12])), w, h))
    return pb.Image(encoded=_forge_jpeg(draw(st.sampled_from(CORPUS_ENCODED[:7])), min(w, 65535), min(h, 65535)))


@st.composite
def corrupted_image(draw):
    data = bytearray(draw(st.sampled_from(CORPUS_ENCODED[:15])))
    for _ in range(draw(st.integers(1, 3))):
        op = draw(st.sampled_from(["truncate", "flip", "insert", "delete", "zero_tail"]))
        i = draw(st.integers(0, max(0, len(data) - 1)))
        if op == "truncate":
            del data[i:]
        elif op == "flip" and data:
            data[i % len(data)] ^= draw(st.integers(1, 255))
        elif op == "insert":
            data[i:i] = draw(st.binary(min_size=1, max_size=32))
        elif op == "delete":
            del data[i:i + draw(st.integers(1, 64))]
        else:
            data[i:] = bytes(len(data) - i)
    return pb.Image(encoded=bytes(data))


@st.composite
def raw_image(draw):
    h = draw(st.one_of(st.sampled_from(SIDES), st.integers(0, 64)))
    w = draw(st.one_of(st.sampled_from(SIDES), st.integers(0, 64)))
    exact = h * w * 3
    n = draw(st.sampled_from([exact, exact, exact - 1, exact + 1, 0, 3, 768]))
    n = n if 0 <= n <= 8 << 20 else 768  # never build gigabytes here: the header alone is the attack
    return pb.Image(raw=pb.RawImage(height=h, width=w, rgb=bytes(n)))


IMAGES = st.one_of(
    st.sampled_from(CORPUS_ENCODED).map(lambda b: pb.Image(encoded=b)),
    forged_image(), corrupted_image(), raw_image(),
    st.sampled_from([
        pb.Image(),  # neither encoded nor raw
        pb.Image(encoded=b""), pb.Image(encoded=b"\xff\xd8\xff"), pb.Image(encoded=b"\x89PNG\r\n\x1a\n"),
        pb.Image(encoded=b"GIF89a" + bytes(20)), pb.Image(encoded=b"BM" + bytes(60)),
        pb.Image(raw=pb.RawImage(height=1024, width=1024, rgb=bytes(1024 * 1024 * 3))),  # valid, 3 MiB
        pb.Image(raw=pb.RawImage(height=1200, width=1200, rgb=bytes(1200 * 1200 * 3))),  # > the 4 MiB limit
    ]),
    st.tuples(st.sampled_from([b"\xff\xd8\xff", b"\x89PNG\r\n\x1a\n", b""]), st.binary(max_size=200)).map(
        lambda t: pb.Image(encoded=t[0] + t[1])),
)


# --- scalar values ---------------------------------------------------------------------------------
NAN_PAYLOAD = struct.unpack("<d", b"\x01\x00\x00\x00\x00\x00\xf0\x7f")[0]  # a signalling NaN
NASTY_FLOATS = [math.nan, -math.nan, NAN_PAYLOAD, math.inf, -math.inf, 1.7976931348623157e308,
                -1.7976931348623157e308, 3.4028234663852886e38, 3.5e38, 1e39, -1e39, 1e38, -1e30, 1e25, 1e18,
                2.0**53 + 1, 1000.0, 1000.0001, -1000.0001, 5e-324, -5e-324, 1e-300, -0.0, 0.0, -1.0, 1.0]
DOUBLES = st.one_of(st.sampled_from(NASTY_FLOATS), st.floats(), st.floats(-10, 10))
UINT32 = st.one_of(st.sampled_from([0, 1, 2, 3, 4, 5, 8, 63, 64, 65, 199, 200, 201, 511, 512, 513, 4096, 2**31 - 1,
                                    2**31, 2**32 - 1]), st.integers(0, 2**32 - 1))
UINT64 = st.one_of(st.sampled_from([0, 1, 2**31, 2**32, 2**63 - 1, 2**63, 2**64 - 1]), st.integers(0, 2**64 - 1))
ENUMS = st.one_of(st.sampled_from([0, 1, 2, 3, 4, 7, 99, -1, -(2**31), 2**31 - 1]), st.integers(-(2**31), 2**31 - 1))
TEXT = st.one_of(
    st.text(st.characters(codec="utf-8"), max_size=80),
    st.sampled_from(["", "\x00", "\u202e\u0000\U0010ffff\ufeff", "🤖" * 1000, "r" * 100_000, "x" * (5 << 20),
                     "../../etc/passwd", "%s%n{0}", "robot\nid\r\n"]),
)
BOOLS = st.booleans()


# --- structured requests: a valid base plus mutations ------------------------------------------------
def base_observation(t: float, i: int = 0, image=True, pose=True, action=True) -> pb.Observation:
    o = pb.Observation(stamp=t)
    if image:
        o.image.encoded = SMALL_ENCODED[i % len(SMALL_ENCODED)]
    if pose:
        o.pose.CopyFrom(pb.Pose2D(x=0.1 * i, y=0.0, yaw=0.05 * i))
    if action:
        o.last_action.CopyFrom(pb.Velocity(v=0.5, w=0.1))
    return o


def base_history(n: int = K, t0: float = 10.0) -> list[pb.Observation]:
    return [base_observation(t0 + 0.25 * i, i) for i in range(n)]


def base_plan(hist=None, options=None) -> pb.PlanRequest:
    return pb.PlanRequest(history=base_history() if hist is None else hist, goal=pb.Goal(pose=pb.Pose2D(x=2.0, y=0.5)),
                          options=options or pb.PlanOptions(iterations=1, candidates=2), robot_id="fuzz")


def base_drive() -> list[pb.DriveRequest]:
    return [pb.DriveRequest(config=pb.DriveConfig(options=pb.PlanOptions(iterations=1, candidates=2))),
            pb.DriveRequest(observation=base_observation(1.0)), pb.DriveRequest(goal=pb.Goal(pose=pb.Pose2D(x=2.0))),
            pb.DriveRequest(observation=base_observation(1.25, 1))]


@st.composite
def valid_observation(draw, stamp: float) -> pb.Observation:
    o = pb.Observation(stamp=stamp)
    if draw(st.integers(0, 3)):
        o.image.encoded = draw(st.sampled_from(SMALL_ENCODED))
    if draw(st.integers(0, 3)):
        x, y, yaw = draw(st.tuples(st.floats(-100, 100), st.floats(-100, 100), st.floats(-4, 4)))
        o.pose.CopyFrom(pb.Pose2D(x=x, y=y, yaw=yaw))
    if draw(st.integers(0, 3)):
        v, w = draw(st.tuples(st.floats(-2, 2), st.floats(-2, 2)))
        o.last_action.CopyFrom(pb.Velocity(v=v, w=w))
    return o


@st.composite
def valid_history(draw) -> list[pb.Observation]:
    n = draw(st.integers(1, K))
    t0 = draw(st.one_of(st.just(10.0), st.floats(-1e6, 1e6)))
    dt = draw(st.sampled_from([0.25, 0.01, 1.0, 3600.0]))
    return [draw(valid_observation(t0 + dt * i)) for i in range(n)]


@st.composite
def valid_options(draw, planner=True) -> pb.PlanOptions:
    o = pb.PlanOptions(iterations=draw(st.integers(0, 3)), candidates=draw(st.integers(0, 6)),
                       horizon=draw(st.integers(0, H)), budget_ms=draw(st.sampled_from([0.0, 0.0, 5.0, 50.0, 2000.0])),
                       seed=draw(st.sampled_from([0, 0, 1, 12345, 2**64 - 1])), omit_candidates=draw(BOOLS))
    if planner:
        o.planner = draw(st.integers(0, 3))
    if draw(st.integers(0, 3)) == 0:
        o.iterations, o.candidates = o.iterations or 1, o.candidates or 2  # the paper defaults are slower
    if draw(st.booleans()):
        for name, value in draw(st.dictionaries(st.sampled_from(["img", "prior", "ent", "vq"]),
                                                st.floats(0, 2), max_size=4)).items():
            setattr(o.weights, name, value)
        if draw(st.booleans()):
            o.weights.gamma = draw(st.floats(0.05, 0.99))
    if draw(st.booleans()):
        c = o.constraints
        if draw(st.booleans()):
            c.max_speed = draw(st.floats(0, 3))
        c.no_left_turns, c.no_right_turns = draw(BOOLS), draw(BOOLS)
    return o


@st.composite
def valid_goal(draw) -> pb.Goal:
    g = pb.Goal(frame=draw(st.sampled_from([pb.FRAME_ROBOT, pb.FRAME_ODOM])), visible=draw(BOOLS))
    if draw(st.integers(0, 4)):
        x, y, yaw = draw(st.tuples(st.floats(-50, 50), st.floats(-50, 50), st.floats(-4, 4)))
        g.pose.CopyFrom(pb.Pose2D(x=x, y=y, yaw=yaw))
    if not g.HasField("pose") or draw(st.integers(0, 3)) == 0:
        g.image.encoded = draw(st.sampled_from(SMALL_ENCODED))
    return g


@st.composite
def valid_points(draw, min_size=1, max_size=6) -> list[pb.Point2D]:
    pts = draw(st.lists(st.tuples(st.floats(-20, 20), st.floats(-20, 20)), min_size=min_size, max_size=max_size))
    return [pb.Point2D(x=x, y=y) for x, y in pts]


class _Op:
    CLEAR, RESIZE, STAMP_BACK, UNKNOWN_FIELDS = "clear", "resize", "stamp_back", "unknown_fields"


def _filler(name: str, field, n: int):
    """New elements for a repeated field grown to ``n`` (valid ones, so the length is the attack)."""
    if name == "history":
        last = field[-1] if len(field) else base_observation(0.0, image=False)
        t = last.stamp
        for i in range(len(field), n):
            t = t + 0.25 if math.isfinite(t) else float(i)
            o = pb.Observation()
            o.CopyFrom(last)
            o.stamp = t
            field.append(o)
    elif name in ("path",):
        field.extend(pb.Point2D(x=0.01 * i, y=0.0) for i in range(len(field), n))
    elif name == "actions":
        field.extend(pb.Velocity(v=0.3, w=0.1) for _ in range(len(field), n))
    else:
        raise AssertionError(name)


_SEGMENT = re.compile(r"([a-z_]+)(?:\[(\d+)\])?")


@dataclass(frozen=True)
class Mut:
    """Set ``path`` (e.g. ``history[1].pose.x``; indices wrap around) to ``value``, or apply an op."""

    path: str
    value: object
    op: str = "set"

    def __repr__(self):
        v = _summary(self.value) if isinstance(self.value, (Message, bytes)) else repr(self.value)[:60]
        return f"{self.op} {self.path} {v}"

    def apply(self, msg) -> None:
        segments = self.path.split(".") if self.path else []
        if self.op != _Op.UNKNOWN_FIELDS:
            segments, last = segments[:-1], segments[-1]
        cur = msg
        for seg in segments:
            name, idx = _SEGMENT.fullmatch(seg).groups()
            cur = getattr(cur, name)
            if idx is not None:
                if not len(cur):
                    return
                cur = cur[int(idx) % len(cur)]
        if self.op == _Op.UNKNOWN_FIELDS:
            with contextlib.suppress(DecodeError):
                cur.MergeFromString(self.value)
            return
        name, idx = _SEGMENT.fullmatch(last).groups()
        if idx is not None:
            field = getattr(cur, name)
            if not len(field):
                return
            i = int(idx) % len(field)
            if self.op == _Op.STAMP_BACK:  # this stamp <= the previous one (by value; 0 = equal)
                if len(field) >= 2:
                    j = i if i > 0 else 1
                    field[j].stamp = field[j - 1].stamp - self.value
            elif self.op == _Op.CLEAR:
                del field[i]
            else:
                field[i].CopyFrom(self.value)
        elif self.op == _Op.CLEAR:
            cur.ClearField(name)
        elif self.op == _Op.RESIZE:
            field = getattr(cur, name)
            if self.value < len(field):
                del field[self.value:]
            else:
                _filler(name, field, self.value)
        elif isinstance(self.value, Message):
            getattr(cur, name).CopyFrom(self.value)
        elif isinstance(self.value, list):
            field = getattr(cur, name)
            del field[:]
            field.extend(self.value)
        else:
            setattr(cur, name, self.value)


@st.composite
def unknown_fields(draw) -> bytes:
    """Well-formed wire data for field numbers the schema may not know (a newer client's fields)."""
    out = bytearray()
    for _ in range(draw(st.integers(1, 4))):
        number = draw(st.one_of(st.integers(16, 99), st.sampled_from([1000, 18999, 20000, 2**29 - 1])))
        wire = draw(st.sampled_from([0, 1, 2, 5]))
        out += _varint(number << 3 | wire)
        if wire == 0:
            out += _varint(draw(st.integers(0, 2**64 - 1)))
        elif wire == 1:
            out += draw(st.binary(min_size=8, max_size=8))
        elif wire == 5:
            out += draw(st.binary(min_size=4, max_size=4))
        else:
            payload = draw(st.binary(max_size=40))
            out += _varint(len(payload)) + payload
    return bytes(out)


def _muts(catalogue) -> st.SearchStrategy:
    """One mutation from ``catalogue``: (path with optional {i}, strategy of values, op)."""
    choices = []
    for path, values, op in catalogue:
        if "{i}" in path:
            choices.append(st.builds(lambda i, v, p=path, o=op: Mut(p.format(i=i), v, o), st.integers(0, 6), values))
        else:
            choices.append(st.builds(lambda v, p=path, o=op: Mut(p, v, o), values))
    return st.one_of(choices)


def observation_catalogue(prefix: str):
    return [(f"{prefix}.stamp", DOUBLES, "set"), (f"{prefix}.pose.x", DOUBLES, "set"),
            (f"{prefix}.pose.y", DOUBLES, "set"), (f"{prefix}.pose.yaw", DOUBLES, "set"),
            (f"{prefix}.last_action.v", DOUBLES, "set"), (f"{prefix}.last_action.w", DOUBLES, "set"),
            (f"{prefix}.image", IMAGES, "set"), (f"{prefix}.image", IMAGES, "set"),
            (f"{prefix}.image", st.none(), _Op.CLEAR), (f"{prefix}.pose", st.none(), _Op.CLEAR),
            (f"{prefix}.last_action", st.none(), _Op.CLEAR)]


HISTORY_CATALOGUE = observation_catalogue("history[{i}]") + [
    ("history", st.sampled_from([0, 1, K, K + 1, K + 5, 1000]), _Op.RESIZE),
    ("history[{i}]", st.sampled_from([0.0, 5e-324, 0.25, 1e9, 1e300]), _Op.STAMP_BACK),
    ("history[{i}]", st.none(), _Op.CLEAR),
]


def options_catalogue(prefix: str, planner=True):
    out = [(f"{prefix}.iterations", UINT32, "set"), (f"{prefix}.candidates", UINT32, "set"),
           (f"{prefix}.horizon", UINT32, "set"), (f"{prefix}.budget_ms", DOUBLES, "set"),
           (f"{prefix}.seed", UINT64, "set"), (f"{prefix}.omit_candidates", BOOLS, "set"),
           (f"{prefix}.constraints.max_speed", DOUBLES, "set"), (f"{prefix}.constraints.no_left_turns", BOOLS, "set"),
           (f"{prefix}.constraints.no_right_turns", BOOLS, "set"), (prefix, st.none(), _Op.CLEAR),
           (prefix, unknown_fields(), _Op.UNKNOWN_FIELDS)]
    out += [(f"{prefix}.weights.{w}", DOUBLES, "set") for w in ("img", "prior", "ent", "vq", "gamma")]
    if planner:
        out += [(f"{prefix}.planner", ENUMS, "set"), (f"{prefix}.planner", ENUMS, "set")]
    return out


def goal_catalogue(prefix: str):
    return [(f"{prefix}.pose.x", DOUBLES, "set"), (f"{prefix}.pose.y", DOUBLES, "set"),
            (f"{prefix}.pose.yaw", DOUBLES, "set"), (f"{prefix}.frame", ENUMS, "set"),
            (f"{prefix}.image", IMAGES, "set"), (f"{prefix}.visible", BOOLS, "set"),
            (prefix, st.none(), _Op.CLEAR), (f"{prefix}.pose", st.none(), _Op.CLEAR),
            (f"{prefix}.image", st.none(), _Op.CLEAR)]


def path_catalogue(prefix: str, points: str):
    return [(points, st.sampled_from([0, 1, 2, 999, 1000, 1001, 5000]), _Op.RESIZE),
            (f"{points}[{{i}}].x", DOUBLES, "set"), (f"{points}[{{i}}].y", DOUBLES, "set"),
            (points, valid_points(0, 8), "set"),
            (f"{prefix}frame", ENUMS, "set"), (f"{prefix}mode", ENUMS, "set"), (f"{prefix}mode", ENUMS, "set"),
            (f"{prefix}omega", DOUBLES, "set"), (f"{prefix}omega", DOUBLES, "set")]


PLAN_MUTS = _muts(HISTORY_CATALOGUE + goal_catalogue("goal") + options_catalogue("options") + [
    ("robot_id", TEXT, "set"), ("", unknown_fields(), _Op.UNKNOWN_FIELDS)])
FOLLOW_MUTS = _muts(HISTORY_CATALOGUE + path_catalogue("", "path") + options_catalogue("options", planner=False) + [
    ("subgoal.x", DOUBLES, "set"), ("subgoal.y", DOUBLES, "set"), ("subgoal", st.none(), _Op.CLEAR),
    ("robot_id", TEXT, "set"), ("", unknown_fields(), _Op.UNKNOWN_FIELDS)])
IMAGINE_MUTS = _muts(HISTORY_CATALOGUE + [
    ("actions", st.sampled_from([0, 1, 2, 3, 63, 64, 65, 1000]), _Op.RESIZE),
    ("actions[{i}].v", DOUBLES, "set"), ("actions[{i}].w", DOUBLES, "set"), ("actions[{i}].v", DOUBLES, "set"),
    ("steps", UINT32, "set"), ("steps", st.integers(0, 8), "set"), ("nfe", UINT32, "set"),
    ("format", ENUMS, "set"), ("format", ENUMS, "set"), ("seed", UINT64, "set"),
    ("", unknown_fields(), _Op.UNKNOWN_FIELDS)])
DRIVE_UPDATE_MUTS = _muts(observation_catalogue("observation") + goal_catalogue("goal")
                          + path_catalogue("path.", "path.path") + options_catalogue("config.options")
                          + [("config.robot_id", TEXT, "set"), ("", unknown_fields(), _Op.UNKNOWN_FIELDS),
                             ("observation", st.none(), _Op.CLEAR)])


def _mutated(base, muts, max_muts=4):
    @st.composite
    def build(draw):
        msg = draw(base)
        for m in draw(st.lists(muts, max_size=max_muts)):
            m.apply(msg)
        return msg
    return build()


@st.composite
def _plan_base(draw):
    return pb.PlanRequest(history=draw(valid_history()), goal=draw(valid_goal()), options=draw(valid_options()),
                          robot_id=draw(st.sampled_from(["", "jackal-1"])))


@st.composite
def _follow_base(draw):
    req = pb.FollowPathRequest(history=draw(valid_history()), frame=draw(st.sampled_from([0, 1])),
                               mode=draw(st.integers(0, 2)), omega=draw(st.sampled_from([0.0, 0.5, 1.0, 3.0])),
                               options=draw(valid_options(planner=False)))
    if draw(st.integers(0, 3)):
        req.path.extend(draw(valid_points()))
    else:
        req.subgoal.CopyFrom(pb.Point2D(x=draw(st.floats(-20, 20)), y=draw(st.floats(-20, 20))))
    return req


@st.composite
def _imagine_base(draw):
    n = draw(st.integers(1, 4))
    acts = [pb.Velocity(v=v, w=w) for v, w in draw(st.lists(st.tuples(st.floats(-2, 2), st.floats(-2, 2)),
                                                               min_size=n, max_size=n))]
    return pb.ImagineRequest(history=draw(valid_history()), actions=acts, steps=draw(st.integers(0, n)),
                             nfe=draw(st.sampled_from([0, 1, 2])), format=draw(st.integers(0, 3)),
                             seed=draw(st.sampled_from([0, 7])))


@st.composite
def _drive_update(draw, kind: str, stamp: float) -> pb.DriveRequest:
    if kind == "observation":
        return pb.DriveRequest(observation=draw(valid_observation(stamp)))
    if kind == "goal":
        return pb.DriveRequest(goal=draw(valid_goal()))
    if kind == "path":
        return pb.DriveRequest(path=pb.PathUpdate(path=draw(valid_points()), frame=draw(st.sampled_from([0, 1])),
                                                  mode=draw(st.integers(0, 2)),
                                                  omega=draw(st.sampled_from([0.0, 1.0, 2.0]))))
    if kind == "config":
        return pb.DriveRequest(config=pb.DriveConfig(options=draw(valid_options()), robot_id="fuzz"))
    return pb.DriveRequest()


@st.composite
def drive_sessions(draw) -> list[pb.DriveRequest]:
    kinds = ["observation"] * 4 + ["goal", "path", "config", "empty"]
    if draw(st.integers(0, 15)) == 0:  # a burst: more observations than the session may take at once
        seq = ["config", "goal"] + ["observation"] * draw(st.sampled_from([20, 60]))
    else:
        seq = draw(st.lists(st.sampled_from(kinds), max_size=8))
        if draw(st.integers(0, 2)):  # usually a session that can plan: a target, then observations
            seq = ["config", draw(st.sampled_from(["goal", "path"])), "observation"] + seq
    t0 = draw(st.sampled_from([1.0, 1e6]))
    reqs = [draw(_drive_update(kind, t0 + 0.25 * j)) for j, kind in enumerate(seq)]
    if reqs:
        for j, m in draw(st.lists(st.tuples(st.integers(0, 63), DRIVE_UPDATE_MUTS), max_size=3)):
            m.apply(reqs[j % len(reqs)])
    return reqs


PLAN_REQUESTS = _mutated(_plan_base(), PLAN_MUTS)
FOLLOW_REQUESTS = _mutated(_follow_base(), FOLLOW_MUTS)
IMAGINE_REQUESTS = _mutated(_imagine_base(), IMAGINE_MUTS)


# --- raw bytes ---------------------------------------------------------------------------------------
def _varint(n: int) -> bytes:
    out = bytearray()
    while True:
        b, n = n & 0x7F, n >> 7
        out.append(b | (0x80 if n else 0))
        if not n:
            return bytes(out)


def _ld(field: int, payload: bytes) -> bytes:
    return _varint(field << 3 | 2) + _varint(len(payload)) + payload


VALID_BYTES = {
    "Plan": [base_plan().SerializeToString(),
             pb.PlanRequest(history=[pb.Observation(stamp=1.0)], goal=pb.Goal(pose=pb.Pose2D(x=1.0)),
                            options=pb.PlanOptions(iterations=1, candidates=2)).SerializeToString()],
    "FollowPath": [pb.FollowPathRequest(history=base_history(), path=[pb.Point2D(x=1.0), pb.Point2D(x=2.0)],
                                        options=pb.PlanOptions(candidates=2)).SerializeToString()],
    "Imagine": [pb.ImagineRequest(history=base_history(2), actions=[pb.Velocity(v=0.3)] * 2,
                                  nfe=1).SerializeToString()],
    "GetModelInfo": [b""],
    "Drive": [r.SerializeToString() for r in base_drive()],
}
_ALL_VALID = [b for bs in VALID_BYTES.values() for b in bs]
# Field numbers of each request's string field, to put invalid UTF-8 exactly there.
_STRING_FIELD = {"Plan": _ld(4, b"\xff\xfe\xc0\x80"), "FollowPath": _ld(8, b"\xed\xa0\x80"),
                 "Drive": _ld(4, _ld(2, b"\xff")), "Imagine": _ld(1, _ld(2, _ld(1, b"\xff\xd8\xff"))),
                 "GetModelInfo": _ld(1, b"\xff")}
CRAFTED = [
    b"\x00",  # field number 0
    b"\x0f", b"\x0e\x00",  # wire types 7 and 6 do not exist
    b"\x0c",  # an end-group with no start
    b"\x0a\xff\xff\xff\xff\x0f",  # a length of 4 GiB with nothing after it
    b"\x0a\x80\x80\x80\x80\x80\x80\x80\x80\x80\x80\x01",  # an overlong (11-byte) varint length
    b"\x08" + b"\xff" * 10 + b"\x01",  # an overlong varint value
    _varint(1000 << 3 | 3) * 200 + _varint(1000 << 3 | 4) * 200,  # groups nested 200 deep
    _ld(1, _ld(2, _ld(1, b"\xff\xd8\xff"))) * 3,
    b"\x1a" + _varint(10) + b"\x08\x01",  # a truncated sub-message
    _ld(1, b"") * 10_000,  # ten thousand empty observations
]


@st.composite
def hostile_bytes(draw, rpc: str) -> bytes:
    kind = draw(st.sampled_from(["random", "random", "mutated", "mutated", "concat", "cross", "crafted"]))
    if kind == "random":
        return draw(st.binary(max_size=300))
    if kind == "crafted":
        return draw(st.sampled_from(CRAFTED + [_STRING_FIELD[rpc]]))
    if kind == "cross":
        return draw(st.sampled_from(_ALL_VALID))
    base = bytearray(draw(st.sampled_from(VALID_BYTES[rpc])))
    if kind == "concat":
        return bytes(base) + draw(st.one_of(st.sampled_from(_ALL_VALID), st.binary(max_size=40)))
    for _ in range(draw(st.integers(1, 4))):
        op = draw(st.sampled_from(["flip", "flip", "truncate", "insert", "delete"]))
        i = draw(st.integers(0, max(0, len(base) - 1)))
        if op == "flip" and base:
            base[i % len(base)] ^= 1 << draw(st.integers(0, 7))
        elif op == "truncate":
            del base[i:]
        elif op == "insert":
            base[i:i] = draw(st.binary(min_size=1, max_size=8))
        else:
            del base[i:i + draw(st.integers(1, 16))]
    return bytes(base)


# --- the tests ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("rpc,examples", [("Plan", 300), ("FollowPath", 200), ("Imagine", 200), ("Drive", 120)])
def test_hostile_requests(warm, tap, rpc, examples):
    strategy = {"Plan": PLAN_REQUESTS, "FollowPath": FOLLOW_REQUESTS, "Imagine": IMAGINE_REQUESTS,
                "Drive": drive_sessions()}[rpc]  # Drive: a whole session's requests

    @fuzz_settings(examples)
    @given(strategy)
    def fuzz(req):
        run_case(warm, tap, rpc, req)

    with batch(warm, rpc):
        fuzz()


def test_get_model_info_hostile_requests(warm, tap):
    # The request has no fields: what a client controls is unknown fields (a newer client's).
    @fuzz_settings(40)
    @given(st.lists(unknown_fields(), max_size=3))
    def fuzz(parts):
        req = pb.GetModelInfoRequest()
        for p in parts:
            with contextlib.suppress(DecodeError):
                req.MergeFromString(p)
        run_case(warm, tap, "GetModelInfo", req)

    with batch(warm, "GetModelInfo"):
        fuzz()


@pytest.mark.parametrize("rpc", ["Plan", "FollowPath", "Imagine", "GetModelInfo"])
def test_random_bytes_as_the_request(warm, tap, rpc):
    @fuzz_settings(80)
    @given(hostile_bytes(rpc))
    def fuzz(data):
        run_raw(warm, tap, rpc, [data])

    with batch(warm, rpc):
        fuzz()


def test_random_bytes_in_a_drive_stream(warm, tap):
    message = st.one_of(hostile_bytes("Drive"), st.sampled_from(VALID_BYTES["Drive"]))

    @fuzz_settings(80)
    @given(st.lists(message, min_size=1, max_size=4))
    def fuzz(messages):
        run_raw(warm, tap, "Drive", messages)

    with batch(warm, "Drive"):
        fuzz()


def test_concurrent_hostile_plans(warm, tap):
    """Hostile requests in flight together: the queue limit (RESOURCE_EXHAUSTED) is reachable."""
    @fuzz_settings(4)
    @given(st.lists(PLAN_REQUESTS, min_size=12, max_size=12))
    def fuzz(reqs):
        futures = [warm.stub.Plan.future(r, timeout=DEADLINE_S) for r in reqs]
        for req, fut in zip(reqs, futures):
            newest = req.history[-1].stamp if len(req.history) else None
            COUNTS[("Plan", "structured")] += 1
            _outcome(tap, "Plan", req, fut.result,
                     lambda r, req=req, newest=newest: check_plan_response(r, stamp=newest,
                                                                           horizon=req.options.horizon))

    with batch(warm, "Plan"):
        fuzz()


# --- sweeps: every field, one hostile value at a time, on a valid base ------------------------------
# The random tests above find combinations; these make sure no single field's edge is left to chance.
# 3.5e38 and -1e39 are finite doubles past float32; 1e25 and -1e38 fit float32 but not the model's arithmetic.
SWEEP_FLOATS = [math.nan, math.inf, -math.inf, 1.7976931348623157e308, -1.7976931348623157e308, 3.5e38, -1e39,
                -1e38, 1e25, 1000.0001, 5e-324, -0.0]
SWEEP_ENUMS = [-1, -(2**31), 4, 99, 2**31 - 1]
SWEEP_IMAGES = (
    [pb.Image(encoded=b) for b in CORPUS_ENCODED]
    + [pb.Image(encoded=_forge_png(CORPUS_ENCODED[9], w, h)) for w, h in ((0, 16), (16, 0), (4097, 4097),
                                                                          (2**32 - 1, 2**32 - 1), (4096, 4096),
                                                                          (17, 16))]
    + [pb.Image(encoded=_forge_jpeg(CORPUS_ENCODED[0], w, h)) for w, h in ((0, 0), (4096, 4096), (65535, 65535),
                                                                           (17, 16))]
    + [pb.Image(encoded=CORPUS_ENCODED[0][:n]) for n in (2, 3, 20, 200, len(CORPUS_ENCODED[0]) - 2)]
    + [pb.Image(encoded=CORPUS_ENCODED[9][:n]) for n in (8, 24, 33, len(CORPUS_ENCODED[9]) - 12)]
    + [pb.Image(raw=pb.RawImage(height=h, width=w, rgb=bytes(n))) for h, w, n in (
        (S, S, S * S * 3), (S, S, S * S * 3 - 1), (S, S, S * S * 3 + 1), (0, 0, 0), (0, S, 0), (1, 1, 3),
        (2**32 - 1, 2**32 - 1, 3), (4096, 4096, 3), (65536, 65536, 0), (3, 4, 36), (3, 5, 45),
        (1024, 1024, 1024 * 1024 * 3), (1200, 1200, 1200 * 1200 * 3))]
    + [pb.Image(), pb.Image(encoded=b""), pb.Image(encoded=b"GIF89a" + bytes(20))]
)


def _sweep_values(path: str, floats_only=False):
    """The hostile values to try in the field at ``path`` (by its name)."""
    leaf = path.rsplit(".", 1)[-1]
    if leaf in ("iterations", "candidates", "horizon", "steps", "nfe"):
        limits = {"iterations": [64, 65], "candidates": [512, 513], "horizon": [H, H + 1], "steps": [64, 65],
                  "nfe": [200, 201]}[leaf]
        return [0, 1, *limits, 2**31, 2**32 - 1]
    if leaf == "seed":
        return [1, 2**63, 2**64 - 1]
    if leaf in ("planner", "frame", "mode", "format"):
        return [0, 1, 2, 3, *SWEEP_ENUMS]
    if leaf == "image":
        return SWEEP_IMAGES
    if leaf in ("robot_id",):
        return ["", "\x00", "\u202e\U0010ffff", "🤖" * 1000, "r" * 100_000, "x" * (5 << 20)]
    return SWEEP_FLOATS


def _obs_fields(prefix):
    return [f"{prefix}.{f}" for f in ("stamp", "pose.x", "pose.y", "pose.yaw", "last_action.v", "last_action.w",
                                      "image")]


def _options_fields(prefix, planner=True):
    out = [f"{prefix}.{f}" for f in ("iterations", "candidates", "horizon", "budget_ms", "seed",
                                     "constraints.max_speed", "weights.img", "weights.prior", "weights.ent",
                                     "weights.vq", "weights.gamma")]
    return out + ([f"{prefix}.planner"] if planner else [])


def sweep(srv, tap, rpc: str, base_name: str, make_base, paths, extra=()) -> None:
    """For every path and each of its hostile values: the valid base with that one field changed.
    ``extra``: further (label, Mut) cases."""
    cases = [(p, Mut(p, v)) for p in paths for v in _sweep_values(p)] + list(extra)
    for _path, mut in cases:
        req = make_base()
        mut.apply(req)
        run_case(srv, tap, rpc, req, label=f"{base_name} with {mut!r}")


def _history_extra():
    return ([("history", Mut("history", n, _Op.RESIZE)) for n in (0, 1, K + 1, 1000)]
            + [("history", Mut(f"history[{i}]", d, _Op.STAMP_BACK)) for i in (1, K - 1) for d in (0.0, 5e-324, 1e300)])


def test_sweep_plan_fields(warm, tap):
    paths = (_obs_fields("history[0]") + _obs_fields(f"history[{K - 1}]") + _options_fields("options")
             + ["goal.pose.x", "goal.pose.y", "goal.pose.yaw", "goal.frame", "goal.image", "robot_id"])
    with batch(warm, "Plan"):
        sweep(warm, tap, "Plan", "base_plan()", base_plan, paths,
              _history_extra() + [("options", Mut("options.iterations", 64)), ("goal", Mut("goal", None, _Op.CLEAR))])


def _base_follow():
    return pb.FollowPathRequest(history=base_history(), path=[pb.Point2D(x=1.0), pb.Point2D(x=2.0, y=0.5)],
                                mode=pb.FOLLOW_MODE_CFG, options=pb.PlanOptions(candidates=4), robot_id="fuzz")


def _base_follow_subgoal():
    return pb.FollowPathRequest(history=base_history(), subgoal=pb.Point2D(x=2.0, y=0.5), frame=pb.FRAME_ODOM,
                                mode=pb.FOLLOW_MODE_SAMPLING, options=pb.PlanOptions(candidates=4))


def test_sweep_follow_path_fields(warm, tap):
    paths = (_obs_fields("history[0]") + _obs_fields(f"history[{K - 1}]")
             + _options_fields("options", planner=False)
             + ["path[0].x", "path[1].y", "frame", "mode", "omega", "robot_id"])
    with batch(warm, "FollowPath"):
        sweep(warm, tap, "FollowPath", "FollowPathRequest(history=base_history(), path=[(1, 0), (2, 0.5)], "
              "mode=CFG, options=PlanOptions(candidates=4))", _base_follow, paths,
              _history_extra() + [("path", Mut("path", n, _Op.RESIZE)) for n in (0, 1000, 1001)])
        sweep(warm, tap, "FollowPath", "FollowPathRequest(history=base_history(), subgoal=(2, 0.5), frame=ODOM, "
              "mode=SAMPLING, options=PlanOptions(candidates=4))", _base_follow_subgoal,
              ["subgoal.x", "subgoal.y", "omega", "frame"])


def _base_imagine():
    return pb.ImagineRequest(history=base_history(), actions=[pb.Velocity(v=0.3, w=0.1)] * 2, nfe=1)


def test_sweep_imagine_fields(warm, tap):
    paths = (_obs_fields("history[0]") + _obs_fields(f"history[{K - 1}]")
             + ["actions[0].v", "actions[0].w", "actions[1].v", "actions[1].w", "steps", "nfe", "format", "seed"])
    with batch(warm, "Imagine"):
        sweep(warm, tap, "Imagine", "ImagineRequest(history=base_history(), actions=[(0.3, 0.1)] * 2, nfe=1)",
              _base_imagine, paths,
              _history_extra() + [("actions", Mut("actions", n, _Op.RESIZE)) for n in (0, 64, 65)])


def _base_drive_path():
    return [pb.DriveRequest(config=pb.DriveConfig(options=pb.PlanOptions(candidates=2))),
            pb.DriveRequest(observation=base_observation(1.0)),
            pb.DriveRequest(path=pb.PathUpdate(path=[pb.Point2D(x=1.0), pb.Point2D(x=2.0)], mode=pb.FOLLOW_MODE_CFG)),
            pb.DriveRequest(observation=base_observation(1.25, 1))]


class _At:
    """A Mut applied to element ``j`` of a Drive session."""

    def __init__(self, j, mut):
        self.j, self.mut = j, mut

    def __repr__(self):
        return f"[{self.j}] {self.mut!r}"

    def apply(self, reqs):
        self.mut.apply(reqs[self.j])


def test_sweep_drive_fields(warm, tap):
    # base_drive(): [config, observation(1.0), goal (2, 0), observation(1.25)]
    goal_cases = [(p, _At(2, Mut(p, v))) for p in ("goal.pose.x", "goal.pose.y", "goal.pose.yaw", "goal.frame",
                                                   "goal.image") for v in _sweep_values(p)]
    # The newest observation (index 3) gets every value; the older one, context only, the floats.
    obs_cases = [(p, _At(3, Mut(p, v))) for p in _obs_fields("observation") for v in _sweep_values(p)]
    obs_cases += [(p, _At(1, Mut(p, v))) for p in _obs_fields("observation")[:-1] for v in _sweep_values(p)]
    cfg_cases = [(p, _At(0, Mut(p, v))) for p in _options_fields("config.options") for v in _sweep_values(p)]
    path_cases = [(p, _At(2, Mut(p, v))) for p in ("path.path[0].x", "path.path[1].y", "path.omega", "path.mode",
                                                   "path.frame") for v in _sweep_values(p)]
    other = [("", _At(1, Mut("observation", None, _Op.CLEAR))),  # an empty update
             ("", _At(3, Mut("observation.stamp", 1.0))),  # the same stamp twice
             ("", _At(2, Mut("goal", None, _Op.CLEAR)))]  # observations, but nothing to plan toward
    with batch(warm, "Drive"):
        sweep(warm, tap, "Drive", "base_drive()", base_drive, [], goal_cases + obs_cases + cfg_cases + other)
        sweep(warm, tap, "Drive", "[config, observation, PathUpdate(CFG, [(1, 0), (2, 0)]), observation]",
              _base_drive_path, [], path_cases + [("", _At(2, Mut("path.path", n, _Op.RESIZE))) for n in (0, 1001)])


def test_summary_case_counts_and_memory(warm, capsys):
    """Runs last: the memory bound over the whole fuzz, and the case counts (``pytest -s``)."""
    assert_still_serving(warm)
    gc.collect()
    RSS["final"] = rss_bytes()
    growth = (RSS["final"] - RSS["baseline"]) / 2**20
    per_rpc = collections.Counter()
    for (rpc, _mode), n in COUNTS.items():
        per_rpc[rpc] += n
    lines = [f"fuzz cases: {sum(COUNTS.values())} in all"]
    lines += [f"  {rpc}: {per_rpc[rpc]} ({COUNTS[(rpc, 'structured')]} structured, {COUNTS[(rpc, 'bytes')]} raw bytes)"
              for rpc in ("Plan", "FollowPath", "Imagine", "Drive", "GetModelInfo")]
    lines.append("  statuses: " + ", ".join(f"{rpc} {code} {n}" for (rpc, code), n in sorted(STATUSES.items())))
    lines.append(f"RSS after warm-up {RSS['baseline'] / 2**20:.1f} MiB, after the fuzz {RSS['final'] / 2**20:.1f} MiB "
                 f"(growth {growth:+.1f} MiB, limit {RSS_GROWTH_LIMIT_MIB} MiB)")
    if VIOLATIONS:
        lines.append(f"contract violations ({len(VIOLATIONS)} kinds):\n" + report(VIOLATIONS))
    with capsys.disabled():
        print("\n" + "\n".join(lines))
    assert growth < RSS_GROWTH_LIMIT_MIB, lines[-1]
