"""HydraClient and DriveSession against a fake in-process hydra.v1 server (no model, no torch use).

The fake server answers every Drive observation with a constant-velocity plan stamped with that
observation, so the client's streaming, sanity checks, deadman and reconnection can be tested
quickly and deterministically. The real server is exercised in test_client_server.py.
"""
import inspect
import re
import threading
import time
from concurrent import futures
from dataclasses import replace

import grpc
import numpy as np
import pytest

from hydra_client import (
    BlendOptions,
    Deadman,
    DriveOptions,
    DriveSession,
    DriveTarget,
    HydraClient,
    HydraError,
    LinkOptions,
    RecordOptions,
    observation,
)
from hydra_client._proto import hydra_pb2 as pb
from hydra_client._proto import hydra_pb2_grpc as pb_grpc
from hydra_client.drive_options import drive_settings
from hydra_client.messages import pack_array

H, DT, V = 12, 0.25, 0.5


def plan_msg(stamp, v=V, w=0.0, h=H, valid_until=None, straight_poses=False):
    poses = np.zeros((h, 3))
    if straight_poses:  # the path the commands drive (w = 0): along +x at v
        poses[:, 0] = v * DT * np.arange(1, h + 1)
    return pb.PlanResponse(
        actions=pack_array(np.tile([v, w], (h, 1))), poses=pack_array(poses), dt=DT,
        observation_stamp=stamp, valid_until=stamp + h * DT if valid_until is None else valid_until,
        planner="dlp", request_id=f"req-{stamp:.3f}", iterations_done=3, iterations_requested=3)


class FakePlanner(pb_grpc.HydraPlannerServicer):
    def __init__(self):
        self.streams = []  # one list of DriveRequests per Drive stream
        self.extra = []    # DriveResponses to send after the next plan (for sanity tests)
        self.delay = 0.0
        self.straight_poses = False  # Drive plans carry the straight path their commands drive
        self.lock = threading.Lock()

    def Plan(self, request, context):
        if not request.history:
            context.abort(grpc.StatusCode.INVALID_ARGUMENT, "history: needs at least one observation")
        time.sleep(self.delay)
        return plan_msg(request.history[-1].stamp, v=request.goal.pose.x)

    def FollowPath(self, request, context):
        m = plan_msg(request.history[-1].stamp, v=float(len(request.path)))
        m.planner = "cfg" if request.mode == pb.FOLLOW_MODE_CFG else "sampling"
        return m

    def Imagine(self, request, context):
        n = request.steps or len(request.actions)
        img = np.full((16, 16, 3), 7, np.uint8)
        for k in range(1, n + 1):
            yield pb.ImaginedFrame(step=k, stamp=request.history[-1].stamp + k * DT,
                                   image=pb.Image(raw=pb.RawImage(height=16, width=16, rgb=img.tobytes())),
                                   pose=pb.Pose2D(x=0.1 * k), c_vq=0.01 * k, c_ent=1.0)

    def GetModelInfo(self, request, context):
        return pb.ModelInfo(preset="fake", dt=DT, rate_hz=4.0, context_length=8, horizon=H, image_size=16,
                            planners=["dlp"], follow_modes=["cfg", "sampling"], proto_version="hydra.v1")

    def Drive(self, request_iterator, context):
        log = []
        with self.lock:
            self.streams.append(log)
        n = 0
        for req in request_iterator:
            log.append(req)
            if req.WhichOneof("update") != "observation":
                continue
            n += 1
            yield pb.DriveResponse(plan=plan_msg(req.observation.stamp, straight_poses=self.straight_poses),
                                   observations_received=n)
            with self.lock:
                extra, self.extra = self.extra, []
            for e in extra:
                yield e


def start_server(servicer, port=0):
    server = grpc.server(futures.ThreadPoolExecutor(max_workers=8))
    pb_grpc.add_HydraPlannerServicer_to_server(servicer, server)
    port = server.add_insecure_port(f"127.0.0.1:{port}")
    server.start()
    return server, port


@pytest.fixture
def fake():
    servicer = FakePlanner()
    server, port = start_server(servicer)
    yield servicer, server, port
    server.stop(0)


