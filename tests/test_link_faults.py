"""Link faults between a real DriveSession and a real hydra-server (tiny model), on loopback.

The faults are injected by hydra_server/testing/fault_proxy.py: a TCP proxy (stall, drop, delay, refuse) and a
gRPC-level Drive proxy that swaps reply pairs (reorder). A simulated robot (robot_loop.Robot)
drives at 40 Hz with observations at 4 Hz; robot_loop.ReplyTap records each reply's arrival and
what the session did with it, and the robot records every chunk the blender held at a command, so
"never executed" is checked directly: a plan that is never in the blender never moves the robot.

Bounds are causal checks on the recorded trace (every command later than the bound is exactly
zero), so a slow CI machine makes the waits longer but never makes them pass wrongly. The tiny
model plans in ~15 ms with one torch thread; with torch's default threads on a busy 2-core machine
a plan can take over a second (longer than its 1 s validity), so the server runs on one thread.
"""
import time

import numpy as np
import pytest

pytest.importorskip("torch", reason="the server needs torch (the [server] extra)")
pytest.importorskip("hydra_server.serving.server", reason="hydra_server.serving.server is not available")

import torch  # noqa: E402

from hydra_client import Deadman, HydraClient  # noqa: E402
from hydra_server.model.config import get_preset  # noqa: E402
from hydra_server.model.hydra import HydraModel  # noqa: E402
from hydra_server.testing.fault_proxy import FaultProxy, ReorderProxy  # noqa: E402
from hydra_server.testing.robot_loop import ReplyTap, Robot, wait_until  # noqa: E402
from hydra_server.testing.server_thread import ServerThread  # noqa: E402

WAIT = 15.0      # upper bound of any wait for something that must happen (slow CI), seconds
LINK_TIMEOUT = 0.5
KEEPALIVE_DEAD_S = 1.8  # below the earliest a stalled link's keepalive ping can time out
TICK = 1 / 40    # the robot's control period


@pytest.fixture(scope="module")
def model():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # see the module docstring
    torch.manual_seed(0)
    yield HydraModel(get_preset("tiny")).eval()
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def server(model):
    srv = ServerThread(model)
    yield srv
    srv.stop()


@pytest.fixture
def proxy(server):
    with FaultProxy(server.port) as px:
        yield px


class Drive:
    """A HydraClient + DriveSession (+ tap, + robot) to ``address``; closes everything."""

    def __init__(self, address, options=None, **kw):
        self.dm = Deadman(max_decel_v=1.0, max_decel_w=2.0, link_timeout=LINK_TIMEOUT)
        kw.setdefault("backoff_initial", 0.05)
        kw.setdefault("backoff_max", 0.3)
        self.client = HydraClient(address, timeout=WAIT, options=options)
        self.session = self.client.drive(goal_xy=(3.0, 0.0), goal_frame="odom", iterations=1, candidates=4,
                                         deadman=self.dm, start=False, **kw)
        self.tap = ReplyTap(self.session)
        self.session.start()
        self.robot = Robot(self.session)

    def stats(self, now=None):
        return self.session.stats(now)

    def wait_moving(self, after=None, n=3, arrived=None):
        """Until ``n`` plans on observations stamped after ``after`` (and arrived after
        ``arrived``) were accepted and the deadman is not stopping the robot."""
        after = -np.inf if after is None else after
        arrived = -np.inf if arrived is None else arrived
        ok = wait_until(lambda: sum(r[1] > after for r in self.tap.of("accepted", since=arrived)) >= n
                        and not self.dm.stopping, WAIT)
        assert ok, self.stats()

    def last_message_at(self):
        t = time.monotonic()
        age = self.stats(t).last_message_age
        return None if age is None else t - age

    def deadman_bound(self, t_fault, valid_until):
        """When the command must be exactly zero: the deadman ramps down from the last command it
        passed through (sent at t_v) and reaches zero at t_v + stop_time_bound(v, w). Checks that
        the last pass-through was before ``valid_until`` (last message + link timeout, or the
        newest plan's expiry), so the whole bound is at most valid_until + the ramp time."""
        rows = [r for r in self.robot.since(t_fault - 2.0) if not r[3]]
        assert rows, "the robot was not moving before the fault"
        t_v, v, w, _ = rows[-1]
        assert t_v <= valid_until + 1e-6, (t_v - valid_until, "a command passed through too late")
        return t_v + self.dm.stop_time_bound(v, w)

    def assert_zero_after(self, t):
        """Every command later than ``t`` is exactly zero (waits until there are some)."""
        assert wait_until(lambda: len(self.robot.since(t + 0.2)) >= 3, WAIT)
        late = self.robot.since(t + 1e-6)
        bad = [r for r in late if r[1] != 0.0 or r[2] != 0.0]
        assert not bad, (t, bad[:3])

    def assert_never_executed(self, kinds=("stale", "late")):
        """No plan the session ignored was ever in the blender (so never moved the robot)."""
        ignored = {r[1] for r in self.tap.replies if r[3] in kinds}
        accepted = {r[1] for r in self.tap.of("accepted")}
        assert not (ignored - accepted) & self.robot.executed
        assert self.robot.executed <= accepted

    def close(self):
        self.robot.stop()
        self.session.close()
        self.client.close()


