"""One HydraClient over several real hydra-servers on loopback (hydra_server/testing/fleet.py):
Plans spread round-robin (counted by each server's own /metrics), survive a server killed mid-run
(a SIGKILLed child process), keep away from a draining server (client-side health checking), and
a Drive session fails over to another server within the deadman bound, or ramps to zero and
reconnects when no other server is ready yet (hydra_server/testing/failover.py).

Bounds are causal checks on the robot's recorded commands, as in tests/test_link_faults.py; the
servers run the tiny model on one torch thread (see that module for why).
"""
import threading
import time

import numpy as np
import pytest

pytest.importorskip("torch", reason="the server needs torch (the [server] extra)")
pytest.importorskip("hydra_server.serving.server", reason="hydra_server.serving.server is not available")

import grpc
import torch
from grpc_health.v1 import health_pb2, health_pb2_grpc

from hydra_client import Deadman, HydraClient, HydraError, ServiceConfig, observation
from hydra_server.model.config import get_preset
from hydra_server.model.hydra import HydraModel
from hydra_server.serving.server import SERVICE_NAME
from hydra_server.testing.failover import DriveFailover
from hydra_server.testing.fleet import Fleet
from hydra_server.testing.robot_loop import wait_until

WAIT = 15.0  # upper bound of any wait for something that must happen (slow CI), seconds
TICK = 1 / 40  # the robot loop's control period


@pytest.fixture(scope="module")
def model():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    torch.manual_seed(0)
    yield HydraModel(get_preset("tiny")).eval()
    torch.set_num_threads(threads)


def history(rng, n=3, size=16):
    t = time.monotonic()
    return [observation(t - (n - 1 - i) * 0.25, rng.integers(0, 255, (size, size, 3), dtype=np.uint8),
                        (0.1 * i, 0.0, 0.0), (0.4, 0.0)) for i in range(n)]


def plan(client, rng):
    return client.plan(history(rng), goal_xy=(2.0, 0.0), iterations=1, candidates=4, omit_candidates=True)


def connect_all(client, fleet):
    """Until every server has answered one call: round robin then has all of them ready."""
    base = [s.calls("GetModelInfo") for s in fleet]
    assert wait_until(lambda: client.model_info() is not None
                      and all(s.calls("GetModelInfo") > b for s, b in zip(fleet, base)), WAIT)


# --- unary calls -----------------------------------------------------------------------------
def test_plans_spread_over_two_servers_and_survive_one_killed():
    rng = np.random.default_rng(0)
    with Fleet(processes=True, n=2) as fleet, HydraClient(fleet.target, timeout=WAIT) as client:
        client.wait_ready(WAIT)
        connect_all(client, fleet)
        for _ in range(16):
            plan(client, rng)
        counts = [s.calls("Plan", "OK") for s in fleet]
        assert sum(counts) == 16 and min(counts) >= 4, counts  # round robin, not all on one

        # Plans from two threads; server 0 is SIGKILLed mid-run: every Plan still succeeds, those
        # in flight at the kill by a retry on server 1.
        results, stop = [], threading.Event()

        def loop(seed):
            r = np.random.default_rng(seed)
            while not stop.is_set():
                t0 = time.monotonic()
                try:
                    plan(client, r)
                    results.append((t0, "OK"))
                except HydraError as e:
                    results.append((t0, f"{e.code_name}: {e.details}"))

        threads = [threading.Thread(target=loop, args=(s,)) for s in (1, 2)]
        for t in threads:
            t.start()
        time.sleep(0.5)
        served_before = fleet[1].calls("Plan", "OK")
        t_kill = time.monotonic()
        fleet[0].kill()
        time.sleep(1.0)
        stop.set()
        for t in threads:
            t.join(WAIT)
        after = [r for r in results if r[0] > t_kill]
        failed = [r for r in results if r[1] != "OK"]
        assert len(after) >= 4 and not failed, failed
        assert fleet[1].calls("Plan", "OK") - served_before >= len(after)