def history(n=3, t0=None):
    t0 = time.monotonic() if t0 is None else t0
    return [observation(t0 - (n - 1 - i) * DT, np.zeros((16, 16, 3), np.uint8), (0.1 * i, 0, 0), (V, 0))
            for i in range(n)]


# --- unary and server-streaming calls ---------------------------------------------------------
def test_unary_calls_and_imagine(fake):
    servicer, _, port = fake
    with HydraClient(f"127.0.0.1:{port}", timeout=2.0) as c:
        hist = history()
        p = c.plan(hist, goal_xy=(0.7, 0.0), iterations=3, seed=1)
        assert p.actions.shape == (H, 2) and p.actions[0, 0] == pytest.approx(0.7)
        assert p.observation_stamp == hist[-1].stamp and p.request_id.startswith("req-")
        fp = c.follow_path(hist, path=[[0.5, 0.0], [1.0, 0.0], [1.5, 0.1]], mode="cfg")
        assert fp.planner == "cfg" and fp.actions[0, 0] == pytest.approx(3.0)
        frames = list(c.imagine(hist, np.tile([0.5, 0.0], (4, 1)), steps=3, format="raw"))
        assert [f.step for f in frames] == [1, 2, 3]
        assert frames[0].image.shape == (16, 16, 3) and frames[0].image.dtype == np.uint8
        assert frames[2].stamp == pytest.approx(hist[-1].stamp + 3 * DT)
        info = c.model_info()
        assert info.preset == "fake" and info.horizon == H and info.follow_modes == ("cfg", "sampling")


def test_errors_and_deadlines_become_hydra_errors(fake):
    servicer, _, port = fake
    with HydraClient(f"127.0.0.1:{port}", timeout=0.3) as c:
        with pytest.raises(ValueError, match="history"):
            c.plan([], goal_xy=(1, 0))  # refused client-side, before the wire
        with pytest.raises(ValueError, match="path"):
            c.follow_path(history())
        servicer.delay = 1.0
        t = time.monotonic()
        with pytest.raises(HydraError) as ei:
            c.plan(history(), goal_xy=(1, 0))
        assert ei.value.code == grpc.StatusCode.DEADLINE_EXCEEDED and time.monotonic() - t < 0.9
        with pytest.raises(HydraError) as ei:
            c.plan(history(), goal_xy=(1, 0), timeout=0.05)
        assert ei.value.code_name == "DEADLINE_EXCEEDED"
    with HydraClient("127.0.0.1:1", timeout=0.5) as c:  # nothing listens there
        with pytest.raises(HydraError) as ei:
            c.model_info()
        assert ei.value.code_name in ("UNAVAILABLE", "DEADLINE_EXCEEDED")


# --- Drive ------------------------------------------------------------------------------------
def run_robot(session, seconds, rate=40.0, send_every=4, t_stop=None):
    """A robot control loop: observations at rate/send_every, commands at ``rate``.
    Returns [(t, v, w)]."""
    out = []
    i = 0
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        now = time.monotonic()
        if i % send_every == 0:
            session.send_observation(observation(now, None, (0.0, 0.0, 0.0), (V, 0.0)))
        v, w = session.command(now)
        out.append((now, v, w))
        i += 1
        time.sleep(1 / rate)
    return out


def test_drive_session_streams_config_goal_and_produces_commands(fake):
    servicer, _, port = fake
    with HydraClient(f"127.0.0.1:{port}") as c:
        s = c.drive(goal_xy=(3.0, 1.0), planner="dlp", iterations=2, robot_id="jackal-1")
        try:
            trace = run_robot(s, 1.0)
            assert trace[-1][1] == pytest.approx(V) and trace[-1][2] == pytest.approx(0.0)
            st = s.stats()
            assert st.plans_accepted >= 3 and st.connected and st.reconnects == 0
            assert st.last_plan_age is not None and st.last_plan_age < 0.5
            log = servicer.streams[0]
            assert log[0].WhichOneof("update") == "config" and log[0].config.options.iterations == 2
            assert log[0].config.robot_id == "jackal-1" and log[0].config.options.omit_candidates
            assert log[1].WhichOneof("update") == "goal" and log[1].goal.frame == pb.FRAME_ODOM
            s.set_path([[1.0, 0.0], [2.0, 0.0]], mode="cfg")
            run_robot(s, 0.3)
            kinds = [r.WhichOneof("update") for r in servicer.streams[0]]
            assert "path" in kinds[2:]
        finally:
            s.close()
        assert s.closed
        # After close the command ramps down; it is zero at the latest one ramp later.
        t = time.monotonic()
        assert s.command(t + 1.0) == (0.0, 0.0)


