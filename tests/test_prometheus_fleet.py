"""One Prometheus for the fleet: two real servers on loopback, each driven by its own robot client
(with its own metrics endpoint), scraped by a real Prometheus (Debian's package). Every dashboard
query is evaluated through the HTTP API, Grafana's variables substituted as Grafana does, for both
servers and for each alone; every alert rule of deploy/prometheus/alerts.yml is induced and seen
firing. Skipped, with the reason, where the prometheus binary is absent (``.ci/run`` installs it).
"""
from __future__ import annotations

import contextlib
import json
import math
import re
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("torch", reason="the server needs torch (the [server] extra)")
yaml = pytest.importorskip("yaml")

from prometheus_process import PROMETHEUS, Prometheus

if PROMETHEUS is None:
    pytest.skip("prometheus is not on PATH (Debian package 'prometheus')", allow_module_level=True)

import torch

from hydra_client import ClientMetrics, HydraClient, HydraError, observation
from hydra_server.model.config import get_preset
from hydra_server.model.hydra import HydraModel
from hydra_server.testing.fleet import Fleet as Servers

DEPLOY = Path(__file__).resolve().parent.parent / "deploy"
DASHBOARD = json.loads((DEPLOY / "grafana" / "dashboards" / "hydra-plan-time.json").read_text())
ALERTS = DEPLOY / "prometheus" / "alerts.yml"
PROM_CONFIG = DEPLOY / "prometheus" / "prometheus.yml"

SCRAPE_S = 1.0  # the scrape interval, and the datasource timeInterval Grafana would have
EVAL_S = 0.5  # rule evaluation: an alert follows each scrape within half a scrape
# Grafana: $__interval is at least the timeInterval; $__rate_interval = max($__interval + scrape, 4 x scrape).
INTERVAL_S = SCRAPE_S
RATE_INTERVAL_S = max(INTERVAL_S + SCRAPE_S, 4 * SCRAPE_S)
# The shipped rules wait 1-10 minutes before firing; the copy loaded here waits 2 s (two scrapes, so
# one slow scrape cannot fire HydraServerDown). Only `for:` differs: the expressions are the shipped ones.
FOR = "2s"
LOAD_S = 8.0  # long enough for the load's alerts to pass FOR, short for CI
ROBOTS = ("robot-a", "robot-b")  # one robot client per server
# A budget the tiny model's plans cannot meet (HydraPlanLatencyBudgetBurn); a 2-deep queue that a
# handful of concurrent Plans fills (HydraQueueSaturated); batching on, for the batch panels.
SERVER = {"latency_budget_ms": 5, "max_queue": 2, "batch_max_robots": 2, "robot_ids": ROBOTS}
FLOODERS = 6  # concurrent Plan callers against one server's 2-deep queue

# Panels that cannot have data under this load, (title, refId) -> why. They must evaluate and come
# back empty, so that a query that silently breaks elsewhere is not mistaken for one of these.
EMPTY = {
    ("GPU memory", "A"): "hydra_device_memory_bytes is registered only when the model is on a CUDA device",
}
# Error ratios of an RPC never refused here: only their `or on() vector(0)` fallback answers.
FALLBACK_ONLY = {
    ("GetModelInfo: error ratio by code", "A"): "GetModelInfo takes no arguments, so no request of it can be refused",
}
# Every alert rule, and what induces it here.
INDUCED = {
    "HydraPlanLatencyBudgetBurn": "the tiny model's plans take longer than the servers' 5 ms budget",
    "HydraErrorRatio": "a refused (INVALID_ARGUMENT) Plan, FollowPath, Imagine and Drive in every load round",
    "HydraStaleObservations": "each Drive session sends 4 observations at once: 3 are superseded",
    "HydraAnytimeCutoffs": "Plans of 64 iterations under a 50 ms deadline: the search is cut short",
    "HydraQueueSaturated": f"{FLOODERS} concurrent Plan callers against one server's 2-deep queue",
    "HydraServerDown": "one server stopped",
}
LOAD_ALERTS = ("HydraPlanLatencyBudgetBurn", "HydraErrorRatio", "HydraStaleObservations", "HydraAnytimeCutoffs")
# Rules that cannot be induced on loopback, name -> why: they must be loaded, healthy, not firing.
NOT_INDUCED: dict[str, str] = {}


def history(n: int, rng, now: float | None = None) -> list:
    now = time.monotonic() if now is None else now
    return [observation(now - (n - 1 - i) * 0.25, rng.integers(0, 255, (16, 16, 3), dtype=np.uint8),
                        (0.1 * i, 0.0, 0.0), (0.3, 0.0)) for i in range(n)]


@contextlib.contextmanager
def refused():
    """The block must fail with INVALID_ARGUMENT: the error panels' and HydraErrorRatio's data."""
    with pytest.raises(HydraError) as e:
        yield
    assert e.value.code_name == "INVALID_ARGUMENT", e.value


