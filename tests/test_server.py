"""The gRPC server end to end: a real hydra-server (tiny model) on a free port, real channels.

The server runs on its own event loop in a background thread (as in production, where the loop
and the model worker are separate threads); the tests talk to it with the synchronous gRPC client.
"""

import asyncio
import contextlib
import logging
import math
import os
import re
import signal
import struct
import subprocess
import sys
import threading
import time
import urllib.request

import cv2
import grpc
import numpy as np
import pytest
import torch
from grpc_health.v1 import health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection_pb2, reflection_pb2_grpc

from hydra_client._proto import hydra_pb2 as pb
from hydra_client._proto import hydra_pb2_grpc as pbg
from hydra_server.model.checkpoint import save_checkpoint
from hydra_server.model.config import get_preset
from hydra_server.model.hydra import HydraModel
from hydra_server.model import loading
from hydra_server.serving.server import create_server

K, H = 3, 4  # the tiny preset's context length and horizon
TIMEOUT = 20.0


# --- helpers ---------------------------------------------------------------------------------
class ServerThread:
    """A HydraServer on its own event loop thread."""

    def __init__(self, model, start_timeout=30, **kwargs):
        self.loop = asyncio.new_event_loop()
        self.thread = threading.Thread(target=self.loop.run_forever, daemon=True)
        self.thread.start()
        self.server, self.port = self.call(create_server(model, **kwargs), start_timeout)
        self.channel = grpc.insecure_channel(f"127.0.0.1:{self.port}")
        self.stub = pbg.HydraPlannerStub(self.channel)

    def call(self, coro, timeout=30):
        return asyncio.run_coroutine_threadsafe(coro, self.loop).result(timeout)

    def health(self, service=""):
        stub = health_pb2_grpc.HealthStub(self.channel)
        return stub.Check(health_pb2.HealthCheckRequest(service=service), timeout=5).status

    def close(self):
        self.channel.close()
        with contextlib.suppress(Exception):
            self.call(self.server.stop(grace=0.5))
        self.loop.call_soon_threadsafe(self.loop.stop)
        self.thread.join(5)


def tiny_model(seed=0):
    torch.manual_seed(seed)
    return HydraModel(get_preset("tiny")).eval()


def jpeg(w=20, h=16, seed=0):
    img = np.random.default_rng(seed).integers(0, 255, (h, w, 3), dtype=np.uint8)
    ok, buf = cv2.imencode(".jpg", img)
    return buf.tobytes()


def png(w=16, h=16):
    ok, buf = cv2.imencode(".png", np.zeros((h, w, 3), np.uint8))
    return buf.tobytes()


def obs(t, x=0.0, image=True, pose=True, seed=0):
    o = pb.Observation(stamp=t, last_action=pb.Velocity(v=0.5, w=0.0))
    if image:
        o.image.encoded = jpeg(seed=seed)
    if pose:
        o.pose.CopyFrom(pb.Pose2D(x=x, y=0.0, yaw=0.0))
    return o


def history(n=K, t0=10.0):
    return [obs(t0 + 0.25 * i, x=0.1 * i, seed=i) for i in range(n)]


def goal(x=2.0, y=0.5, frame=pb.FRAME_ROBOT):
    return pb.Goal(pose=pb.Pose2D(x=x, y=y), frame=frame)


FAST = pb.PlanOptions(iterations=2, candidates=4)


def floats(arr: pb.FloatArray) -> np.ndarray:
    return np.frombuffer(arr.data, dtype="<f4").reshape(tuple(arr.shape))


@contextlib.contextmanager
def patched(model, name, wrapper):
    """Temporarily replace a model method (on the instance) with wrapper(original)."""
    original = getattr(model, name)
    setattr(model, name, wrapper(original))
    try:
        yield
    finally:
        delattr(model, name)


def slow(seconds):
    def wrap(fn):
        def slowed(*a, **kw):
            time.sleep(seconds)
            return fn(*a, **kw)
        return slowed
    return wrap


def check_plan(r: pb.PlanResponse, planner: str, h=H, stamp=None):
    assert r.planner == planner
    actions, poses = floats(r.actions), floats(r.poses)
    assert actions.shape == (h, 2) and poses.shape == (h, 3)
    assert np.isfinite(actions).all() and np.isfinite(poses).all()
    assert r.dt == pytest.approx(0.25)
    if stamp is not None:
        assert r.observation_stamp == stamp
    assert r.valid_until == pytest.approx(r.observation_stamp + h * r.dt)
    assert "total" in r.cost_terms
    assert len(r.pose_codes) == h and len(r.action_codes) == h
    assert re.fullmatch(r"[0-9a-f]{12}(-\d+)?", r.request_id)  # Drive: session id - plan index
    assert r.timing.total_ms > 0 and r.timing.total_ms >= r.timing.search_ms
    # The worker's job holds the plan's stages; the rest of total is queue, decode and handling.
    t = r.timing
    assert t.vae_ms + t.encode_ms + t.search_ms + t.decode_ms <= t.model_ms + 1e-3
    assert t.queue_ms + t.image_decode_ms + t.model_ms <= t.total_ms + 1e-3
    m = floats(r.candidate_costs).shape[0]
    assert m >= 1 and floats(r.candidate_poses).shape == (m, h, 3)


@pytest.fixture(scope="module")
def model():
    return tiny_model()