def test_drive_takes_its_settings_as_dataclasses_or_as_flat_keywords(fake):
    servicer, _, port = fake
    flat = {"goal_xy": (3.0, 1.0), "goal_frame": "robot", "planner": "cem", "iterations": 2,
            "weights": {"img": 0.5}, "seed": 7, "backoff_initial": 0.05, "backoff_max": 0.2, "replay": 2,
            "m": 0.0, "max_chunks": 3}
    grouped = {"target": DriveTarget(goal_xy=(3.0, 1.0), goal_frame="robot"),
               "options": DriveOptions(planner="cem", iterations=2, weights={"img": 0.5}),
               "seed": 7,  # a flat keyword over its group's dataclass
               "link": LinkOptions(backoff_initial=0.05, backoff_max=0.2, replay=2),
               "blend": BlendOptions(m=0.0, max_chunks=3)}
    with HydraClient(f"127.0.0.1:{port}") as c:
        for kw in (flat, grouped):
            s = c.drive(**kw)
            try:
                s.send_observation(observation(time.monotonic(), None, (0.0, 0.0, 0.0), (V, 0.0)))
                assert s.wait_for_plan(2.0) is not None and s.blender_m == 0.0
            finally:
                s.close()
    a, b = servicer.streams
    assert a[:2] == b[:2]  # the same DriveConfig and goal on the wire
    assert a[0].config.options.planner == pb.PLANNER_CEM and a[0].config.options.seed == 7
    assert a[0].config.options.weights.img == 0.5 and a[1].goal.frame == pb.FRAME_ROBOT


def test_flat_keywords_fold_into_their_dataclass(tmp_path):
    clock = time.monotonic
    out = drive_settings({"goal_xy": (1.0, 0.0), "planner": "cem", "backoff_max": 1.0, "m": 0.0,
                          "record": tmp_path / "x.mcap", "record_queue": 4, "clock": clock, "start": False})
    assert out == {"target": DriveTarget(goal_xy=(1.0, 0.0)), "options": DriveOptions(planner="cem"),
                   "link": LinkOptions(backoff_max=1.0), "blend": BlendOptions(m=0.0),
                   "record": RecordOptions(tmp_path / "x.mcap", queue=4), "clock": clock, "start": False}
    rec = RecordOptions(tmp_path / "y.mcap")
    assert drive_settings({"record": rec, "record_max_mb": 1}) == {"record": replace(rec, max_mb=1)}
    assert drive_settings({"record": rec}) == {"record": rec}
    assert len(inspect.signature(DriveSession).parameters) <= 15


def test_drive_settings_are_validated_naming_the_field(tmp_path):
    for make, field in [
        (lambda: DriveTarget(goal_xy=(1.0, 0.0), path=[[1.0, 0.0]]), "path"),
        (lambda: DriveTarget(goal_xy=(1.0,)), "goal_xy"),
        (lambda: DriveTarget(path=[[1.0, 0.0]], mode="fast"), "mode"),
        (lambda: DriveOptions(planner="astar"), "planner"),
        (lambda: DriveOptions(iterations=0), "iterations"),
        (lambda: LinkOptions(backoff_initial=0), "backoff_initial"),
        (lambda: LinkOptions(replay=-1), "replay"),
        (lambda: LinkOptions(stall_timeout=0), "stall_timeout"),
        (lambda: BlendOptions(max_chunks=0), "max_chunks"),
        (lambda: BlendOptions(m=float("nan")), "m"),
        (lambda: RecordOptions(tmp_path / "run.bag"), "record"),
        (lambda: RecordOptions(max_files=0), "record_max_files"),
        (lambda: drive_settings({"options": "cem", "seed": 1}), "options"),
        (lambda: DriveSession(None, link="fast", start=False), "link"),
    ]:
        with pytest.raises(ValueError, match=f"^{re.escape(field)}[:/]"):
            make()


