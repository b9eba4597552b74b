"""The observability stack for real: a real server under real client traffic, scraped by a real
Prometheus (Debian's package) on loopback; every dashboard query and alert rule is evaluated
through Prometheus's HTTP API, and the exposition passes ``promtool check metrics``.

Skipped, with the reason, where the prometheus binaries are not installed (``.ci/run`` installs
them).
"""
import asyncio
import json
import re
import shutil
import subprocess
import threading
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("torch", reason="the server needs torch (the [server] extra)")
yaml = pytest.importorskip("yaml")

import torch
from prometheus_process import PROMETHEUS, Prometheus

from hydra_client import ClientMetrics, HydraClient, HydraError, observation
from hydra_server.model.config import get_preset
from hydra_server.model.hydra import HydraModel
from hydra_server.serving.server import create_server

ROOT = Path(__file__).resolve().parent.parent
DASHBOARD = ROOT / "deploy" / "grafana" / "dashboards" / "hydra-plan-time.json"
ALERTS = ROOT / "deploy" / "prometheus" / "alerts.yml"
PROMTOOL = shutil.which("promtool")
needs_prometheus = pytest.mark.skipif(PROMETHEUS is None or PROMTOOL is None,
                                      reason="prometheus/promtool not installed (Debian package 'prometheus')")
# Panels that have no data on a CPU-only server by design.
NO_DATA_ON_CPU = ("hydra_device_memory_bytes",)
WINDOW = "30s"  # stands in for Grafana's $__rate_interval with a 1 s scrape interval


def panels(dash):
    for p in dash["panels"]:
        yield p
        yield from p.get("panels", [])  # collapsed rows hold their panels


def dashboard_queries(dash) -> list[tuple[str, str]]:
    """(panel title, PromQL with Grafana's variables substituted) for every target."""
    variables = {v["name"]: v.get("allValue") or ".*" for v in dash.get("templating", {}).get("list", [])}
    out = []
    for p in panels(dash):
        for t in p.get("targets", []):
            expr = t["expr"]
            for name in ("__rate_interval", "__interval", "__range"):
                expr = expr.replace(f"${{{name}}}", WINDOW).replace(f"${name}", WINDOW)
            for name, val in variables.items():
                expr = re.sub(r"\$\{" + name + r"(:\w+)?\}|\$" + name + r"\b", val, expr)
            out.append((p.get("title", "?"), expr))
    return out


class Traffic:
    """A tiny-model server on its own loop with its metrics on a free port, and a robot-side client
    with its own metrics endpoint (as a robot app would expose it)."""

    def __init__(self):
        torch.manual_seed(0)
        self.loop = asyncio.new_event_loop()
        threading.Thread(target=self.loop.run_forever, daemon=True).start()
        self.server, self.port = asyncio.run_coroutine_threadsafe(
            create_server(HydraModel(get_preset("tiny")).eval(), reflection=False, metrics_port=0,
                          latency_budget_ms=5, robot_ids=("jackal-1",)), self.loop).result(60)
        self.metrics_port = self.server.metrics_port
        self.client_metrics = ClientMetrics(port=0)

    def run(self, seconds: float) -> None:
        """Every RPC, an invalid request, and a Drive session, repeated for ``seconds``."""
        rng = np.random.default_rng(0)
        end = time.monotonic() + seconds
        with HydraClient(f"127.0.0.1:{self.port}", timeout=30, robot_id="jackal-1", metrics=self.client_metrics) as c:
            info = c.model_info()
            session = c.drive(goal_xy=(2.0, 0.0), iterations=2, candidates=4)
            while time.monotonic() < end:
                t = time.monotonic()
                hist = [observation(t - (info.context_length - 1 - i) * 0.25,
                                    rng.integers(0, 255, (16, 16, 3), dtype=np.uint8), (0.1 * i, 0, 0), (0.3, 0))
                        for i in range(info.context_length)]
                c.plan(hist, goal_xy=(2.0, 0.0), iterations=2, candidates=4)
                c.follow_path(hist, subgoal=(1.0, 0.0), mode="cfg", candidates=4)
                list(c.imagine(hist, np.tile([0.3, 0.0], (2, 1)), nfe=2))
                c.model_info()
                with pytest.raises(HydraError):
                    c.plan(hist, goal_xy=(5000.0, 0.0))  # INVALID_ARGUMENT, for the error panels
                session.send_observation(hist[-1])
                for _ in range(4):  # a 20 Hz control loop between observations
                    session.command()
                    time.sleep(0.05)
            session.close()

    def close(self):
        self.client_metrics.close()
        asyncio.run_coroutine_threadsafe(self.server.stop(grace=0), self.loop).result(60)
        self.loop.call_soon_threadsafe(self.loop.stop)