@pytest.fixture(scope="module")
def srv(model):
    s = ServerThread(model, max_message_mb=2)
    yield s
    s.close()


# --- every RPC answers ---------------------------------------------------------------------------
@pytest.mark.parametrize("kind,name", [(pb.PLANNER_UNSPECIFIED, "dlp"), (pb.PLANNER_DLP, "dlp"),
                                       (pb.PLANNER_CEM, "cem"), (pb.PLANNER_MPPI, "mppi")])
def test_plan_each_planner(srv, kind, name):
    opts = pb.PlanOptions(planner=kind, iterations=2, candidates=4, seed=3)
    r = srv.stub.Plan(pb.PlanRequest(history=history(), goal=goal(), options=opts, robot_id="jackal-1"),
                      timeout=TIMEOUT)
    check_plan(r, name, stamp=10.5)
    assert r.iterations_requested == 2
    assert 1 <= r.iterations_done <= r.iterations_requested


def test_plan_options_are_applied(srv):
    opts = pb.PlanOptions(iterations=1, candidates=5, horizon=2, omit_candidates=True,
                          weights=pb.CostWeights(vq=0.0, gamma=0.5),
                          constraints=pb.CodeConstraints(no_left_turns=True))
    r = srv.stub.Plan(pb.PlanRequest(history=history(), goal=goal(), options=opts), timeout=TIMEOUT)
    assert floats(r.actions).shape == (2, 2) and r.valid_until == pytest.approx(10.5 + 2 * 0.25)
    assert r.iterations_requested == 1
    assert not r.HasField("candidate_poses") and not r.HasField("candidate_costs")
    assert r.cost_terms["vq"] == 0.0
    # Seeded requests reproduce.
    opts = pb.PlanOptions(iterations=2, candidates=4, seed=7)
    a, b = (srv.stub.Plan(pb.PlanRequest(history=history(), goal=goal(), options=opts), timeout=TIMEOUT)
            for _ in range(2))
    assert a.actions.data == b.actions.data and list(a.pose_codes) == list(b.pose_codes)


def test_plan_budget_cuts_the_search_short(srv):
    opts = pb.PlanOptions(iterations=64, candidates=4, budget_ms=15)
    r = srv.stub.Plan(pb.PlanRequest(history=history(), goal=goal(), options=opts), timeout=TIMEOUT)
    assert r.iterations_requested == 64 and 1 <= r.iterations_done < 64


def _winner_geo(reply, target) -> float:
    """C_geo (DLP's default form) of the reply's lowest-cost candidate toward ``target`` (robot frame)."""
    from hydra_server.planning.costs import geometric_goal_cost
    from hydra_server.planning.dlp import DLPConfig

    best = floats(reply.candidate_poses)[np.argmin(floats(reply.candidate_costs))]
    return float(geometric_goal_cost(torch.as_tensor(best)[None], torch.tensor(target, dtype=torch.float32),
                                     DLPConfig().goal_cost)[0])


def test_plan_masked_history_and_odom_goal(srv):
    # One observation only (front-padded), no image; goal in the odometry frame.
    hist = [pb.Observation(stamp=3.0, pose=pb.Pose2D(x=5.0, y=1.0, yaw=math.pi / 2))]
    r = srv.stub.Plan(pb.PlanRequest(history=hist, goal=goal(5.0, 3.0, pb.FRAME_ODOM), options=FAST),
                      timeout=TIMEOUT)
    check_plan(r, "dlp", stamp=3.0)
    # (5, 3) in odometry = 2 m straight ahead of a robot at (5, 1) facing +y: C_geo is measured from there.
    assert r.cost_terms["geo"] == pytest.approx(_winner_geo(r, [2.0, 0.0]), abs=1e-4)


def test_plan_raw_and_png_images(srv):
    rgb = np.full((18, 24, 3), 128, np.uint8)  # 4:3, resized to 16x16
    hist = [pb.Observation(stamp=1.0, image=pb.Image(raw=pb.RawImage(height=18, width=24, rgb=rgb.tobytes()))),
            pb.Observation(stamp=2.0, image=pb.Image(encoded=png(12, 16)), pose=pb.Pose2D())]
    check_plan(srv.stub.Plan(pb.PlanRequest(history=hist, goal=goal(), options=FAST), timeout=TIMEOUT), "dlp")


@pytest.mark.parametrize("mode,name", [(pb.FOLLOW_MODE_CFG, "cfg"), (pb.FOLLOW_MODE_SAMPLING, "sampling"),
                                       (pb.FOLLOW_MODE_UNSPECIFIED, "sampling")])
def test_follow_path(srv, mode, name):
    path = [pb.Point2D(x=0.5 * i, y=0.1 * i) for i in range(1, 6)]
    r = srv.stub.FollowPath(pb.FollowPathRequest(history=history(), path=path, mode=mode, omega=1.5,
                                                 options=pb.PlanOptions(candidates=9)), timeout=TIMEOUT)
    check_plan(r, name, stamp=10.5)
    # The 9 requested; CFG adds a turn in place when none of them holds the path's corridor.
    assert floats(r.candidate_costs).shape[0] in ((9, 10) if name == "cfg" else (9,))
    # Subgoal instead of a path, in the odometry frame.
    r = srv.stub.FollowPath(pb.FollowPathRequest(history=history(), subgoal=pb.Point2D(x=3.0, y=0.0),
                                                 frame=pb.FRAME_ODOM, mode=mode), timeout=TIMEOUT)
    check_plan(r, name)