def test_drive_session_tracks_the_plans_paths_when_given_the_pose(fake):
    servicer, _, port = fake
    servicer.straight_poses = True
    with HydraClient(f"127.0.0.1:{port}") as c:
        s = c.drive(goal_xy=(3.0, 0.0))
        try:
            run_robot(s, 0.6)
            now = time.monotonic()
            # Plans are anchored at the pose their observation carried, (0, 0, 0): the path runs
            # along +x. On it, the tracker drives along it (a little faster than the plan: this
            # robot never moved, so it is behind the plan's schedule); 20 cm to its right it
            # steers left, back onto it; the action chunks alone cannot see the drift.
            v, w = s.command(now, pose=(0.02, 0.0, 0.0))
            assert V * 0.8 < v < V * 2 and abs(w) < 0.05
            v, w = s.command(now, pose=(0.02, -0.2, 0.0))
            assert w > 0.3
            assert s.command(now) == pytest.approx((V, 0.0))
        finally:
            s.close()


def test_stale_and_late_plans_are_never_executed(fake):
    servicer, _, port = fake
    with HydraClient(f"127.0.0.1:{port}") as c:
        s = c.drive(goal_xy=(3.0, 0.0))
        try:
            t0 = time.monotonic()
            servicer.extra = [
                pb.DriveResponse(plan=plan_msg(t0 - 1.0, v=-9.0)),  # older than the plan just sent
                pb.DriveResponse(plan=plan_msg(t0, v=-7.0, valid_until=t0 - 0.5)),  # arrives expired
            ]
            s.send_observation(observation(t0, pose=(0, 0, 0)))
            deadline = time.monotonic() + 2.0
            while s.stats().plans_received < 3 and time.monotonic() < deadline:
                time.sleep(0.01)
            st = s.stats()
            assert st.plans_accepted == 1 and st.plans_ignored_stale == 1 and st.plans_ignored_late == 1
            assert s.latest_plan.observation_stamp == t0
            v, _ = s.command()
            assert v == pytest.approx(V)
        finally:
            s.close()


def test_latest_wins_buffer_never_blocks_the_control_loop():
    # No server at all: send_observation and command must return at once regardless.
    with HydraClient("127.0.0.1:1") as c:
        s = c.drive(goal_xy=(1.0, 0.0), backoff_initial=0.05, backoff_max=0.2)
        try:
            t = time.monotonic()
            for i in range(200):
                s.send_observation(observation(t + i * 1e-3, np.zeros((32, 32, 3), np.uint8)))
                assert s.command(t + i * 1e-3) == (0.0, 0.0)
            assert time.monotonic() - t < 1.0
            st = s.stats()
            assert st.observations_superseded >= 150 and st.plans_received == 0
            with pytest.raises(ValueError, match="obs.stamp"):
                s.send_observation(observation(t))  # not increasing
            time.sleep(0.5)
            assert s.stats().reconnects >= 1  # kept retrying with backoff
            assert s.stats().last_error
        finally:
            s.close()


def test_server_loss_stops_the_robot_and_reconnect_resumes():
    servicer = FakePlanner()
    server, port = start_server(servicer)
    dm = Deadman(max_decel_v=1.0, max_decel_w=2.0, link_timeout=0.5)
    with HydraClient(f"127.0.0.1:{port}") as c:
        s = c.drive(goal_xy=(3.0, 0.0), deadman=dm, backoff_initial=0.05, backoff_max=0.3)
        try:
            trace = run_robot(s, 0.8)
            assert trace[-1][1] == pytest.approx(V)
            server.stop(0).wait(5)
            t_stop = time.monotonic()
            # Measured after the stop: a reply in flight may still have arrived during it.
            last_msg = t_stop - s.stats(t_stop).last_message_age
            trace = run_robot(s, 1.6)
            bound = dm.link_timeout + V / dm.max_decel_v  # link timeout, then the ramp
            assert all(v == 0.0 for t, v, _ in trace if t > last_msg + bound + 0.05)
            vs = [v for _, v, _ in trace]
            assert vs[-1] == 0.0 and all(b <= a + 1e-9 for a, b in zip(vs, vs[1:]))  # monotone ramp
            steps = [(b[1] - a[1]) / (b[0] - a[0]) for a, b in zip(trace, trace[1:])]
            assert min(steps) >= -dm.max_decel_v - 1e-6  # bounded deceleration per tick
            assert s.stats().deadman_stops == 1 and t_stop - last_msg < 0.5

            server, _ = start_server(servicer, port)  # same port
            trace = run_robot(s, 2.5)
            st = s.stats()
            assert st.reconnects >= 1 and trace[-1][1] == pytest.approx(V), st
            # The new stream re-sent config, goal and the replayed observations first.
            log = servicer.streams[-1]
            assert [r.WhichOneof("update") for r in log[:3]] == ["config", "goal", "observation"]
        finally:
            s.close()
            server.stop(0)