@pytest.fixture(scope="module")
def stack(tmp_path_factory):
    if PROMETHEUS is None or PROMTOOL is None:
        pytest.skip("prometheus/promtool not installed (Debian package 'prometheus')")
    tmp = tmp_path_factory.mktemp("prom")
    traffic = Traffic()
    cfg = {"global": {"scrape_interval": "1s", "evaluation_interval": "1s"},
           "rule_files": [str(ALERTS)],
           "scrape_configs": [{"job_name": "hydra-server",
                               "static_configs": [{"targets": [f"127.0.0.1:{traffic.metrics_port}"]}]},
                              {"job_name": "hydra-client",
                               "static_configs": [{"targets": [f"127.0.0.1:{traffic.client_metrics.port}"]}]}]}
    prom = None
    try:
        prom = Prometheus(cfg, tmp)
        prom.wait_for(lambda: prom.query('up{job="hydra-server"}')["data"]["result"], 30, "the target scraped")
        traffic.run(8.0)
        time.sleep(2.5)  # the last traffic scraped
        yield prom, traffic
    finally:
        if prom is not None:
            prom.close()
        traffic.close()


@needs_prometheus
def test_exposition_passes_promtool(stack):
    _, traffic = stack
    body = urllib.request.urlopen(f"http://127.0.0.1:{traffic.metrics_port}/metrics", timeout=5).read()
    r = subprocess.run([PROMTOOL, "check", "metrics"], check=False, input=body, capture_output=True, timeout=30)
    assert r.returncode == 0, r.stdout.decode() + r.stderr.decode()
    text = body.decode()
    for name in ("hydra_plan_iterations_completed_total", "hydra_plan_anytime_cutoffs_total",
                 "hydra_queue_capacity", 'robot="jackal-1"', 'rpc="Drive"', 'code="INVALID_ARGUMENT"'):
        assert name in text


@needs_prometheus
def test_every_dashboard_query_parses_and_returns_data(stack):
    prom, _ = stack
    dash = json.loads(DASHBOARD.read_text())
    queries = dashboard_queries(dash)
    assert len(queries) >= 15
    empty = []
    for title, expr in queries:
        r = prom.query(expr)
        assert r["status"] == "success", f"panel {title!r}: {expr}: {r.get('error')}"
        if not r["data"]["result"] and not any(m in expr for m in NO_DATA_ON_CPU):
            empty.append(f"{title}: {expr}")
    assert not empty, "panels without data after traffic:\n" + "\n".join(empty)


@needs_prometheus
def test_every_alert_rule_parses_and_evaluates(stack):
    prom, _ = stack
    rules = yaml.safe_load(ALERTS.read_text())
    exprs = [(r.get("alert") or r.get("record"), r["expr"]) for g in rules["groups"] for r in g["rules"]]
    assert {"HydraPlanLatencyBudgetBurn", "HydraServerDown", "HydraErrorRatio", "HydraQueueSaturated"} <= {
        n for n, _ in exprs}
    for name, expr in exprs:
        r = prom.query(expr)
        assert r["status"] == "success", f"rule {name}: {expr}: {r.get('error')}"
    # Prometheus itself loaded and evaluated them without error.
    deadline = time.monotonic() + 10
    while True:
        groups = prom.get("/api/v1/rules")["data"]["groups"]
        loaded = [r for g in groups for r in g["rules"]]
        if len(loaded) == len(exprs) and all(r.get("lastEvaluation", "").startswith("2") for r in loaded):
            break
        assert time.monotonic() < deadline, f"rules not all evaluated: {loaded}"
        time.sleep(0.5)
    assert all(r["health"] == "ok" for r in loaded), [(r["name"], r.get("lastError")) for r in loaded]
    # With a 5 ms budget and a real model, p95 is over budget: the burn alert's condition holds now.
    burn = next(e for n, e in exprs if n == "HydraPlanLatencyBudgetBurn")
    assert prom.query(burn)["data"]["result"], burn