def test_get_model_info(srv, model):
    info = srv.stub.GetModelInfo(pb.GetModelInfoRequest(), timeout=TIMEOUT)
    c = model.config
    assert info.preset == "tiny"
    assert info.trainable_parameters == model.trainable_parameters() > 0
    assert info.rate_hz == pytest.approx(4.0) and info.dt == pytest.approx(0.25)
    assert (info.context_length, info.horizon, info.image_size) == (K, H, c.image_size)
    assert (info.image_codebook_size, info.pose_codebook_size, info.action_codebook_size) == (
        c.image_codebook_size, c.pose_codebook_size, c.action_codebook_size)
    assert list(info.planners) == ["dlp", "cem", "mppi"] and list(info.follow_modes) == ["cfg", "sampling"]
    assert info.trained is True and info.proto_version == "hydra.v1" and info.device == "cpu"


def test_imagine_streams_frames_as_they_are_computed(srv, model):
    steps = 10
    computed = []  # frames decoded on the worker so far, read by the client as frames arrive

    def count(fn):
        def counted(*a, **kw):
            time.sleep(0.03)  # make each frame take visibly long
            out = fn(*a, **kw)
            computed.append(time.perf_counter())
            return out
        return counted

    req = pb.ImagineRequest(history=history(), actions=[pb.Velocity(v=0.5, w=0.1)] * 12, steps=steps, nfe=2,
                            seed=1)
    with patched(model, "decode_latents", count):
        frames, seen_at_first = [], None
        for f in srv.stub.Imagine(req, timeout=TIMEOUT):
            if not frames:
                seen_at_first = len(computed)
            frames.append(f)
    assert [f.step for f in frames] == list(range(1, steps + 1))
    # The first frame arrived while the worker was still computing the rest.
    assert seen_at_first is not None and seen_at_first < steps
    for f in frames:
        assert f.stamp == pytest.approx(10.5 + 0.25 * f.step)
        img = cv2.imdecode(np.frombuffer(f.image.encoded, np.uint8), cv2.IMREAD_COLOR)
        assert img.shape == (16, 16, 3)
        assert math.isfinite(f.c_vq) and math.isfinite(f.c_ent) and math.isfinite(f.pose.x)
    # Past H the context slides; PNG and RAW formats.
    frames = list(srv.stub.Imagine(pb.ImagineRequest(history=history(), actions=[pb.Velocity(v=0.3)] * 6, nfe=1,
                                                     format=pb.IMAGE_FORMAT_RAW), timeout=TIMEOUT))
    assert len(frames) == 6 and frames[0].image.raw.height == 16 and len(frames[0].image.raw.rgb) == 16 * 16 * 3
    f = next(iter(srv.stub.Imagine(pb.ImagineRequest(history=history(), actions=[pb.Velocity()], nfe=1,
                                                     format=pb.IMAGE_FORMAT_PNG), timeout=TIMEOUT)))
    assert f.image.encoded.startswith(b"\x89PNG")


# --- Drive --------------------------------------------------------------------------------------
def _drive(srv, requests):
    return list(srv.stub.Drive(iter(requests), timeout=TIMEOUT))


def test_drive_plans_on_the_newest_observation(srv):
    # Observations before any goal: nothing to plan; the goal then plans on the newest only.
    reqs = [pb.DriveRequest(config=pb.DriveConfig(options=FAST, robot_id="r1"))]
    reqs += [pb.DriveRequest(observation=obs(1.0 + 0.25 * i, x=0.2 * i)) for i in range(6)]
    reqs += [pb.DriveRequest(goal=goal())]
    out = _drive(srv, reqs)
    assert len(out) == 1
    check_plan(out[0].plan, "dlp", stamp=2.25)
    assert out[0].observations_received == 6 and out[0].observations_dropped == 5


def test_drive_drops_observations_it_cannot_plan(srv, model):
    n = 12
    reqs = [pb.DriveRequest(config=pb.DriveConfig(options=pb.PlanOptions(iterations=1, candidates=4))),
            pb.DriveRequest(goal=goal(3.0, 0.0, pb.FRAME_ODOM))]
    reqs += [pb.DriveRequest(observation=obs(100.0 + 0.25 * i, x=0.1 * i, seed=i)) for i in range(n)]
    with patched(model, "encode_history", slow(0.05)):  # each plan >= 50 ms; observations arrive at once
        out = _drive(srv, reqs)
    stamps = [r.plan.observation_stamp for r in out]
    assert stamps == sorted(set(stamps)), "stamps never repeat or go backwards"
    last = out[-1]
    assert last.observations_received == n and last.observations_dropped > 0
    # Every observation was planned on exactly once or dropped; the last one is always planned on.
    assert len(out) + last.observations_dropped == n
    assert stamps[-1] == 100.0 + 0.25 * (n - 1)
    for r in out:
        check_plan(r.plan, "dlp")


def test_drive_path_following_and_robot_frame_goal(srv):
    reqs = [pb.DriveRequest(observation=obs(1.0, x=0.0)),
            pb.DriveRequest(path=pb.PathUpdate(path=[pb.Point2D(x=1.0), pb.Point2D(x=2.0)],
                                               mode=pb.FOLLOW_MODE_CFG))]
    out = _drive(srv, reqs)
    assert len(out) == 1
    check_plan(out[0].plan, "cfg", stamp=1.0)