def test_plan_stamped_after_every_observation_sent_is_dropped(fake):
    # A bogus future stamp must not become "newest" and lock out every genuine later plan.
    servicer, _, port = fake
    with HydraClient(f"127.0.0.1:{port}") as c:
        s = c.drive(goal_xy=(3.0, 0.0))
        try:
            t0 = time.monotonic()
            servicer.extra = [pb.DriveResponse(plan=plan_msg(t0 + 1e6, v=-9.0))]
            s.send_observation(observation(t0, pose=(0, 0, 0)))
            assert wait_for(lambda: s.stats().plans_received >= 2)
            s.send_observation(observation(t0 + 0.05, pose=(0, 0, 0)))
            assert s.wait_for_plan(2.0, after=t0) is not None
            st = s.stats()
            assert st.plans_invalid == 1 and st.plans_accepted == 2 and "newer than any" in st.last_error
            assert s.command()[0] == pytest.approx(V)
        finally:
            s.close()


def test_robot_frame_goal_is_resent_in_odom_after_reconnect():
    servicer = FakePlanner()
    server, port = start_server(servicer)
    with HydraClient(f"127.0.0.1:{port}") as c:
        s = c.drive(backoff_initial=0.05, backoff_max=0.2)
        try:
            t0 = time.monotonic()
            s.send_observation(observation(t0, pose=(1.0, 2.0, np.pi / 2)))
            s.set_goal((3.0, 0.0), frame="robot")  # 3 m ahead of a robot facing +y at (1, 2)
            assert s.wait_for_plan(2.0) is not None
            server.stop(0).wait(5)
            server, _ = start_server(servicer, port)
            assert wait_for(lambda: len(servicer.streams) >= 2, 5.0)
            assert wait_for(lambda: any(r.WhichOneof("update") == "goal" for r in servicer.streams[-1]), 5.0)
            goal = next(r.goal for r in servicer.streams[-1] if r.WhichOneof("update") == "goal")
            assert goal.frame == pb.FRAME_ODOM
            assert (goal.pose.x, goal.pose.y) == (pytest.approx(1.0), pytest.approx(5.0))
        finally:
            s.close()
            server.stop(0)


def wait_for(pred, timeout=2.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.01)
    return pred()


class SilentPlanner(FakePlanner):
    def Drive(self, request_iterator, context):
        with self.lock:
            self.streams.append([])
        for _ in request_iterator:  # reads everything, never answers (a wedged server)
            pass
        return
        yield


def test_silent_stream_is_reopened_after_stall_timeout():
    servicer = SilentPlanner()
    server, port = start_server(servicer)
    try:
        with HydraClient(f"127.0.0.1:{port}") as c:
            s = c.drive(goal_xy=(1.0, 0.0), stall_timeout=0.3, backoff_initial=0.05, backoff_max=0.1)
            try:
                t = time.monotonic()
                s.send_observation(observation(t))
                assert wait_for(lambda: s.stats().reconnects >= 1 and len(servicer.streams) >= 2, 3.0), s.stats()
                assert wait_for(lambda: "no reply" in (s.stats().last_error or ""), 2.0), s.stats()
                assert s.command() == (0.0, 0.0)
            finally:
                s.close()
    finally:
        server.stop(0)
