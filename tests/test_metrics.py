"""Server and client metrics: what each series counts, bounded labels, and the gRPC health probe.

Real server (tiny model) and real client; the exposition is read back as Prometheus would parse it.
"""
import asyncio
import threading
import time

import numpy as np
import pytest

pytest.importorskip("torch", reason="the server needs torch (the [server] extra)")
pytest.importorskip("prometheus_client")

import torch  # noqa: E402
from prometheus_client import generate_latest  # noqa: E402
from prometheus_client.parser import text_string_to_metric_families  # noqa: E402

from hydra_client import ChunkBlender, ClientMetrics, Deadman, HydraClient, observation  # noqa: E402
from hydra_server import grpc_health_probe  # noqa: E402
from hydra_server.model.config import get_preset  # noqa: E402
from hydra_server.model.hydra import HydraModel  # noqa: E402
from hydra_server.serving import cli  # noqa: E402
from hydra_server.serving.metrics import MAX_ROBOT_IDS, ServerMetrics  # noqa: E402
from hydra_server.serving.server import create_server  # noqa: E402

TIMEOUT = 30.0


def samples(registry_or_text) -> dict:
    """{(sample name, frozenset(labels)): value} of an exposition."""
    text = registry_or_text if isinstance(registry_or_text, str) else generate_latest(registry_or_text).decode()
    out = {}
    for fam in text_string_to_metric_families(text):
        for s in fam.samples:
            out[(s.name, frozenset(s.labels.items()))] = s.value
    return out


def value(smp, name, **labels):
    return smp.get((name, frozenset(labels.items())))


class Served:
    def __init__(self, model, **kwargs):
        self.loop = asyncio.new_event_loop()
        threading.Thread(target=self.loop.run_forever, daemon=True).start()
        self.server, self.port = self.call(create_server(model, reflection=False, **kwargs))

    def call(self, coro):
        return asyncio.run_coroutine_threadsafe(coro, self.loop).result(60)

    def close(self):
        self.call(self.server.stop(grace=0))
        self.loop.call_soon_threadsafe(self.loop.stop)


@pytest.fixture(scope="module")
def served():
    torch.manual_seed(0)
    s = Served(HydraModel(get_preset("tiny")).eval(), robot_ids=("jackal-1",), latency_budget_ms=250, max_queue=5)
    yield s
    s.close()


def history(n=3, size=16):
    rng = np.random.default_rng(0)
    t = time.monotonic()
    return [observation(t - (n - 1 - i) * 0.25, rng.integers(0, 255, (size, size, 3), dtype=np.uint8),
                        (0.1 * i, 0.0, 0.0), (0.3, 0.0)) for i in range(n)]


# --- server ------------------------------------------------------------------------------------
def test_robot_label_is_bounded_to_the_configured_ids(served):
    target = f"127.0.0.1:{served.port}"
    for rid in ("jackal-1", "spot-9", "spot-10"):
        with HydraClient(target, timeout=TIMEOUT, robot_id=rid) as c:
            c.plan(history(), goal_xy=(2.0, 0.0), iterations=2, candidates=4, seed=1)
    smp = samples(served.server.metrics.registry)
    assert value(smp, "hydra_plan_duration_seconds_count", rpc="Plan", planner="dlp", robot="jackal-1") == 1
    # Unlisted ids share one series: a fleet cannot grow the series count by sending new ids.
    assert value(smp, "hydra_plan_duration_seconds_count", rpc="Plan", planner="dlp", robot="other") == 2
    assert not any("spot" in str(k) for k in smp)


def test_iterations_cutoffs_capacity_and_budget(served):
    reg = served.server.metrics.registry
    before = samples(reg)
    with HydraClient(f"127.0.0.1:{served.port}", timeout=TIMEOUT) as c:
        c.plan(history(), goal_xy=(2.0, 0.0), iterations=3, candidates=4, seed=2)
        # A budget far below one iteration: the anytime search returns after its first iteration.
        p = c.plan(history(), goal_xy=(2.0, 0.0), iterations=50, candidates=4, seed=3, budget_ms=1)
    assert p.iterations_done < 50
    after = samples(reg)

    def delta(name, **labels):
        return value(after, name, **labels) - (value(before, name, **labels) or 0.0)

    assert delta("hydra_plan_iterations_requested_total", planner="dlp") == 53
    assert delta("hydra_plan_iterations_completed_total", planner="dlp") == 3 + p.iterations_done
    assert delta("hydra_plan_anytime_cutoffs_total", planner="dlp") == 1
    assert value(after, "hydra_queue_capacity") == 5
    assert value(after, "hydra_latency_budget_seconds") == 0.25
    assert value(after, "hydra_model_parameters") == served.server.model.trainable_parameters()
    # The budget is a bucket edge, so "fraction over budget" needs no interpolation.
    assert value(after, "hydra_plan_duration_seconds_bucket", rpc="Plan", planner="dlp", robot="other",
                 le="0.25") is not None
    # Zero-initialised violation series: a dashboard ratio reads 0 rather than "no data".
    assert value(after, "hydra_latency_budget_violations_total", rpc="Drive", robot="jackal-1") == 0.0
    # No CUDA here: no device-memory series.
    assert not any(k[0] == "hydra_device_memory_bytes" for k in after)