def drive_sessions(c: HydraClient, rng) -> None:
    """A Drive session planned on the last of a burst, its plan executed; then one refused."""
    with c.drive(goal_xy=(2.0, 0.0), iterations=2, candidates=4) as s:
        t0 = time.monotonic()
        for i in range(4):  # inside the session's 20 ms settle: the first three are superseded
            s.send_observation(history(1, rng, t0 + 0.01 * i)[0])
            time.sleep(0.004)
        assert s.wait_for_plan(timeout=10) is not None, s.stats()
        for _ in range(3):  # the control loop executes it (commands, plan age)
            s.command()
            time.sleep(0.01)
    s = c.drive(goal_xy=(2.0, 0.0), iterations=1000)  # over the server's limit of 64
    try:
        deadline = time.monotonic() + 10
        while not s.stats().last_error and time.monotonic() < deadline:
            time.sleep(0.01)
        assert "INVALID_ARGUMENT" in (s.stats().last_error or ""), s.stats()
    finally:
        s.close()


def load(address: str, robot: str, metrics: ClientMetrics, seconds: float) -> None:
    """Rounds of every RPC, refused requests, deadline misses and Drive sessions for ``seconds``."""
    rng = np.random.default_rng(len(robot))
    end = time.monotonic() + seconds
    with HydraClient(address, timeout=30, robot_id=robot, metrics=metrics) as c:
        k = c.model_info().context_length
        while time.monotonic() < end:
            hist = history(k, rng)
            c.plan(hist, goal_xy=(2.0, 0.0), iterations=2, candidates=4)
            c.follow_path(hist, subgoal=(1.0, 0.0), mode="cfg", candidates=4)
            list(c.imagine(hist, np.tile([0.3, 0.0], (2, 1)), nfe=2))
            c.model_info()
            try:  # a deadline too short to meet: the anytime search stops early (or the call times out)
                c.plan(hist, goal_xy=(2.0, 0.0), iterations=64, candidates=4, timeout=0.05)
            except HydraError as e:
                assert e.code_name == "DEADLINE_EXCEEDED", e
            with refused():
                c.plan(hist, goal_xy=(5000.0, 0.0))  # beyond 1000 m
            with refused():
                c.follow_path(hist, subgoal=(5000.0, 0.0), mode="cfg")
            with refused():
                list(c.imagine(hist, np.tile([0.3, 0.0], (2, 1)), nfe=1000))  # over the limit of 200
            drive_sessions(c, rng)


def flood(address: str, stop: threading.Event) -> None:
    """Plans back to back until ``stop``; a full queue's RESOURCE_EXHAUSTED is retried at once."""
    rng = np.random.default_rng()
    with HydraClient(address, timeout=30) as c:
        k = c.model_info().context_length
        while not stop.is_set():
            try:
                c.plan(history(k, rng), goal_xy=(2.0, 0.0), iterations=8, candidates=16)
            except HydraError as e:
                assert e.code_name == "RESOURCE_EXHAUSTED", e
                time.sleep(0.005)


def duration(seconds: float) -> str:
    """Seconds as a Prometheus duration (which takes no fractions: "500ms", not "0.5s")."""
    return f"{round(seconds * 1000)}ms"


def prometheus_config(rules: Path, servers: list[str], clients: list[str]) -> dict:
    """deploy/prometheus/prometheus.yml's hydra-server job scraping ``servers`` every SCRAPE_S, the
    robots' endpoints as job hydra-client, and ``rules``."""
    (job,) = [j for j in yaml.safe_load(PROM_CONFIG.read_text())["scrape_configs"] if j["job_name"] == "hydra-server"]
    job = {**job, "scrape_interval": duration(SCRAPE_S), "scrape_timeout": duration(SCRAPE_S),
           "static_configs": [{"targets": servers}]}
    return {"global": {"scrape_interval": duration(SCRAPE_S), "evaluation_interval": duration(EVAL_S)},
            "rule_files": [str(rules)],
            "scrape_configs": [job, {"job_name": "hydra-client", "static_configs": [{"targets": clients}]}]}


def shortened_rules(path: Path) -> Path:
    """alerts.yml with every `for:` set to FOR, written to ``path``."""
    rules = yaml.safe_load(ALERTS.read_text())
    for group in rules["groups"]:
        for rule in group["rules"]:
            if "for" in rule:
                rule["for"] = FOR
    path.write_text(yaml.safe_dump(rules, sort_keys=False))
    return path