def test_a_draining_server_gets_no_new_plans(model):
    rng = np.random.default_rng(1)
    with Fleet(model, n=2) as fleet, HydraClient(fleet.target, timeout=WAIT) as client:
        connect_all(client, fleet)
        with grpc.insecure_channel(fleet[0].address) as ch:
            health = health_pb2_grpc.HealthStub(ch)
            watch = health.Watch(health_pb2.HealthCheckRequest(service=SERVICE_NAME), timeout=WAIT)
            assert next(watch).status == health_pb2.HealthCheckResponse.SERVING
            fleet[0].drain()
            # At once, to watchers and probes alike, and the listener is still open.
            assert next(watch).status == health_pb2.HealthCheckResponse.NOT_SERVING
            for name in ("", SERVICE_NAME):
                check = health.Check(health_pb2.HealthCheckRequest(service=name), timeout=WAIT)
                assert check.status == health_pb2.HealthCheckResponse.NOT_SERVING
            watch.cancel()
        time.sleep(0.2)  # the client's own watch got the same update when ours did
        drained = fleet[0].calls("Plan")
        for _ in range(8):
            plan(client, rng)
        assert fleet[0].calls("Plan") == drained, "a health-checking client sent a Plan to a draining server"
        assert fleet[1].calls("Plan", "OK") >= 8

        # Without health checking the draining server is still picked: it answers UNAVAILABLE,
        # and the retry on the other server is what saves the call.
        blind = ServiceConfig(health_check=False).json()
        with HydraClient(fleet.target, timeout=WAIT, options=[("grpc.service_config", blind)]) as other:
            for _ in range(8):
                plan(other, rng)
        assert fleet[0].calls("Plan", "UNAVAILABLE") > 0


# --- Drive ----------------------------------------------------------------------------------
def check_stop(r, dm):
    """The deadman's part of a failover trace: zero from the bound until a fresh plan, and while it
    is in control a monotone ramp within its deceleration bounds."""
    end = r.fresh_plan if r.fresh_plan is not None else float("inf")
    late = [row for row in r.trace if r.bound + TICK < row[0] < end]
    assert all(row[1] == 0.0 and row[2] == 0.0 for row in late), late[:3]
    ramp = [(a, b) for a, b in zip(r.trace, r.trace[1:]) if a[3] and b[3]]
    for a, b in ramp:
        dt = b[0] - a[0]
        assert abs(b[1]) <= abs(a[1]) and abs(b[2]) <= abs(a[2]), (a, b)
        assert abs(b[1] - a[1]) <= dm.max_decel_v * dt + 1e-6 and abs(b[2] - a[2]) <= dm.max_decel_w * dt + 1e-6
    return ramp


def test_drive_fails_over_to_the_other_server_within_the_deadman_bound(model):
    with Fleet(model, n=2) as fleet:
        ep = DriveFailover(fleet, wait=WAIT, deadman=Deadman())  # the robot's defaults: 0.5 s link timeout
        try:
            assert ep.moving(), ep.session.stats()
            ep.kill()
            r = ep.times()
            stats = ep.session.stats()
            assert r.after is not None and r.after != r.before, (r.before, r.after, stats)
            assert stats.reconnects >= 1 and stats.connected, stats
            assert r.fresh_plan is not None and r.fresh_command is not None, stats
            assert r.fresh_plan < r.bound, f"failover took {r.fresh_plan:.3f} s, bound {r.bound:.3f} s"
            check_stop(r, ep.dm)
            assert fleet[r.after].value("hydra_plan_duration_seconds_count", rpc="Drive") >= 1
        finally:
            ep.close()


def test_drive_ramps_to_zero_then_reconnects_to_a_server_that_comes_up(model):
    # Server 1 is still warming up (NOT_SERVING) when server 0 dies: nowhere to go, so the deadman
    # stops the robot; once server 1 reports SERVING the session's next reconnect lands there.
    with Fleet(model, n=2, cold=1) as fleet:
        dm = Deadman(max_decel_v=4.0, max_decel_w=16.0, link_timeout=0.5)  # a short ramp: a short test
        ep = DriveFailover(fleet, wait=WAIT, deadman=dm, backoff_initial=0.05, backoff_max=0.3)
        try:
            assert ep.moving(), ep.session.stats()
            assert ep.holder() == 0
            ep.kill()
            assert wait_until(lambda: ep.robot.first_zero_after(ep.t_kill) is not None
                              and time.monotonic() - ep.t_kill > 1.5, WAIT)
            assert not ep.fresh() and ep.holder() is None, "a stream opened on a NOT_SERVING server"
            fleet[1].warm_up()
            r = ep.times()
            assert r.after == 1 and r.fresh_plan is not None, ep.session.stats()
            assert r.last_message + dm.link_timeout <= r.deadman <= r.last_message + dm.link_timeout + 2 * TICK, r
            assert r.zero is not None and r.zero <= r.bound + TICK, (r.zero, r.bound)
            assert len(check_stop(r, dm)) >= 3
        finally:
            ep.close()