def test_drive_invalid_update_ends_the_session(srv):
    reqs = [pb.DriveRequest(goal=goal()), pb.DriveRequest(observation=obs(2.0)),
            pb.DriveRequest(observation=obs(1.0))]
    with pytest.raises(grpc.RpcError) as e:
        _drive(srv, reqs)
    assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT and "observation.stamp" in e.value.details()


# --- invalid input ---------------------------------------------------------------------------------
def _bad_png_header(side=5000):
    data = bytearray(png(8, 8))
    data[16:24] = struct.pack(">II", side, side)  # IHDR width/height: refused before decoding
    return bytes(data)


def _plan(hist=None, g=None, options=FAST):
    return pb.PlanRequest(history=history() if hist is None else hist, goal=goal() if g is None else g,
                          options=options)


def _with(hist_index, **fields):
    h = history()
    for k, v in fields.items():
        if isinstance(v, (int, float)):
            setattr(h[hist_index], k, v)
        else:
            getattr(h[hist_index], k).CopyFrom(v)
    return h


INVALID = [
    ("bad image bytes", "Plan", lambda: _plan(_with(1, image=pb.Image(encoded=b"\xff\xd8\xffgarbage"))),
     "history[1].image.encoded"),
    ("not an image", "Plan", lambda: _plan(_with(0, image=pb.Image(encoded=b"hello"))), "history[0].image.encoded"),
    ("wrong aspect", "Plan", lambda: _plan(_with(2, image=pb.Image(encoded=jpeg(48, 16)))),
     "history[2].image.encoded"),
    ("huge image", "Plan", lambda: _plan(_with(0, image=pb.Image(encoded=_bad_png_header()))), "4096"),
    ("raw size mismatch", "Plan",
     lambda: _plan(_with(0, image=pb.Image(raw=pb.RawImage(height=4, width=4, rgb=b"\0" * 5)))),
     "history[0].image.raw.rgb"),
    ("NaN pose", "Plan", lambda: _plan(_with(1, pose=pb.Pose2D(x=float("nan")))), "history[1].pose.x"),
    ("inf action", "Plan", lambda: _plan(_with(1, last_action=pb.Velocity(w=float("inf")))),
     "history[1].last_action.w"),
    ("non-increasing stamps", "Plan", lambda: _plan(_with(2, stamp=10.25)), "history[2].stamp"),
    ("history longer than K", "Plan", lambda: _plan(history(K + 1)), "history"),
    ("empty history", "Plan", lambda: _plan([]), "history"),
    ("no goal", "Plan", lambda: pb.PlanRequest(history=history(), options=FAST), "goal"),
    ("NaN goal", "Plan", lambda: _plan(g=goal(float("nan"))), "goal.pose.x"),
    ("absurd goal", "Plan", lambda: _plan(g=goal(5000.0)), "goal.pose"),
    ("unknown planner", "Plan", lambda: _plan(options=pb.PlanOptions(planner=99)), "options.planner"),
    ("unknown frame", "Plan", lambda: _plan(g=pb.Goal(pose=pb.Pose2D(x=1), frame=7)), "goal.frame"),
    ("odom goal without pose", "Plan",
     lambda: _plan([obs(1.0, pose=False)], g=goal(frame=pb.FRAME_ODOM)), "goal.frame"),
    ("horizon beyond H", "Plan", lambda: _plan(options=pb.PlanOptions(horizon=H + 1)), "options.horizon"),
    ("bad gamma", "Plan", lambda: _plan(options=pb.PlanOptions(weights=pb.CostWeights(gamma=1.5))),
     "options.weights"),
    ("negative budget", "Plan", lambda: _plan(options=pb.PlanOptions(budget_ms=-1)), "options.budget_ms"),
    ("empty path", "FollowPath", lambda: pb.FollowPathRequest(history=history()), "path"),
    ("path too long", "FollowPath",
     lambda: pb.FollowPathRequest(history=history(), path=[pb.Point2D(x=0.01 * i) for i in range(1001)]), "path"),
    ("NaN waypoint", "FollowPath",
     lambda: pb.FollowPathRequest(history=history(), path=[pb.Point2D(x=1), pb.Point2D(y=float("nan"))]),
     "path[1].y"),
    ("unknown mode", "FollowPath",
     lambda: pb.FollowPathRequest(history=history(), path=[pb.Point2D(x=1)], mode=99), "mode"),
    ("negative omega", "FollowPath",
     lambda: pb.FollowPathRequest(history=history(), path=[pb.Point2D(x=1)], omega=-1), "omega"),
    ("odom path without pose", "FollowPath",
     lambda: pb.FollowPathRequest(history=[obs(1.0, pose=False)], path=[pb.Point2D(x=1)], frame=pb.FRAME_ODOM),
     "frame"),
    ("too many steps", "Imagine",
     lambda: pb.ImagineRequest(history=history(), actions=[pb.Velocity()] * 65), "steps"),
    ("no actions", "Imagine", lambda: pb.ImagineRequest(history=history()), "actions"),
    ("unknown format", "Imagine",
     lambda: pb.ImagineRequest(history=history(), actions=[pb.Velocity()], format=42), "format"),
]


