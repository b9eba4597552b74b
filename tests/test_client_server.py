"""End to end: the real HydraClient against a real hydra-server (tiny model) on a free port.

The server runs on its own asyncio loop in a background thread (as in production); the client is
the robot-side library exactly as a robot uses it. Covers Plan, FollowPath, Imagine, GetModelInfo,
a Drive session producing commands, the deadman stopping the robot when the server dies mid-drive,
and the session reconnecting to a server restarted on the same port.

Skipped (not failed) where the server side is not installed: the robot-side install has no torch.
"""
import math
import threading
import time

import numpy as np
import pytest

pytest.importorskip("torch", reason="the server needs torch (the [server] extra)")
pytest.importorskip("hydra_server.serving.server", reason="hydra_server.serving.server is not available")

import torch  # noqa: E402

from hydra_client import Deadman, HydraClient, HydraError, ensemble, observation  # noqa: E402
from hydra_server.model.config import get_preset  # noqa: E402
from hydra_server.model.hydra import HydraModel  # noqa: E402
# A real server on its own event loop thread.
from hydra_server.testing.server_thread import ServerThread  # noqa: E402

TIMEOUT = 20.0  # generous deadlines: CI CPUs are slow, the tiny model is not the point here


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return HydraModel(get_preset("tiny")).eval()


@pytest.fixture(scope="module")
def served(model):
    srv = ServerThread(model)
    client = HydraClient(f"127.0.0.1:{srv.port}", timeout=TIMEOUT, robot_id="e2e")
    yield client, srv
    client.close()
    srv.stop()


def make_history(n, size, t_end=None, rng=None):
    rng = rng or np.random.default_rng(0)
    t_end = time.monotonic() if t_end is None else t_end
    return [observation(t_end - (n - 1 - i) * 0.25, rng.integers(0, 255, (size, size, 3), dtype=np.uint8),
                        (0.1 * i, 0.0, 0.0), (0.4, 0.0)) for i in range(n)]


# --- unary + Imagine ------------------------------------------------------------------------
def test_model_info(served):
    client, _ = served
    info = client.model_info()
    assert info.preset == "tiny" and info.proto_version == "hydra.v1"
    assert info.dt == pytest.approx(0.25) and info.rate_hz == pytest.approx(4.0)
    assert info.context_length == 3 and info.horizon == 4 and info.image_size == 16
    assert "dlp" in info.planners and set(info.follow_modes) >= {"cfg", "sampling"}


def test_plan(served):
    client, _ = served
    info = client.model_info()
    hist = make_history(info.context_length, info.image_size)
    p = client.plan(hist, goal_xy=(2.0, 0.5), iterations=2, candidates=4, seed=3)
    h = info.horizon
    assert p.actions.shape == (h, 2) and p.poses.shape == (h, 3) and np.all(np.isfinite(p.actions))
    assert p.dt == pytest.approx(info.dt) and p.observation_stamp == hist[-1].stamp
    assert p.valid_until == pytest.approx(hist[-1].stamp + h * p.dt)
    assert p.planner == "dlp" and p.request_id and p.iterations_requested == 2
    assert p.candidate_poses.ndim == 3 and p.candidate_poses.shape[0] == p.candidate_costs.shape[0] >= 1
    assert p.timing["total_ms"] > 0 and len(p.action_codes) == h
    # A goal image instead of a position, and a baseline planner
    p2 = client.plan(hist, goal_image=np.zeros((16, 16, 3), np.uint8), goal_visible=True, planner="mppi",
                     omit_candidates=True)
    assert p2.planner == "mppi" and p2.candidate_poses.shape[0] == 0


def test_follow_path(served):
    client, _ = served
    info = client.model_info()
    hist = make_history(info.context_length, info.image_size)
    path = np.stack([np.linspace(0.3, 3.0, 10), np.zeros(10)], 1)
    for mode in ("sampling", "cfg"):
        p = client.follow_path(hist, path=path, mode=mode, candidates=4)
        assert p.planner == mode and p.actions.shape == (info.horizon, 2)
    p = client.follow_path(hist, subgoal=(1.0, 0.2), mode="cfg", omega=1.5)
    assert p.actions.shape == (info.horizon, 2)


def test_imagine(served):
    client, _ = served
    info = client.model_info()
    hist = make_history(info.context_length, info.image_size)
    frames = list(client.imagine(hist, np.tile([0.5, 0.1], (3, 1)), nfe=2, format="png"))
    assert [f.step for f in frames] == [1, 2, 3]
    for f in frames:
        assert f.image.shape == (info.image_size, info.image_size, 3) and f.image.dtype == np.uint8
        assert f.pose.shape == (3,) and math.isfinite(f.c_vq) and math.isfinite(f.c_ent)
    assert frames[1].stamp == pytest.approx(hist[-1].stamp + 2 * info.dt)