@pytest.fixture
def drives():
    made = []

    def make(address, **kw):
        d = Drive(address, **kw)
        made.append(d)
        return d

    yield make
    for d in made:
        d.close()


def _assert_accepted_increasing(d):
    acc = [r[1] for r in d.tap.of("accepted")]
    assert all(b > a for a, b in zip(acc, acc[1:])), acc


# --- a. stall ---------------------------------------------------------------------------------
def test_stalled_link_stops_within_deadman_bound_then_resumes(proxy, drives, record_property):
    d = drives(proxy.address, stall_timeout=30.0)  # the deadman's job here, not the watchdog's
    d.wait_moving()
    # Counted from here: on a loaded machine the session may have needed attempts to connect first.
    reconnects = d.stats().reconnects
    proxy.stall()
    t_fault = time.monotonic()
    assert wait_until(lambda: d.dm.stopping and d.robot.first_zero_after(t_fault) is not None, WAIT), d.stats()
    time.sleep(0.3)
    last_msg = d.last_message_at()
    assert last_msg <= t_fault + 0.1  # nothing got through the stalled link
    t_bound = d.deadman_bound(t_fault, last_msg + LINK_TIMEOUT)
    d.assert_zero_after(t_bound)
    t_zero = d.robot.first_zero_after(t_fault)  # the first tick at 0: at most one tick past t_bound
    record_property("stall_to_zero_s", round(t_zero - t_fault, 3))
    record_property("stall_bound_s", round(t_bound - t_fault, 3))
    checked = time.monotonic() - t_fault
    st = d.stats()
    assert st.deadman_stops >= 1
    # A short stall keeps the stream. A longer one is, rightly, declared dead by HTTP/2 keepalive
    # (DEFAULT_CHANNEL_OPTIONS: a ping each second, 2 s to answer; as early as 2 s after the
    # stall if a ping was in flight), and the session reconnects: a loaded CI machine can reach
    # this line that late.
    if checked < KEEPALIVE_DEAD_S:
        assert st.reconnects == reconnects, (checked, st)

    proxy.unstall()
    t_heal = time.monotonic()
    d.wait_moving(arrived=t_heal, n=1)  # plans flow again once the link heals
    assert d.robot.first_moving_after(t_heal) is not None
    d.assert_never_executed()


# --- b. drop ----------------------------------------------------------------------------------
def test_dropped_connection_stops_then_reconnects_and_resumes(proxy, drives):
    d = drives(proxy.address)
    d.wait_moving()
    # A dropped connection that stays down (a reconnect within the link timeout would never stop
    # the robot, rightly): reset everything and refuse new connections until the robot stopped.
    proxy.refuse(True)
    t_fault = time.monotonic()
    assert proxy.drop() >= 1
    assert wait_until(lambda: d.robot.first_zero_after(t_fault) is not None, WAIT), d.stats()
    time.sleep(0.3)
    last_msg = d.last_message_at()
    d.assert_zero_after(d.deadman_bound(t_fault, last_msg + LINK_TIMEOUT))
    assert not d.stats().connected

    proxy.refuse(False)
    t_heal = time.monotonic()
    d.wait_moving(after=t_fault, n=2)  # plans on observations sent after the drop
    st = d.stats()
    assert st.reconnects >= 1 and st.connected, st
    moving = [r for r in d.robot.since(t_heal) if r[1] != 0.0 or r[2] != 0.0]
    assert moving and any(s > t_fault for s in d.robot.executed)
    d.assert_never_executed()
    _assert_accepted_increasing(d)


# --- c. delay beyond validity -----------------------------------------------------------------
def test_plans_arriving_after_valid_until_are_never_executed(proxy, drives):
    d = drives(proxy.address, stall_timeout=30.0)
    d.wait_moving()
    validity = d.session.latest_plan.valid_until - d.session.latest_plan.observation_stamp  # 1 s (tiny)
    delay = 0.6 * validity  # each way: a round trip of 1.2x the validity, every plan arrives late
    proxy.delay(delay)
    t_fault = time.monotonic()
    # Delayed replies keep arriving, all late; the link is alive, so it is the validity check
    # (not the link timeout) that keeps them from the blender.
    assert wait_until(lambda: len(d.tap.of("late", since=t_fault + 2 * delay)) >= 4
                      and d.stats().last_message_age < LINK_TIMEOUT, WAIT), d.stats()
    late = d.tap.of("late", since=t_fault)
    assert all(arr >= vu and arr - st >= validity for arr, st, vu, _ in late)
    # Nothing planned on an observation sent after the fault was accepted.
    assert not [r for r in d.tap.of("accepted") if r[1] > t_fault], d.tap.replies[-6:]
    newest_valid = max(r[2] for r in d.tap.of("accepted"))
    d.assert_zero_after(d.deadman_bound(t_fault, newest_valid))  # the newest plan's expiry + the ramp
    d.assert_never_executed()

    proxy.delay(0.0)
    t_heal = time.monotonic()
    d.wait_moving(after=t_heal, n=1)
    assert d.stats().reconnects == 0