def _call(srv, rpc, req):
    fn = getattr(srv.stub, rpc)
    if rpc == "Imagine":
        return list(fn(req, timeout=TIMEOUT))
    return fn(req, timeout=TIMEOUT)


@pytest.mark.parametrize("case,rpc,make,field", INVALID, ids=[c[0] for c in INVALID])
def test_invalid_argument_names_the_field(srv, case, rpc, make, field):
    with pytest.raises(grpc.RpcError) as e:
        _call(srv, rpc, make())
    assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT, e.value.details()
    assert field in e.value.details()


def test_oversize_message_and_server_still_serves(srv):
    big = np.zeros((1000, 1000, 3), np.uint8).tobytes()  # 3 MB > the fixture's 2 MiB limit
    hist = [pb.Observation(stamp=1.0, image=pb.Image(raw=pb.RawImage(height=1000, width=1000, rgb=big)))]
    with pytest.raises(grpc.RpcError) as e:
        srv.stub.Plan(_plan(hist), timeout=TIMEOUT)
    assert e.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
    # After every refusal above, the server still plans.
    check_plan(srv.stub.Plan(_plan(), timeout=TIMEOUT), "dlp")
    assert srv.health() == health_pb2.HealthCheckResponse.SERVING


def test_internal_error_has_request_id(srv, model, caplog):
    def boom(fn):
        def failing(*a, **kw):
            raise RuntimeError("simulated device failure")
        return failing

    with caplog.at_level(logging.ERROR, logger="hydra_server"), patched(model, "encode_history", boom):
        with pytest.raises(grpc.RpcError) as e:
            srv.stub.Plan(_plan(), timeout=TIMEOUT)
    assert e.value.code() == grpc.StatusCode.INTERNAL
    m = re.fullmatch(r"internal error \(request id ([0-9a-f]{12})\)", e.value.details())
    assert m, e.value.details()
    assert "simulated" not in e.value.details()
    assert any(m.group(1) in r.getMessage() and r.exc_info for r in caplog.records)
    check_plan(srv.stub.Plan(_plan(), timeout=TIMEOUT), "dlp")


# --- server machinery --------------------------------------------------------------------------------
def test_queue_full_is_resource_exhausted():
    model = tiny_model(1)
    s = ServerThread(model, max_queue=1)
    try:
        with patched(model, "encode_history", slow(0.3)):
            futures = [s.stub.Plan.future(_plan(options=pb.PlanOptions(iterations=1, candidates=2)), timeout=TIMEOUT)
                       for _ in range(5)]
            codes = []
            for f in futures:
                try:
                    f.result()
                    codes.append(grpc.StatusCode.OK)
                except grpc.RpcError as e:
                    codes.append(e.code())
        assert grpc.StatusCode.OK in codes and grpc.StatusCode.RESOURCE_EXHAUSTED in codes
        assert set(codes) <= {grpc.StatusCode.OK, grpc.StatusCode.RESOURCE_EXHAUSTED}
    finally:
        s.close()


def test_an_idle_worker_decodes_the_request_a_busy_one_has_it_decoded(monkeypatch):
    """A request to an idle worker is decoded on the worker as its job starts (no hop to the decode
    pool and back); one that arrives while a plan runs is decoded on the pool meanwhile. Either
    way the reply counts the decode as image_decode_ms, not as model time."""
    from hydra_server.serving import wire

    threads = []
    original = wire.decode_plan_request

    def recording(*args):
        threads.append(threading.current_thread().name)
        return original(*args)

    monkeypatch.setattr(wire, "decode_plan_request", recording)
    model = tiny_model(2)
    s = ServerThread(model)

    def wait_idle():  # the previous job (the warm-up's, a plan's) has ended, not only replied
        end = time.monotonic() + TIMEOUT
        while not s.server.worker.idle and time.monotonic() < end:
            time.sleep(0.01)

    try:
        wait_idle()
        check_plan(s.stub.Plan(_plan(options=FAST), timeout=TIMEOUT), "dlp")
        assert threads == ["hydra-model-worker"]
        wait_idle()
        running = threading.Event()

        def held(fn):
            def wrapped(*a, **kw):
                running.set()
                time.sleep(0.5)
                return fn(*a, **kw)
            return wrapped

        with patched(model, "encode_history", held):
            first = s.stub.Plan.future(_plan(options=FAST), timeout=TIMEOUT)
            assert running.wait(TIMEOUT)  # the first plan is running (a fixed sleep races a loaded CPU)
            second = s.stub.Plan.future(_plan(options=FAST), timeout=TIMEOUT)
            replies = [first.result(), second.result()]
        assert threads[1] == "hydra-model-worker" and threads[2].startswith("hydra-decode")
        for r in replies:
            check_plan(r, "dlp")
            assert r.timing.image_decode_ms > 0
    finally:
        s.close()