class Fleet:
    """Two tiny-model servers (SERVER settings, metrics on free ports), a robot client metrics
    endpoint per server, the real Prometheus scraping all four, and the load's end time."""

    def __init__(self, workdir: Path):
        self.servers, self.metrics, self.prom = [], [], None
        self.load_end = 0.0  # unix time; set by run_load's caller
        try:
            torch.manual_seed(0)
            self.servers = Servers(HydraModel(get_preset("tiny")).eval(), n=len(ROBOTS), **SERVER)
            self.metrics = [ClientMetrics(port=0) for _ in ROBOTS]
            self.server_targets = [f"127.0.0.1:{s.metrics_port}" for s in self.servers]
            self.client_targets = [f"127.0.0.1:{m.port}" for m in self.metrics]
            config = prometheus_config(shortened_rules(workdir / "alerts.yml"), self.server_targets,
                                       self.client_targets)
            self.prom = Prometheus(config, workdir)
            self.started = time.time()
            self.prom.wait_for(lambda: self._scraped_since(0), 30, "all four targets up")
        except BaseException:
            self.close()
            raise

    def _scraped_since(self, t: float) -> bool:
        """Every target up, its last scrape at unix time ``t`` or later."""
        up = self.prom.query("up")["data"]["result"]
        stamps = self.prom.query("timestamp(up)")["data"]["result"]
        return (len(up) == 4 and all(s["value"][1] == "1" for s in up)
                and all(float(s["value"][1]) >= t for s in stamps))

    def run_load(self, seconds: float) -> float:
        """Both robots' load at once; returns its end (unix time), once that is scraped."""
        with ThreadPoolExecutor(len(self.servers)) as pool:
            runs = [pool.submit(load, s.address, robot, m, seconds)
                    for s, robot, m in zip(self.servers, ROBOTS, self.metrics)]
            for r in runs:
                r.result()
        end = time.time()
        self.prom.wait_for(lambda: self._scraped_since(end), 10, "the load's last samples scraped")
        return end

    def close(self) -> None:
        if self.prom is not None:
            self.prom.close()
        if self.servers:
            self.servers.close()
        for m in self.metrics:
            m.close()


@pytest.fixture(scope="module")
def fleet(tmp_path_factory):
    f = Fleet(tmp_path_factory.mktemp("prometheus"))
    try:
        f.load_end = f.run_load(LOAD_S)
        yield f
    finally:
        f.close()


# --- dashboard ----------------------------------------------------------------------------------


def dashboard_targets() -> list[tuple[str, str, str]]:
    """(panel title, refId, expr) of every target, collapsed rows' panels included."""
    panels = [q for p in DASHBOARD["panels"] for q in (p, *p.get("panels", []))]
    return [(p["title"], t["refId"], t["expr"]) for p in panels for t in p.get("targets", [])]


def grafana_regex(values: list[str]) -> str:
    """A multi-value variable as Grafana's Prometheus datasource writes it into a regex matcher:
    each value's regex metacharacters escaped (doubled backslash, inside a PromQL string), joined."""
    return "(" + "|".join(re.sub(r"([\\$^*{}\[\]'+?.()|])", r"\\\\\1", v) for v in values) + ")"


def substitute(expr: str, selected: dict[str, list[str]], range_s: float) -> str:
    """``expr`` with the dashboard's variables (``selected`` values, else All) and Grafana's
    built-in intervals filled in."""
    values = {"__rate_interval": duration(RATE_INTERVAL_S), "__interval": duration(INTERVAL_S),
              "__interval_ms": f"{INTERVAL_S * 1e3:g}", "__range": duration(range_s), "__range_s": f"{range_s:.0f}",
              "__range_ms": f"{range_s * 1e3:.0f}"}
    for v in DASHBOARD["templating"]["list"]:
        values[v["name"]] = grafana_regex(selected[v["name"]]) if v["name"] in selected else v["allValue"]

    def one(m: re.Match) -> str:
        name = m.group(1) or m.group(2)
        assert name in values, f"{expr}: ${name} is not a dashboard variable"
        return values[name]
    return re.sub(r"\$(\w+)|\$\{(\w+)(?::\w+)?\}", one, expr)


def is_fallback(result: list[dict]) -> bool:
    """Only an `or on() vector(0)` fallback answered: one label-less 0."""
    return len(result) == 1 and result[0]["metric"] == {} and float(result[0]["value"][1]) == 0


def data_problem(expr: str, result: list[dict], instances: list[str]) -> str | None:
    """Why ``result`` is not data from exactly ``instances``: no series, no finite value, only a
    fallback, or per-instance series that miss one of them or include another."""
    finite = [s for s in result if math.isfinite(float(s["value"][1]))]
    if not finite:
        return f"no finite value in {result}"
    if "vector(0)" in expr and is_fallback(result):
        return "only the vector(0) fallback answered"
    seen = {s["metric"]["instance"] for s in finite if "instance" in s["metric"]}
    if seen and seen != set(instances):
        return f"series from instances {sorted(seen)}, expected {sorted(instances)}"
    return None