# --- d. reordered replies ---------------------------------------------------------------------
def test_reordered_replies_never_roll_back_onto_an_older_plan(server, drives):
    with ReorderProxy(server.address, reorder=True) as rp:
        d = drives(rp.address)
        assert wait_until(lambda: rp.swapped >= 6 and len(d.tap.of("stale")) >= 4, WAIT), (rp.swapped, d.stats())
        stale = d.tap.of("stale")
        assert len(d.tap.of("accepted")) >= 4
        # Each swapped reply was older than the one just before it; none was executed.
        _assert_accepted_increasing(d)
        d.assert_never_executed(kinds=("stale",))
        assert not {r[1] for r in stale} & d.robot.executed
        assert d.robot.first_moving_after(0.0) is not None  # the newer plans of each pair do drive


# --- e. replay across a drop + reconnect --------------------------------------------------------
def test_reconnect_replay_never_turns_an_old_observation_into_a_newer_plan(proxy, drives):
    d = drives(proxy.address)
    d.wait_moving()
    replayed = []
    for _ in range(6):
        # Drop just after the newest observation was planned on: the reconnect re-sends it as
        # context and the new stream's planner plans it again (an equal stamp).
        assert wait_until(lambda: d.tap.of("accepted") and d.robot.sent
                          and d.tap.of("accepted")[-1][1] == d.robot.sent[-1], WAIT)
        n0, r0 = len(d.tap.replies), d.stats().reconnects
        accepted_before = {r[1] for r in d.tap.of("accepted")}
        proxy.drop()
        assert wait_until(lambda: d.stats().reconnects > r0 and len(d.tap.replies) >= n0 + 3, WAIT), d.stats()
        replayed += [r for r in d.tap.replies[n0:] if r[1] in accepted_before]
        if any(r[1] == max(accepted_before) for r in replayed):
            break
    # The scenario happened: the newest planned-on observation was re-planned by the new stream.
    assert any(r[1] == max(accepted_before) for r in replayed), "no replay of the newest observation"
    assert all(r[3] == "stale" for r in replayed), replayed
    _assert_accepted_increasing(d)
    sent = set(d.robot.sent)
    assert all(r[1] in sent for r in d.tap.replies)  # every plan was on an observation sent
    d.assert_never_executed(kinds=("stale",))
    d.wait_moving(after=d.robot.sent[-1] - 0.5, n=1)


# --- f. server restart on the same port ---------------------------------------------------------
def test_server_restart_stops_then_resumes(model, drives):
    srv = ServerThread(model)
    srv2 = None
    try:
        d = drives(srv.address)
        d.wait_moving()
        srv.stop(grace=0.0)
        t_fault = time.monotonic()
        assert wait_until(lambda: d.robot.first_zero_after(t_fault) is not None, WAIT), d.stats()
        time.sleep(0.3)
        last_msg = d.last_message_at()
        d.assert_zero_after(d.deadman_bound(t_fault, last_msg + LINK_TIMEOUT))
        assert not d.stats().connected

        srv2 = ServerThread(model, port=srv.port)  # the same port number
        t_back = time.monotonic()
        d.wait_moving(after=t_back, n=2)
        st = d.stats()
        assert st.reconnects >= 1 and st.connected, st
        assert d.robot.first_moving_after(t_back) is not None
        _assert_accepted_increasing(d)
        d.assert_never_executed()
    finally:
        srv.stop()
        if srv2 is not None:
            srv2.stop()


# --- a half-open connection: the watchdog's reopen needs a transport-level keepalive ------------
@pytest.mark.parametrize("options", [
    pytest.param(None, id="default-options"),  # DEFAULT_CHANNEL_OPTIONS carry the keepalive
    pytest.param([("grpc.keepalive_time_ms", 1000), ("grpc.http2.ping_timeout_ms", 1000)], id="explicit-keepalive"),
])
def test_half_open_connection_is_replaced(proxy, drives, options):
    d = drives(proxy.address, options=options, stall_timeout=0.5)
    d.wait_moving()
    proxy.stall(new_connections=False)  # the old connection is dead, a new one would work
    t_fault = time.monotonic()
    ok = wait_until(lambda: sum(r[1] > t_fault for r in d.tap.of("accepted")) >= 2, 6.0)
    st = d.stats()
    assert ok and proxy.accepted >= 2 and st.reconnects >= 1, (proxy.accepted, st)