def test_health_and_drain():
    model = tiny_model(2)
    s = ServerThread(model, warm_up=False, reflection=False)
    try:
        assert s.health() == health_pb2.HealthCheckResponse.NOT_SERVING
        assert s.health("hydra.v1.HydraPlanner") == health_pb2.HealthCheckResponse.NOT_SERVING
        s.call(s.server.warm_up())
        assert s.health() == health_pb2.HealthCheckResponse.SERVING
        assert s.health("hydra.v1.HydraPlanner") == health_pb2.HealthCheckResponse.SERVING
        # An open Drive session ends with UNAVAILABLE once draining begins.
        release = threading.Event()

        def requests():
            yield pb.DriveRequest(goal=goal())
            yield pb.DriveRequest(observation=obs(1.0))
            release.wait(TIMEOUT)  # does not half-close: the server must end the session itself

        stream = s.stub.Drive(requests(), timeout=TIMEOUT)
        check_plan(next(stream).plan, "dlp", stamp=1.0)
        s.call(s.server.begin_drain())
        with pytest.raises(grpc.RpcError) as e:
            next(stream)
        release.set()
        assert e.value.code() == grpc.StatusCode.UNAVAILABLE
        assert s.health() == health_pb2.HealthCheckResponse.NOT_SERVING
        with pytest.raises(grpc.RpcError) as e:
            s.stub.Plan(_plan(), timeout=TIMEOUT)
        assert e.value.code() == grpc.StatusCode.UNAVAILABLE
    finally:
        s.close()


def test_reflection_lists_the_service(srv):
    stub = reflection_pb2_grpc.ServerReflectionStub(srv.channel)
    responses = stub.ServerReflectionInfo(iter([reflection_pb2.ServerReflectionRequest(list_services="")]),
                                          timeout=TIMEOUT)
    names = [s.name for r in responses for s in r.list_services_response.service]
    assert "hydra.v1.HydraPlanner" in names and "grpc.health.v1.Health" in names


def test_metrics_exposition(srv):
    srv.stub.Plan(_plan(), timeout=TIMEOUT)
    text = srv.server.metrics.exposition().decode()
    assert re.search(r'hydra_request_duration_seconds_count\{code="OK",rpc="Plan"\} [1-9]', text)
    assert 'hydra_request_duration_seconds_count{code="INVALID_ARGUMENT",rpc="Plan"}' in text
    for stage in ("queue", "image_decode", "vae", "encode", "search", "decode"):
        assert f'hydra_plan_stage_duration_seconds_count{{stage="{stage}"}}' in text
    for name in ("hydra_queue_depth", "hydra_requests_in_flight", "hydra_drive_sessions_active",
                 "hydra_observations_dropped_total", "hydra_model_info{", "hydra_candidates_evaluated_total"):
        assert name in text
    assert re.search(r"hydra_observations_dropped_total [1-9]", text)


def test_metrics_http_endpoint_and_budget_violations():
    s = ServerThread(tiny_model(3), metrics_port=0, reflection=False, latency_budget_ms=0.001)
    try:
        s.stub.GetModelInfo(pb.GetModelInfoRequest(), timeout=TIMEOUT)
        s.stub.Plan(_plan(), timeout=TIMEOUT)
        port = s.server.metrics_port
        body = urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=5).read().decode()
        assert 'hydra_request_duration_seconds_count{code="OK",rpc="GetModelInfo"} 1.0' in body
        assert 'hydra_latency_budget_violations_total{robot="other",rpc="Plan"} 1.0' in body
        assert 'hydra_latency_budget_violations_total{robot="other",rpc="FollowPath"} 0.0' in body
        assert 'preset="tiny"' in body and 'trained="true"' in body
    finally:
        s.close()


# --- CLI ---------------------------------------------------------------------------------------------
def test_cli_loads_a_checkpoint(tmp_path):
    model = tiny_model(4)
    path = save_checkpoint(model, tmp_path / "tiny.safetensors", {
        "dataset": "synthetic", "command": "hydra-train --data /home/alice/robot_data --out /srv/runs/r1.safetensors",
        "data": '{"dirs": ["/home/alice/robot_data"], "speed": "0.8 m/s", "split": "1/2"}'})
    loaded = loading.load_model(str(path), "cpu")
    assert loaded.trained is True and loaded.device == "cpu"
    assert loaded.metadata["dataset"] == "synthetic" and "model_config" not in loaded.metadata
    # The training machine's folders never reach a client; file names and units stay.
    assert loaded.metadata["command"] == "hydra-train --data robot_data --out r1.safetensors"
    assert loaded.metadata["data"] == '{"dirs": ["robot_data"], "speed": "0.8 m/s", "split": "1/2"}'
    for a, b in zip(model.state_dict().values(), loaded.model.state_dict().values()):
        assert torch.equal(a, b)
    s = ServerThread(loaded.model, trained=loaded.trained, checkpoint_metadata=loaded.metadata, reflection=False)
    try:
        info = s.stub.GetModelInfo(pb.GetModelInfoRequest(), timeout=TIMEOUT)
        assert info.trained and info.checkpoint_metadata["dataset"] == "synthetic"
        check_plan(s.stub.Plan(_plan(), timeout=TIMEOUT), "dlp")
    finally:
        s.close()