def test_every_dashboard_query_answers_for_both_servers_and_each(fleet):
    """Each query at the load's end, for both servers (and both robots) and for each server with its
    robot: valid; data from exactly the selected instances, or empty/fallback as listed above."""
    targets = dashboard_targets()
    keys = {(title, ref) for title, ref, _ in targets}
    assert set(EMPTY) | set(FALLBACK_ONLY) <= keys, "a listed panel is not on the dashboard"
    selections = [(fleet.server_targets, fleet.client_targets)] + [
        ([s], [c]) for s, c in zip(fleet.server_targets, fleet.client_targets)]
    range_s = fleet.load_end - fleet.started
    problems = []
    for title, ref, expr in targets:
        for servers, clients in selections:
            query = substitute(expr, {"instance": servers, "client": clients}, range_s)
            r = fleet.prom.query(query, at=fleet.load_end)
            where = f"{title} {ref} for {servers + clients}: {query}"
            if r["status"] != "success":
                problems.append(f"{where}: {r.get('error')}")
                continue
            result = r["data"]["result"]
            if (title, ref) in EMPTY:
                problem = None if result == [] else f"listed as empty, got {result}"
            elif (title, ref) in FALLBACK_ONLY:
                problem = None if is_fallback(result) else f"listed as only the vector(0) fallback, got {result}"
            else:
                problem = data_problem(expr, result, clients if "hydra_client_" in expr else servers)
            if problem:
                problems.append(f"{where}: {problem}")
    assert problems == [], "\n".join(problems)


def test_selectors_offer_both_servers_and_both_robots(fleet):
    """Each template variable's label_values() as Grafana asks for it: the instance selector lists
    both servers, the client selector both robots' endpoints, the others something."""
    expected = {"instance": fleet.server_targets, "client": fleet.client_targets}
    for v in DASHBOARD["templating"]["list"]:
        series, label = re.fullmatch(r"label_values\((\w+),\s*(\w+)\)", v["query"]).groups()
        r = fleet.prom.get(f"/api/v1/label/{label}/values", **{"match[]": series}, start=f"{fleet.started:.3f}",
                           end=f"{fleet.load_end:.3f}")
        assert r["status"] == "success" and r["data"], (v["name"], r)
        if v["name"] in expected:
            assert sorted(r["data"]) == sorted(expected[v["name"]]), v["name"]


# --- alerts -------------------------------------------------------------------------------------


def firing(prom: Prometheus) -> dict[str, list[dict]]:
    """Alert name -> the label sets of its firing alerts."""
    out: dict[str, list[dict]] = {}
    for a in prom.get("/api/v1/alerts")["data"]["alerts"]:
        if a["state"] == "firing":
            out.setdefault(a["labels"]["alertname"], []).append(a["labels"])
    return out


def wait_firing(prom: Prometheus, names, timeout: float = 30.0) -> dict[str, list[dict]]:
    """firing() once all of ``names`` fire."""
    def all_of() -> dict[str, list[dict]] | None:
        now = firing(prom)
        return now if set(names) <= now.keys() else None
    return prom.wait_for(all_of, timeout, f"{sorted(names)} firing")


def test_every_alert_rule_fires(fleet):
    """The load's alerts fire; then a flooded queue and a stopped server fire theirs, on their instance."""
    prom = fleet.prom
    shipped = [r for g in yaml.safe_load(ALERTS.read_text())["groups"] for r in g["rules"] if "alert" in r]
    assert sorted(INDUCED) + sorted(NOT_INDUCED) == sorted(r["alert"] for r in shipped), \
        "each rule is induced here or listed in NOT_INDUCED with why"
    loaded = [r for g in prom.get("/api/v1/rules")["data"]["groups"] for r in g["rules"]]
    assert sorted(r["name"] for r in loaded) == sorted(r["alert"] for r in shipped)
    assert all(r["health"] == "ok" for r in loaded), [(r["name"], r.get("lastError")) for r in loaded]

    now = wait_firing(prom, LOAD_ALERTS)
    assert not {"HydraQueueSaturated", "HydraServerDown", *NOT_INDUCED} & now.keys(), now

    flooded = fleet.servers[1]
    stop = threading.Event()
    with ThreadPoolExecutor(FLOODERS) as pool:
        callers = [pool.submit(flood, flooded.address, stop) for _ in range(FLOODERS)]
        try:
            now = wait_firing(prom, ["HydraQueueSaturated"])
        finally:
            stop.set()
        for c in callers:
            c.result()
    assert [a["instance"] for a in now["HydraQueueSaturated"]] == [fleet.server_targets[1]]
    assert "HydraServerDown" not in now

    fleet.servers[0].stop()
    now = wait_firing(prom, ["HydraServerDown"])
    assert [a["instance"] for a in now["HydraServerDown"]] == [fleet.server_targets[0]]
    assert not set(NOT_INDUCED) & now.keys(), now