def test_robot_ids_are_validated():
    with pytest.raises(ValueError, match="at most"):
        ServerMetrics(robot_ids=[f"r{i}" for i in range(MAX_ROBOT_IDS + 1)])
    with pytest.raises(ValueError, match="'other'"):
        ServerMetrics(robot_ids=["other"])
    assert cli.main(["--checkpoint", "preset:tiny", "--robot-ids", "a,other"]) == 2


def test_healthcheck_probe(served):
    assert grpc_health_probe.check(f"127.0.0.1:{served.port}") == 0
    assert grpc_health_probe.check(f"127.0.0.1:{served.port}", service="no.such.Service") == 1
    assert grpc_health_probe.check("127.0.0.1:1", timeout=0.5) == 2


# --- client ------------------------------------------------------------------------------------
def test_client_rtt_and_observation_bytes(served):
    m = ClientMetrics()
    hist = history()
    with HydraClient(f"127.0.0.1:{served.port}", timeout=TIMEOUT, metrics=m) as c:
        c.plan(hist, goal_xy=(1.0, 0.0), iterations=1, candidates=2)
        c.model_info()
        frames = list(c.imagine(hist, np.tile([0.3, 0.0], (2, 1)), nfe=2))
    assert len(frames) == 2
    smp = samples(m.registry)
    assert value(smp, "hydra_client_rtt_seconds_count", rpc="Plan") == 1
    assert value(smp, "hydra_client_rtt_seconds_count", rpc="GetModelInfo") == 1
    assert value(smp, "hydra_client_rtt_seconds_count", rpc="Imagine") == 1  # the first frame, once
    assert value(smp, "hydra_client_observation_bytes_count") == 2 * len(hist)  # Plan + Imagine
    assert value(smp, "hydra_client_observation_bytes_sum") > 2 * len(hist) * 100  # images are in there


def test_plan_age_is_observed_once_per_chunk():
    m = ClientMetrics()
    blender = ChunkBlender(metrics=m)

    class P:  # a plan as the blender sees one
        def __init__(self, stamp):
            self.actions, self.observation_stamp, self.dt = np.full((4, 2), 0.5), stamp, 0.25
            self.valid_until = stamp + 1.0

    blender.add(P(10.0))
    for k in range(5):
        blender.command(10.3 + 0.05 * k)
    blender.add(P(10.5))
    blender.command(10.6)
    smp = samples(m.registry)
    assert value(smp, "hydra_client_plan_age_seconds_count") == 2
    assert value(smp, "hydra_client_plan_age_seconds_sum") == pytest.approx(0.3 + 0.1)


def test_deadman_counts_commands_and_stop_reasons():
    m = ClientMetrics()
    d = Deadman(metrics=m)
    d.step(0.0, (0.5, 0.0))
    d.step(0.1, None)  # plan expired: stale
    d.step(0.2, (0.5, 0.0))
    d.step(0.3, (0.5, 0.0), link_ok=False)  # link lost
    d.step(0.35, (0.5, 0.0), link_ok=False)  # still the same ramp: not a new stop
    smp = samples(m.registry)
    assert value(smp, "hydra_client_commands_total") == 5
    assert value(smp, "hydra_client_deadman_stops_total", reason="stale") == 1
    assert value(smp, "hydra_client_deadman_stops_total", reason="link") == 1


def test_drive_session_reports_round_trip(served):
    m = ClientMetrics(port=0)
    try:
        with HydraClient(f"127.0.0.1:{served.port}", timeout=TIMEOUT, metrics=m) as c:
            s = c.drive(goal_xy=(2.0, 0.0), iterations=1, candidates=2)
            for o in history():
                s.send_observation(o)
                time.sleep(0.05)
            assert s.wait_for_plan(TIMEOUT) is not None
            s.command()
            s.close()
        import urllib.request

        body = urllib.request.urlopen(f"http://127.0.0.1:{m.port}/metrics", timeout=5).read().decode()
    finally:
        m.close()
    smp = samples(body)
    assert value(smp, "hydra_client_rtt_seconds_count", rpc="Drive") >= 1
    assert value(smp, "hydra_client_observation_bytes_count") >= 1
    assert value(smp, "hydra_client_commands_total") >= 1