def test_cli_preset_is_untrained_and_demo_not_shipped(caplog):
    with caplog.at_level(logging.WARNING, logger="hydra_server"):
        loaded = loading.load_model("preset:tiny", "cpu")
    assert loaded.trained is False and loaded.model.config.name == "tiny"
    assert any(r.levelno == logging.WARNING and "untrained" in r.getMessage().lower() for r in caplog.records)
    if not loading.DEMO_CHECKPOINT.exists():
        with pytest.raises(loading.ModelLoadError, match="not shipped yet.*preset:small"):
            loading.load_model("demo", "cpu")
    else:  # the shipped file itself names no folder of the machine that trained it
        from hydra_server.model.checkpoint import ABSOLUTE_PATH, read_checkpoint_metadata

        raw = read_checkpoint_metadata(loading.DEMO_CHECKPOINT)
        assert [k for k, v in raw.items() if ABSOLUTE_PATH.search(v)] == []
    with pytest.raises(loading.ModelLoadError, match="unknown preset"):
        loading.load_model("preset:nope", "cpu")
    with pytest.raises(loading.ModelLoadError, match="not found"):
        loading.load_model("/nonexistent/model.safetensors", "cpu")


def test_cli_serves_and_exits_cleanly_on_sigterm():
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([os.getcwd(), os.environ.get("PYTHONPATH", "")])}
    proc = subprocess.Popen([sys.executable, "-m", "hydra_server.serving.cli", "--checkpoint", "preset:tiny",
                             "--device", "cpu", "--port", "0", "--metrics-port", "0", "--grace", "1"],
                            stderr=subprocess.PIPE, text=True, env=env)
    try:
        port, lines = None, []
        deadline = time.monotonic() + 60
        while port is None and time.monotonic() < deadline:
            line = proc.stderr.readline()
            if not line:
                break
            lines.append(line)
            m = re.search(r"hydra-server ready: .* port (\d+)", line)
            port = int(m.group(1)) if m else None
        assert port, "".join(lines)
        assert any("RANDOM weights" in x for x in lines)
        with grpc.insecure_channel(f"127.0.0.1:{port}") as ch:
            info = pbg.HydraPlannerStub(ch).GetModelInfo(pb.GetModelInfoRequest(), timeout=TIMEOUT)
            assert info.trained is False
        proc.send_signal(signal.SIGTERM)
        _, rest = proc.communicate(timeout=30)  # drains stderr so the server never blocks on a full pipe
        assert proc.returncode == 0, rest
        assert "draining" in rest
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
        proc.stderr.close()


def test_drive_robot_frame_goal_stays_put_as_the_robot_moves(srv):
    first = threading.Event()

    def requests():
        yield pb.DriveRequest(config=pb.DriveConfig(options=pb.PlanOptions(iterations=1, candidates=3)))
        yield pb.DriveRequest(observation=obs(1.0, x=0.0))
        yield pb.DriveRequest(goal=goal(2.0, 0.0))  # 2 m ahead of the robot at odom x = 0
        first.wait(TIMEOUT)
        yield pb.DriveRequest(observation=obs(1.25, x=1.0))  # the robot drove 1 m

    out = []
    for r in srv.stub.Drive(requests(), timeout=TIMEOUT):
        out.append(r)
        first.set()
    assert [r.plan.observation_stamp for r in out] == [1.0, 1.25]
    for r, target in zip(out, ([2.0, 0.0], [1.0, 0.0])):
        assert r.plan.cost_terms["geo"] == pytest.approx(_winner_geo(r.plan, target), abs=1e-4)


def test_plan_call_deadline_bounds_the_search(srv, model):
    opts = pb.PlanOptions(iterations=64, candidates=4)
    with patched(model, "decode_intents", slow(0.02)):  # >= 20 ms per iteration: 64 would take > 1.2 s
        t0 = time.perf_counter()
        r = srv.stub.Plan(pb.PlanRequest(history=history(), goal=goal(), options=opts), timeout=0.6)
        elapsed = time.perf_counter() - t0
    assert 1 <= r.iterations_done < 64 and elapsed < 0.6


def test_reply_reserve_adapts_to_a_slow_decode():
    # A device whose winner decode takes 0.25 s: the fixed reserve (10 % of the call, <= 50 ms)
    # would leave no time for it, and every call would end DEADLINE_EXCEEDED. The reserve learns
    # the tail from the plans before, so the search stops early and the reply makes it.
    model = tiny_model(4)
    s = ServerThread(model)
    try:
        opts = pb.PlanOptions(iterations=64, candidates=4)
        with patched(model, "decode_intents", slow(0.02)), patched(model, "flow_decode_pose", slow(0.25)):
            s.stub.Plan(pb.PlanRequest(history=history(), goal=goal(), options=FAST), timeout=TIMEOUT)  # learns it
            for _ in range(2):
                r = s.stub.Plan(pb.PlanRequest(history=history(), goal=goal(), options=opts), timeout=1.0)
                assert 1 <= r.iterations_done < 64
    finally:
        s.close()