def test_server_errors_surface_as_hydra_errors(served):
    client, _ = served
    hist = make_history(3, 16)
    with pytest.raises(HydraError) as ei:
        client.plan(hist, goal_xy=(5000.0, 0.0))  # 5 km: a unit or frame mistake
    assert ei.value.code_name == "INVALID_ARGUMENT" and "goal.pose" in ei.value.details
    with pytest.raises(HydraError) as ei:
        client.imagine(hist, np.zeros((2, 2)), nfe=10_000).__next__()
    assert ei.value.code_name == "INVALID_ARGUMENT" and "nfe" in ei.value.details


# --- Drive: commands, server loss, restart ----------------------------------------------------
class Robot:
    """A robot control loop in a thread: observations at 4 Hz, commands at 40 Hz, recorded."""

    def __init__(self, session, size):
        self.session, self.size = session, size
        self.trace = []  # (t, v, w)
        self.rng = np.random.default_rng(1)
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self.thread = threading.Thread(target=self._loop, daemon=True)
        self.thread.start()

    def _loop(self):
        i, x, cmd = 0, 0.0, (0.0, 0.0)
        while not self._stop.is_set():
            now = time.monotonic()
            if i % 10 == 0:
                img = self.rng.integers(0, 255, (self.size, self.size, 3), dtype=np.uint8)
                self.session.send_observation(observation(now, img, (x, 0.0, 0.0), cmd))
            cmd = self.session.command(now)
            x += cmd[0] * 0.025
            with self._lock:
                self.trace.append((now, cmd[0], cmd[1]))
            i += 1
            time.sleep(0.025)

    def since(self, t):
        with self._lock:
            return [r for r in self.trace if r[0] >= t]

    def stop(self):
        self._stop.set()
        self.thread.join(5)


def wait_until(pred, timeout):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.02)
    return pred()


def test_drive_stop_mid_drive_then_reconnect(model):
    srv = ServerThread(model)
    port = srv.port
    dm = Deadman(max_decel_v=1.0, max_decel_w=2.0, link_timeout=0.5)
    client = HydraClient(f"127.0.0.1:{port}", timeout=TIMEOUT)
    session = client.drive(goal_xy=(3.0, 0.0), goal_frame="odom", iterations=1, candidates=4, deadman=dm,
                           backoff_initial=0.05, backoff_max=0.5)
    robot = Robot(session, 16)
    srv2 = None
    try:
        # 1. A session produces commands from blended plans.
        assert session.wait_for_plan(TIMEOUT) is not None, session.stats()
        assert wait_until(lambda: session.stats().plans_accepted >= 3, TIMEOUT), session.stats()
        now = time.monotonic()
        cmd = session.command(now)
        blended = ensemble(session.chunks, now, session.blender_m)
        assert blended is not None and np.allclose(cmd, blended) and not dm.stopping, session.stats()
        st = session.stats()
        assert st.connected and st.server_observations_received >= 3 and st.last_plan_age < 2.0

        # 2. The server dies mid-drive: the command reaches zero within the deadman bound.
        srv.stop(grace=0.0)
        t_kill = time.monotonic()
        last_msg = t_kill - session.stats(t_kill).last_message_age
        before = [r for r in robot.since(t_kill - 2.0) if r[0] <= t_kill]
        vmax = max(abs(r[1]) for r in before)
        wmax = max(abs(r[2]) for r in before)
        bound = dm.link_timeout + dm.stop_time_bound(vmax, wmax)
        time.sleep(bound + 0.5)
        after = robot.since(t_kill)
        late = [r for r in after if r[0] > last_msg + bound + 0.05]
        assert late and all(r[1] == 0.0 and r[2] == 0.0 for r in late), (bound, late[:3])
        # Once the link counts as lost the deadman is in control: a monotone ramp with bounded
        # deceleration per tick, from the last command sent (before that, valid plans still run).
        ramp = [(a, b) for a, b in zip(after, after[1:]) if b[0] > last_msg + dm.link_timeout + 1e-3]
        assert ramp
        for a, b in ramp:
            dt = b[0] - a[0]
            assert abs(b[1]) <= abs(a[1]) and abs(b[2]) <= abs(a[2])
            assert abs(b[1] - a[1]) <= dm.max_decel_v * dt + 1e-6
            assert abs(b[2] - a[2]) <= dm.max_decel_w * dt + 1e-6
        assert not session.stats().connected

        # 3. A server restarted on the same port: the session reconnects and plans again.
        srv2 = ServerThread(model, port=port)
        t_back = time.monotonic()
        fresh = session.wait_for_plan(TIMEOUT, after=t_back)
        st = session.stats()
        assert fresh is not None, st
        assert st.reconnects >= 1 and st.connected
        assert wait_until(lambda: not dm.stopping, 5.0)
        assert np.all(np.isfinite(session.command()))
    finally:
        robot.stop()
        session.close()
        client.close()
        srv.stop()
        if srv2 is not None:
            srv2.stop()