# --- units: wire and worker ------------------------------------------------------------------------
def test_decode_image_policy():
    from hydra_server.serving.wire import WireError, decode_image

    ok, prog = cv2.imencode(".jpg", np.zeros((30, 40, 3), np.uint8), [cv2.IMWRITE_JPEG_PROGRESSIVE, 1])
    for data in (jpeg(40, 30), jpeg(30, 40), prog.tobytes(), png(16, 16)):  # 4:3 either way; SOF2; PNG
        img = decode_image(pb.Image(encoded=data), 16, "img")
        # uint8: the decode pool runs no torch kernel (the planner scales to [0, 1] on the worker)
        assert img.shape == (3, 16, 16) and img.dtype == torch.uint8
    red = np.zeros((8, 8, 3), np.uint8)
    red[..., 0] = 255  # RGB order on the wire
    img = decode_image(pb.Image(raw=pb.RawImage(height=8, width=8, rgb=red.tobytes())), 16, "img")
    assert bool((img[0] == 255).all()) and int(img[1:].max()) == 0
    ok, red_png = cv2.imencode(".png", red[..., ::-1].copy())  # OpenCV writes BGR
    assert torch.equal(decode_image(pb.Image(encoded=red_png.tobytes()), 16, "img"), img)
    for bad, msg in ((jpeg(41, 30), "aspect"), (jpeg(16, 4), "aspect"), (jpeg()[:40], "undecodable"),
                     (_bad_png_header(4097), "4096"), (b"GIF89a", "JPEG or PNG"), (b"", "JPEG or PNG")):
        with pytest.raises(WireError, match=msg) as e:
            decode_image(pb.Image(encoded=bad), 16, "x.image")
        assert e.value.field == "x.image.encoded"
    with pytest.raises(WireError, match="neither"):
        decode_image(pb.Image(), 16, "x.image")


def test_history_padding_masks_and_frames():
    from hydra_server.serving.wire import build_history, decode_history

    hist = [pb.Observation(stamp=1.0, pose=pb.Pose2D(x=1.0, y=2.0, yaw=0.0)),
            pb.Observation(stamp=2.0, pose=pb.Pose2D(x=1.0, y=3.0, yaw=math.pi / 2),
                           last_action=pb.Velocity(v=1.0, w=0.5), image=pb.Image(encoded=jpeg()))]
    h = build_history(decode_history(hist, 16, K), 16, K)
    assert h.images.shape == (K, 3, 16, 16) and h.poses.shape == (K, 3) and h.actions.shape == (K, 2)
    assert h.image_valid.tolist() == [False, False, True]
    assert h.pose_valid.tolist() == [False, True, True]
    assert h.action_valid.tolist() == [False, False, True]
    # The newest pose is the origin; the older one (1 m behind, facing +y) is at x = -1, yaw -pi/2.
    assert torch.allclose(h.poses[2], torch.zeros(3), atol=1e-6)
    assert torch.allclose(h.poses[1], torch.tensor([-1.0, 0.0, -math.pi / 2]), atol=1e-5)
    assert torch.equal(h.poses[0], torch.zeros(3)) and h.images[:2].abs().max() == 0
    assert torch.allclose(h.actions[2], torch.tensor([1.0, 0.5]))
    # Newest pose missing: the robot frame is unknown, so every pose is masked.
    hist[1].ClearField("pose")
    h = build_history(decode_history(hist, 16, K), 16, K)
    assert not h.pose_valid.any()


def test_float_array_and_response_packing():
    from hydra_server.planning.types import Plan
    from hydra_server.serving.wire import float_array, plan_response

    a = np.arange(6, dtype=np.float64).reshape(3, 2)
    fa = float_array(a)
    assert list(fa.shape) == [3, 2] and fa.data == a.astype("<f4").tobytes()
    plan = Plan("dlp", np.zeros((0, 2), np.float32), np.zeros((0, 3), np.float32), {}, np.zeros((0, 0, 3)),
                np.zeros(0), np.zeros(0), np.zeros(0), 0, 1)
    with pytest.raises(RuntimeError):  # never an empty success
        plan_response(plan, observation_stamp=1.0, request_id="x", timing_ms={})


def test_run_in_fresh_thread_returns_raises_and_ends_its_thread():
    from hydra_server.serving.worker import run_in_fresh_thread

    seen = []

    def work(x, *, y):
        seen.append(threading.current_thread())
        return x + y

    assert run_in_fresh_thread(work, 2, y=3) == 5
    assert seen[0] is not threading.current_thread() and not seen[0].is_alive()
    with pytest.raises(ValueError, match="bad load"):
        run_in_fresh_thread(lambda: (_ for _ in ()).throw(ValueError("bad load")))


def test_worker_queue_skip_and_stop():
    from hydra_server.serving.worker import DeadlineExpired, ModelWorker, QueueFull, WorkerStopped

    async def scenario():
        depths = []
        w = ModelWorker(max_queue=2, on_depth=depths.append)
        ran = []
        gate = threading.Event()

        def blocker(job):
            gate.wait(5)
            ran.append("blocker")
            return job.remaining()

        assert w.idle
        first = w.submit(blocker)
        await asyncio.sleep(0.05)  # the worker has taken it: the queue is empty again
        assert not w.idle, "running"
        expired = w.submit(lambda job: ran.append("expired"), deadline=time.monotonic() + 0.01)
        cancelled = w.submit(lambda job: ran.append("cancelled"))
        with pytest.raises(QueueFull):
            w.submit(lambda job: None)
        cancelled.cancel()
        await asyncio.sleep(0.05)  # the expired job's deadline passes while it waits
        gate.set()
        done = await first
        assert done.value == math.inf and done.queue_seconds < 0.05 and done.run_seconds >= 0.04
        with pytest.raises(DeadlineExpired):
            await expired
        late = await w.submit(lambda job: 42)
        assert late.value == 42
        await asyncio.sleep(0.05)
        assert w.idle
        assert ran == ["blocker"], "skipped jobs never run"
        await w.stop(timeout=5)
        with pytest.raises(WorkerStopped):
            w.submit(lambda job: None)
        assert max(depths) == 2 and depths[-1] == 0

    asyncio.run(scenario())
