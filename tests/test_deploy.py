"""Static checks of deploy/: the Grafana dashboard, Prometheus config and alert rules, the Docker
and compose files and the Kubernetes manifests, against the metric catalogue and each other.

promtool (Debian's ``prometheus`` package) and ``docker compose`` are used where present; the
checks that need them are skipped, with the reason, where they are not.
"""
from __future__ import annotations

import json
import re
import shlex
import shutil
import subprocess
import sys
from functools import cache
from pathlib import Path

import pytest

yaml = pytest.importorskip("yaml")

ROOT = Path(__file__).resolve().parents[1]
DEPLOY = ROOT / "deploy"
DASHBOARD = DEPLOY / "grafana" / "dashboards" / "hydra-plan-time.json"
PROM_CONFIG = DEPLOY / "prometheus" / "prometheus.yml"
ALERTS = DEPLOY / "prometheus" / "alerts.yml"
ALERTS_TEST = DEPLOY / "prometheus" / "alerts_test.yml"
COMPOSE = DEPLOY / "docker" / "compose.yml"
DOCKERFILE = DEPLOY / "docker" / "Dockerfile"
K8S = DEPLOY / "k8s"
# The oldest Kubernetes the manifests claim to support is 1.27 (native gRPC probes); 1.30 is a
# version kubernetes-validate ships schemas for.
K8S_VERSION = "1.30.0"

RPCS = ("Plan", "FollowPath", "Imagine", "Drive", "GetModelInfo")
ANY = None  # an open label set (an Info metric's labels are the model's metadata keys)

# The metric catalogue (deploy/README.md): name -> (type, labels). Counter names carry their
# exposed _total suffix; histograms are exposed as _bucket/_count/_sum.
SERVER_METRICS = {
    "hydra_request_duration_seconds": ("histogram", {"rpc", "code"}),
    "hydra_plan_duration_seconds": ("histogram", {"rpc", "planner", "robot"}),
    "hydra_plan_stage_duration_seconds": ("histogram", {"stage"}),
    "hydra_latency_budget_violations_total": ("counter", {"rpc", "robot"}),
    "hydra_latency_budget_seconds": ("gauge", set()),
    "hydra_queue_depth": ("gauge", set()),
    "hydra_queue_capacity": ("gauge", set()),
    "hydra_requests_in_flight": ("gauge", {"rpc"}),
    "hydra_drive_sessions_active": ("gauge", set()),
    "hydra_observations_received_total": ("counter", set()),
    "hydra_observations_dropped_total": ("counter", set()),
    "hydra_auth_denied_total": ("counter", {"rpc"}),
    "hydra_plan_iterations_requested_total": ("counter", {"planner"}),
    "hydra_plan_iterations_completed_total": ("counter", {"planner"}),
    "hydra_plan_anytime_cutoffs_total": ("counter", {"planner"}),
    "hydra_candidates_evaluated_total": ("counter", {"planner"}),
    "hydra_frame_cache_frames_total": ("counter", {"result"}),
    "hydra_batch_robots": ("histogram", set()),
    "hydra_batch_wait_seconds": ("histogram", set()),
    "hydra_recording_dropped_total": ("counter", set()),
    "hydra_recording_errors_total": ("counter", set()),
    "hydra_plan_elite_cost": ("gauge", {"planner", "term"}),
    "hydra_model_info": ("info", ANY),
    "hydra_model_parameters": ("gauge", set()),
    "hydra_device_memory_bytes": ("gauge", {"kind"}),
}
CLIENT_METRICS = {
    "hydra_client_rtt_seconds": ("histogram", {"rpc"}),
    "hydra_client_plan_age_seconds": ("histogram", set()),
    "hydra_client_deadman_stops_total": ("counter", {"reason"}),
    "hydra_client_reconnects_total": ("counter", set()),
    "hydra_client_observation_bytes": ("histogram", set()),
    "hydra_client_commands_total": ("counter", set()),
}
CATALOGUE = {**SERVER_METRICS, **CLIENT_METRICS, "up": ("gauge", {"job", "instance"})}
# Prometheus attaches these to every scraped series.
TARGET_LABELS = {"job", "instance"}
# Only registered when the model is on a CUDA device.
GPU_ONLY = {"hydra_device_memory_bytes"}


def _series_names() -> dict[str, str]:
    """Exposed series name -> catalogue name."""
    out = {}
    for name, (kind, _) in CATALOGUE.items():
        if kind == "histogram":
            out.update({name + suffix: name for suffix in ("_bucket", "_count", "_sum")})
        else:
            out[name] = name
    return out


SERIES = _series_names()
# Series that only grow (counters, histogram series): they make sense only inside rate()/increase().
MONOTONIC = {s for s, base in SERIES.items() if CATALOGUE[base][0] in ("counter", "histogram")}

METRIC_RE = re.compile(r"\b(hydra_[a-z_]+|up)\b(?!\s*\()")
SELECTOR_RE = re.compile(r"\b(hydra_[a-z_]+|up)\s*\{([^}]*)\}")
MATCHER_RE = re.compile(r"([a-zA-Z_][a-zA-Z0-9_]*)\s*(?:=~|!~|!=|=)\s*\"")
GROUPING_RE = re.compile(r"\b(?:by|without|on|ignoring)\s*\(([^)]*)\)")
RANGE_RE = re.compile(r"\[([^\]]*)\]")
GRAFANA_VAR_RE = re.compile(r"\$(?:\{)?([a-zA-Z_][a-zA-Z0-9_]*)")
GRAFANA_BUILTINS = {"__rate_interval", "__interval", "__range", "__interval_ms", "__range_s"}


def _strip_strings(expr: str) -> str:
    """The expression with string literals emptied, so label values are not read as names."""
    return re.sub(r'"(?:[^"\\]|\\.)*"', '""', expr)


def metric_names(expr: str) -> set[str]:
    """Series names in a PromQL expression (not functions, not label values)."""
    bare = _strip_strings(expr)
    # Names inside {...} are label names, not metrics.
    bare = re.sub(r"\{[^}]*\}", "{}", bare)
    bare = GROUPING_RE.sub("", bare)
    return set(METRIC_RE.findall(bare))


def check_expr(expr: str, where: str) -> list[str]:
    """Problems with one PromQL expression against the catalogue."""
    problems = []
    names = metric_names(expr)
    if not names:
        problems.append(f"{where}: no metric in {expr!r}")
    unknown = {n for n in names if n not in SERIES}
    for n in sorted(unknown):
        hint = ""
        if n in CATALOGUE and CATALOGUE[n][0] == "histogram":
            hint = " (a histogram: use _bucket, _count or _sum)"
        elif n + "_total" in CATALOGUE:
            hint = " (a counter: exposed with _total)"
        problems.append(f"{where}: {n!r} is not in the metric catalogue{hint}")
    known = names - unknown
    allowed: set[str] = set(TARGET_LABELS)
    open_labels = False
    for n in known:
        labels = CATALOGUE[SERIES[n]][1]
        if labels is ANY:
            open_labels = True
        else:
            allowed |= labels
        if n.endswith("_bucket"):
            allowed.add("le")
    if not open_labels:
        for metric, body in SELECTOR_RE.findall(expr):
            own = CATALOGUE.get(SERIES.get(metric, ""), (None, set()))[1]
            if own is ANY:
                continue
            own = set(own) | TARGET_LABELS | ({"le"} if metric.endswith("_bucket") else set())
            for label in MATCHER_RE.findall(body):
                if label not in own:
                    problems.append(f"{where}: {metric} has no label {label!r}")
        for group in GROUPING_RE.findall(_strip_strings(expr)):
            for label in filter(None, (g.strip() for g in group.split(","))):
                if label not in allowed:
                    problems.append(f"{where}: grouping by {label!r}, which none of {sorted(known)} has")
    bare = _strip_strings(expr)
    for m in re.finditer(r"\b(hydra_[a-z_]+|up)\b\s*(\{[^}]*\})?\s*(\[)?", bare):
        name, ranged = m.group(1), m.group(3) is not None
        if name not in SERIES:
            continue
        if name in MONOTONIC and not ranged:
            problems.append(f"{where}: {name} only grows; it needs rate()/increase() over a range")
        if name not in MONOTONIC and ranged and re.search(r"\b(?:i?rate|increase)\(\s*$", bare[:m.start()]):
            problems.append(f"{where}: rate() of the gauge {name}")
    quantiles = re.findall(r"histogram_quantile\(", expr)
    well_formed = re.findall(
        r"histogram_quantile\(\s*(0?\.\d+|1(?:\.0*)?)\s*,\s*sum\s+by\s*\(([^)]*)\)\s*\(\s*rate\(\s*(\w+)", expr)
    if len(well_formed) != len(quantiles):
        problems.append(f"{where}: histogram_quantile not of the form "
                        f"histogram_quantile(q, sum by (le, ...) (rate(X_bucket[...]))): {expr!r}")
    for q, by, metric in well_formed:
        if not 0 < float(q) < 1:
            problems.append(f"{where}: quantile {q} outside (0, 1)")
        if "le" not in {b.strip() for b in by.split(",")}:
            problems.append(f"{where}: histogram_quantile over sum by ({by}) drops 'le'")
        if not metric.endswith("_bucket"):
            problems.append(f"{where}: histogram_quantile over {metric}, not a _bucket series")
    return problems


# --- catalogue ----------------------------------------------------------------------------------


def _readme_catalogue() -> dict[str, tuple[str, set | None]]:
    rows = {}
    for line in (DEPLOY / "README.md").read_text().splitlines():
        m = re.match(r"\|\s*`([a-z_]+)`\s*\|\s*([a-z]+)\s*\|([^|]*)\|", line)
        if m:
            name, kind, labels = m.group(1), m.group(2), m.group(3)
            parts = {p.strip() for p in labels.split(",") if p.strip()}
            rows[name] = (kind, ANY if "..." in parts else parts)
    return rows


def test_readme_catalogue_matches_the_tested_catalogue():
    assert _readme_catalogue() == CATALOGUE


def _families(registry) -> dict[str, str]:
    """Exposed name -> catalogue type, for every family a registry holds."""
    out = {}
    for fam in registry.collect():
        if fam.type == "counter":
            out[fam.name + "_total"] = "counter"
        elif fam.type == "info":
            out[fam.name + "_info"] = "info"
        else:
            out[fam.name] = fam.type
    return out


def test_server_registers_exactly_the_catalogue():
    pytest.importorskip("prometheus_client")
    from hydra_server.serving.metrics import ServerMetrics

    registered = _families(ServerMetrics().registry)
    expected = {n: kind for n, (kind, _) in SERVER_METRICS.items() if n not in GPU_ONLY}
    assert registered == expected


def test_client_registers_exactly_the_catalogue():
    pytest.importorskip("prometheus_client")
    from hydra_client.metrics import ClientMetrics

    assert _families(ClientMetrics().registry) == {n: kind for n, (kind, _) in CLIENT_METRICS.items()}


def test_check_expr_catches_plausible_mistakes():
    ok = ('histogram_quantile(0.95, sum by (le, rpc) '
          '(rate(hydra_plan_duration_seconds_bucket{robot=~"$robot"}[$__rate_interval])))')
    assert check_expr(ok, "ok") == []
    bad = {
        "raw histogram": "histogram_quantile(0.95, sum by (le) (rate(hydra_plan_duration_seconds[5m])))",
        "missing _total": "rate(hydra_observations_dropped[5m])",
        "dropped le": "histogram_quantile(0.95, sum by (rpc) (rate(hydra_plan_duration_seconds_bucket[5m])))",
        "wrong label": 'sum(rate(hydra_plan_stage_duration_seconds_count{robot="r1"}[5m]))',
        "wrong grouping": "sum by (robot) (rate(hydra_request_duration_seconds_count[5m]))",
        "raw counter": "sum(hydra_candidates_evaluated_total)",
        "rate of gauge": "rate(hydra_queue_depth[5m])",
        "unknown metric": "hydra_queue_length",
    }
    for what, expr in bad.items():
        assert check_expr(expr, what), what


# --- Grafana ------------------------------------------------------------------------------------


@cache
def dashboard() -> dict:
    return json.loads(DASHBOARD.read_text())


def walk(panels):
    for p in panels:
        yield p
        yield from walk(p.get("panels", []))


def all_panels() -> list[dict]:
    return list(walk(dashboard()["panels"]))


def all_targets() -> list[tuple[dict, dict]]:
    return [(p, t) for p in all_panels() for t in p.get("targets", [])]


def test_dashboard_basics():
    d = dashboard()
    assert d["uid"] and d["title"]
    assert 36 <= d["schemaVersion"] <= 41
    assert "${DS_" not in DASHBOARD.read_text(), "export placeholders need an __inputs section; use uid prometheus"


def test_panel_ids_unique_and_targets_complete():
    panels = all_panels()
    ids = [p.get("id") for p in panels]
    assert all(isinstance(i, int) for i in ids), ids
    assert len(ids) == len(set(ids)), sorted(i for i in ids if ids.count(i) > 1)
    for p in panels:
        assert p.get("type") in {"row", "timeseries", "stat", "table", "gauge", "bargauge", "text"}, p.get("type")
        if p["type"] in ("row", "text"):
            continue
        assert p.get("datasource", {}).get("uid") == "prometheus", p["title"]
        targets = p.get("targets") or []
        assert targets, f"panel {p['title']!r} has no targets"
        refs = [t.get("refId") for t in targets]
        assert all(refs) and len(refs) == len(set(refs)), (p["title"], refs)
        for t in targets:
            assert isinstance(t.get("expr"), str) and t["expr"].strip(), (p["title"], t)
            assert t.get("datasource", {}).get("uid", "prometheus") == "prometheus", (p["title"], t)


def test_dashboard_queries_use_catalogue_metrics_and_labels():
    problems = []
    for p, t in all_targets():
        problems += check_expr(t["expr"], f"{p['title']} {t['refId']}")
    assert problems == []


def test_dashboard_covers_the_whole_catalogue():
    used = {SERIES[n] for _, t in all_targets() for n in metric_names(t["expr"]) if n in SERIES}
    assert set(CATALOGUE) - used == set()


def test_rate_windows_use_rate_interval():
    for p, t in all_targets():
        for window in RANGE_RE.findall(t["expr"]):
            assert window == "$__rate_interval", (p["title"], t["expr"])


def test_template_variables():
    variables = {v["name"]: v for v in dashboard()["templating"]["list"]}
    robot = variables["robot"]
    query = robot["query"] if isinstance(robot["query"], str) else robot["query"]["query"]
    assert query == "label_values(hydra_plan_duration_seconds_count, robot)"
    for v in variables.values():
        if v.get("includeAll"):
            assert v.get("allValue") == ".*", v["name"]
        q = v["query"] if isinstance(v["query"], str) else v["query"]["query"]
        m = re.fullmatch(r"label_values\((\w+)\s*,\s*(\w+)\)", q)
        assert m, (v["name"], q)
        series, label = m.groups()
        assert series in SERIES and label in CATALOGUE[SERIES[series]][1] | TARGET_LABELS, (v["name"], q)
    assert robot["includeAll"]
    used = {m for _, t in all_targets() for m in GRAFANA_VAR_RE.findall(t["expr"])}
    assert used - GRAFANA_BUILTINS <= set(variables), used - GRAFANA_BUILTINS - set(variables)
    # A variable used in an exact match would break on "All" (.*): it must be a regex match.
    for p, t in all_targets():
        for name in set(variables):
            assert not re.search(r'[^=!~]=\s*"\$' + name, t["expr"]), (p["title"], t["expr"])


def test_every_query_uses_the_instance_selector():
    """Every series selector filters on a fleet selector: the robots' client metrics on $client
    (their own endpoints), everything else on $instance (the servers)."""
    variables = {v["name"]: v for v in dashboard()["templating"]["list"]}
    for name, series in (("instance", "hydra_latency_budget_seconds"), ("client", "hydra_client_commands_total")):
        v = variables[name]
        assert v["query"] == f"label_values({series}, instance)" and v["multi"] and v["includeAll"], v
    missing = []
    for p, t in all_targets():
        for m in re.finditer(r"\b(hydra_[a-z_]+|up)\b(?!\s*\()\s*(\{[^}]*\})?", t["expr"]):
            var = "$client" if m.group(1).startswith("hydra_client_") else "$instance"
            if f'instance=~"{var}"' not in (m.group(2) or ""):
                missing.append((p["title"], t["refId"], m.group(1)))
    assert missing == []


def _rows() -> dict[str, list[dict]]:
    """Row title -> its panels (nested when collapsed, else the panels that follow it)."""
    rows, current = {}, None
    for p in dashboard()["panels"]:
        if p["type"] == "row":
            current = p["title"]
            rows[current] = list(p.get("panels", []))
            if not p.get("collapsed"):
                assert not p.get("panels"), f"expanded row {current!r} must not nest panels"
        elif current is not None:
            rows[current].append(p)
    return rows


@pytest.mark.parametrize("rpc", RPCS)
def test_a_row_per_rpc(rpc):
    rows = {title: panels for title, panels in _rows().items() if re.search(rf"\b{rpc}\b", title)}
    assert len(rows) == 1, f"one row for {rpc}, got {list(rows)}"
    (panels,) = rows.values()
    exprs = [t["expr"] for p in panels for t in p["targets"]]
    sel = f'rpc="{rpc}"'
    # Each row's queries are about its own RPC only: a copied row that kept another RPC's name fails.
    for e in exprs:
        others = set(re.findall(r'rpc="(\w+)"', e)) - {rpc}
        assert not others, (rpc, e)
    assert any(f"hydra_request_duration_seconds_count{{{sel}" in e and 'code!="OK"' not in e
               for e in exprs), f"{rpc}: no request rate"
    assert any(sel in e and e.startswith("histogram_quantile(0.95") and "hydra_request_duration_seconds_bucket" in e
               for e in exprs), f"{rpc}: no p95 duration"
    assert any(sel in e and 'code!="OK"' in e for e in exprs), f"{rpc}: no error rate"


def test_plan_time_panel_has_the_budget_line():
    for p in all_panels():
        exprs = [t["expr"] for t in p.get("targets", [])]
        quantiles = {q for e in exprs if "hydra_plan_duration_seconds_bucket" in e
                     for q in re.findall(r"histogram_quantile\(([\d.]+)", e)}
        budget = [t for t in p.get("targets", []) if metric_names(t["expr"]) == {"hydra_latency_budget_seconds"}]
        if {"0.50", "0.95", "0.99"} <= quantiles or {"0.5", "0.95", "0.99"} <= quantiles:
            assert budget, f"{p['title']!r}: percentiles without the budget line"
            return
    pytest.fail("no panel plots plan time p50/p95/p99")


def test_readme_lists_the_dashboard_queries():
    """deploy/README.md shows each panel's PromQL (the per-RPC rows once, for Plan)."""
    readme = (DEPLOY / "README.md").read_text()
    skipped = {f"RPC: {rpc}" for rpc in RPCS if rpc != "Plan"}
    panels = [p for p in dashboard()["panels"] if p["type"] != "row"]
    for title, row_panels in _rows().items():
        if title not in skipped:
            panels += row_panels
    missing = [(p["title"], t["expr"]) for p in panels for t in p["targets"] if t["expr"] not in readme]
    assert missing == []


def _overlaps(panels: list[dict]) -> list[tuple[str, str]]:
    boxes = [(p["title"], p["gridPos"]) for p in panels]
    out = []
    for i, (a, ga) in enumerate(boxes):
        assert 0 <= ga["x"] and ga["x"] + ga["w"] <= 24 and ga["h"] > 0, (a, ga)
        for b, gb in boxes[i + 1:]:
            if (ga["x"] < gb["x"] + gb["w"] and gb["x"] < ga["x"] + ga["w"]
                    and ga["y"] < gb["y"] + gb["h"] and gb["y"] < ga["y"] + ga["h"]):
                out.append((a, b))
    return out


def test_panels_do_not_overlap():
    top = dashboard()["panels"]
    assert _overlaps(top) == []
    for row in top:
        if row["type"] == "row" and row.get("collapsed"):
            assert _overlaps(row["panels"]) == [], row["title"]


@cache
def compose() -> dict:
    return yaml.safe_load(COMPOSE.read_text())


def _mounts(service: str) -> dict[str, Path]:
    """Container path -> host path for the service's bind mounts."""
    out = {}
    for v in compose()["services"][service].get("volumes", []):
        src, dst = v.split(":")[:2]
        if src.startswith((".", "/")):
            out[dst] = (COMPOSE.parent / src).resolve()
    return out


def test_grafana_provisioning_agrees_with_compose_and_prometheus():
    ds = yaml.safe_load((DEPLOY / "grafana/provisioning/datasources/prometheus.yml").read_text())
    (source,) = [d for d in ds["datasources"] if d["uid"] == "prometheus"]
    assert source["type"] == "prometheus" and source["url"] == "http://prometheus:9090"
    prov = yaml.safe_load((DEPLOY / "grafana/provisioning/dashboards/hydra.yml").read_text())
    (provider,) = prov["providers"]
    mounts = _mounts("grafana")
    assert mounts[provider["options"]["path"]] == DASHBOARD.parent.resolve()
    assert mounts["/etc/grafana/provisioning"] == (DEPLOY / "grafana/provisioning").resolve()
    # $__rate_interval is derived from timeInterval: it has to be the scrape interval.
    assert source["jsonData"]["timeInterval"] == _hydra_job()["scrape_interval"]


# --- Prometheus ---------------------------------------------------------------------------------


def _hydra_job() -> dict:
    (job,) = [j for j in yaml.safe_load(PROM_CONFIG.read_text())["scrape_configs"] if j["job_name"] == "hydra-server"]
    return job


def test_scrape_config():
    config = yaml.safe_load(PROM_CONFIG.read_text())
    assert "alerts.yml" in config["rule_files"]
    job = _hydra_job()
    assert job["scrape_interval"] == "5s"
    (target,) = [t for sc in job["static_configs"] for t in sc["targets"]]
    host, port = target.split(":")
    assert host in compose()["services"], "the scrape target must be the compose service"
    assert port == "9100" and "9100" in _dockerfile()["EXPOSE"][-1].split()


EXPECTED_ALERTS = {
    "HydraPlanLatencyBudgetBurn": ("critical", "5m"),
    "HydraErrorRatio": ("critical", "5m"),
    "HydraServerDown": ("critical", "1m"),
    "HydraQueueSaturated": ("critical", "2m"),
    "HydraStaleObservations": ("warning", "10m"),
    "HydraAnytimeCutoffs": ("warning", "10m"),
}


def _rules() -> list[dict]:
    return [r for g in yaml.safe_load(ALERTS.read_text())["groups"] for r in g["rules"]]


def test_alert_rules():
    alerts = {r["alert"]: r for r in _rules() if "alert" in r}
    assert set(alerts) == set(EXPECTED_ALERTS)
    problems = []
    for name, rule in alerts.items():
        severity, duration = EXPECTED_ALERTS[name]
        assert rule["labels"]["severity"] == severity, name
        assert rule["for"] == duration, name
        assert rule["annotations"].get("summary") and rule["annotations"].get("description"), name
        problems += check_expr(rule["expr"], name)
    for rule in _rules():
        if "record" in rule:
            problems += check_expr(rule["expr"], rule["record"])
    assert problems == []
    assert "hydra_latency_budget_seconds" in alerts["HydraPlanLatencyBudgetBurn"]["expr"]
    assert 'up{job="hydra-server"}' in alerts["HydraServerDown"]["expr"]


def _promtool(*args: str, cwd: Path = ROOT) -> subprocess.CompletedProcess:
    if shutil.which("promtool") is None:
        pytest.skip("promtool is not on PATH (apt-get install prometheus)")
    return subprocess.run(["promtool", *args], check=False, cwd=cwd, capture_output=True, text=True, timeout=60)


def test_promtool_check_config():
    r = _promtool("check", "config", str(PROM_CONFIG))
    assert r.returncode == 0, r.stdout + r.stderr


def test_promtool_check_rules():
    r = _promtool("check", "rules", str(ALERTS))
    assert r.returncode == 0, r.stdout + r.stderr


def test_promtool_alert_unit_tests():
    r = _promtool("test", "rules", ALERTS_TEST.name, cwd=ALERTS_TEST.parent)
    assert r.returncode == 0, r.stdout + r.stderr


def test_dashboard_queries_parse_as_promql(tmp_path):
    """Every target (Grafana variables filled in) parses: promtool checks recording rules' PromQL."""
    rules = []
    for p, t in all_targets():
        expr = t["expr"].replace("$__rate_interval", "1m")
        expr = GRAFANA_VAR_RE.sub(".*", expr)
        rules.append({"record": f"dashboard:panel{p['id']}:{t['refId']}", "expr": expr})
    path = tmp_path / "dashboard_rules.yml"
    path.write_text(yaml.safe_dump({"groups": [{"name": "dashboard", "rules": rules}]}))
    r = _promtool("check", "rules", str(path))
    assert r.returncode == 0, r.stdout + r.stderr


# --- hydra-server flags -------------------------------------------------------------------------


@cache
def server_flags() -> frozenset[str]:
    r = subprocess.run([sys.executable, "-m", "hydra_server.serving.cli", "--help"], check=False, cwd=ROOT,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    return frozenset(re.findall(r"(?<![\w-])(--[a-z][a-z0-9-]*)", r.stdout))


def _flag_values(args: list[str]) -> dict[str, str]:
    """The last value of each --flag (argparse: a repeated flag overrides)."""
    out = {}
    for i, a in enumerate(args):
        if a.startswith("--"):
            key, _, val = a.partition("=")
            out[key] = val if val else (args[i + 1] if i + 1 < len(args) and not args[i + 1].startswith("--") else "")
    return out


def _check_flags(args: list[str], where: str) -> None:
    unknown = {a.partition("=")[0] for a in args if a.startswith("--")} - server_flags()
    assert not unknown, f"{where}: hydra-server has no flag {sorted(unknown)}"


# --- Dockerfile ---------------------------------------------------------------------------------


@cache
def _dockerfile() -> dict[str, list[str]]:
    """Instruction -> its arguments, one entry per occurrence, continuations joined."""
    text = re.sub(r"\\\n", " ", DOCKERFILE.read_text())
    out: dict[str, list[str]] = {}
    for line in text.splitlines():
        line = line.strip()
        if line and not line.startswith("#"):
            instr, _, rest = line.partition(" ")
            out.setdefault(instr.upper(), []).append(rest.strip())
    return out


def _exec_form(arg: str) -> list[str]:
    return json.loads(arg) if arg.startswith("[") else shlex.split(arg)


def entrypoint() -> list[str]:
    return _exec_form(_dockerfile()["ENTRYPOINT"][-1])


def test_dockerfile_user_healthcheck_signal_ports():
    df = _dockerfile()
    user = df["USER"][-1].split(":")[0]
    assert user not in ("root", "0"), "the image must not run as root"
    assert {"50051", "9100"} <= set(" ".join(df["EXPOSE"]).split())
    assert df["STOPSIGNAL"][-1] == "SIGTERM"
    (health,) = df["HEALTHCHECK"]
    cmd = _exec_form(health.split("CMD", 1)[1].strip())
    module = cmd[cmd.index("-m") + 1]
    assert module == "hydra_server.grpc_health_probe"
    path = ROOT / Path(*module.split("."))
    assert path.with_suffix(".py").is_file() or (path / "__main__.py").is_file(), f"{module} does not exist"
    assert "127.0.0.1:50051" in cmd


def test_dockerfile_entrypoint_and_install():
    df = _dockerfile()
    ep = entrypoint()
    assert ep[0] == "hydra-server"
    _check_flags(ep, "ENTRYPOINT")
    values = _flag_values(ep)
    # A server bound to 127.0.0.1 in a container is unreachable from outside it.
    assert values["--host"] == "0.0.0.0" and values["--metrics-host"] == "0.0.0.0"
    assert values["--checkpoint"] == "demo"
    assert any("pip install" in r and "'.[server]'" in r for r in df["RUN"])
    pyproject = (ROOT / "pyproject.toml").read_text()
    assert re.search(r"^server = \[", pyproject, re.MULTILINE)
    for copy in df.get("COPY", []):
        parts = [p for p in shlex.split(copy) if not p.startswith("--")]
        for src in parts[:-1]:
            assert (ROOT / src).exists(), f"COPY {src}: not in the build context"


def test_dockerignore():
    ignored = {line.strip() for line in (ROOT / ".dockerignore").read_text().splitlines()
               if line.strip() and not line.startswith("#")}
    assert {".venv", ".git", "data"} <= ignored
    assert any("__pycache__" in i for i in ignored)
    copied = {src for c in _dockerfile().get("COPY", []) for src in shlex.split(c)[:-1]}
    assert not copied & ignored, "a COPY source is excluded from the build context"


# --- compose ------------------------------------------------------------------------------------


def test_compose_services_and_mounts():
    services = compose()["services"]
    assert {"hydra-server", "prometheus", "grafana"} <= set(services)
    server = services["hydra-server"]
    build = server["build"]
    context = (COMPOSE.parent / build["context"]).resolve()
    assert context == ROOT
    assert (context / build["dockerfile"]).resolve() == DOCKERFILE.resolve()
    (gpu,) = server["deploy"]["resources"]["reservations"]["devices"]
    assert gpu["driver"] == "nvidia" and "gpu" in gpu["capabilities"]
    published = {str(p).split(":")[-1] for p in server["ports"]}
    assert {"50051", "9100"} <= published
    for name in services:
        for dst, src in _mounts(name).items():
            assert src.exists(), f"{name}: {src} (mounted at {dst}) does not exist"
    assert "prom/prometheus" in services["prometheus"]["image"]
    assert "grafana/grafana" in services["grafana"]["image"]
    config_flag = [a for a in services["prometheus"]["command"] if a.startswith("--config.file=")]
    config = Path(config_flag[0].split("=", 1)[1]) if config_flag else Path("/etc/prometheus/prometheus.yml")
    mounts = _mounts("prometheus")
    assert mounts[str(config.parent)] / config.name == PROM_CONFIG.resolve()


def _seconds(duration: str) -> float:
    m = re.fullmatch(r"(?:(\d+)m)?(?:(\d+(?:\.\d+)?)s)?", str(duration))
    assert m and any(m.groups()), duration
    return int(m.group(1) or 0) * 60 + float(m.group(2) or 0)


def test_compose_stop_grace_covers_the_drain():
    server = compose()["services"]["hydra-server"]
    args = entrypoint() + list(server.get("command", []))
    _check_flags(args, "compose command")
    grace = float(_flag_values(args).get("--grace", "5"))
    assert _seconds(server["stop_grace_period"]) >= grace + 5


def test_docker_compose_config():
    if shutil.which("docker") is None:
        pytest.skip("docker is not installed")
    if subprocess.run(["docker", "compose", "version"], check=False, capture_output=True, timeout=30).returncode != 0:
        pytest.skip("`docker compose` is not available")
    r = subprocess.run(["docker", "compose", "-f", str(COMPOSE), "config", "-q"], check=False, capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 0, r.stderr


# --- Kubernetes ---------------------------------------------------------------------------------


def _k8s_docs() -> list[tuple[str, dict]]:
    out = []
    for path in sorted(K8S.glob("*.yaml")):
        out += [(path.name, d) for d in yaml.safe_load_all(path.read_text()) if d]
    return out


def _one(kind: str) -> dict:
    (doc,) = [d for _, d in _k8s_docs() if d["kind"] == kind]
    return doc


def _container() -> dict:
    (c,) = _one("Deployment")["spec"]["template"]["spec"]["containers"]
    return c


def _container_ports() -> dict[str, int]:
    return {p["name"]: p["containerPort"] for p in _container()["ports"]}


def test_k8s_files_hold_the_expected_kinds():
    kinds = sorted(d["kind"] for _, d in _k8s_docs())
    assert kinds == ["ConfigMap", "Deployment", "HorizontalPodAutoscaler", "PodMonitor", "Service"]


@pytest.mark.parametrize("name", sorted(p.name for p in K8S.glob("*.yaml")))
def test_k8s_manifest_validates(name):
    kv = pytest.importorskip("kubernetes_validate.utils", reason="pip install kubernetes-validate")
    for doc in yaml.safe_load_all((K8S / name).read_text()):
        if not doc:
            continue
        if "." in doc["apiVersion"].split("/")[0] and not doc["apiVersion"].split("/")[0].endswith(".k8s.io"):
            # A custom resource (PodMonitor): no core schema; test_podmonitor checks it.
            continue
        kv.validate(doc, K8S_VERSION, strict=True)


def test_podmonitor():
    pm = _one("PodMonitor")
    assert pm["apiVersion"] == "monitoring.coreos.com/v1" and pm["metadata"]["name"]
    pod_labels = _one("Deployment")["spec"]["template"]["metadata"]["labels"]
    assert pm["spec"]["selector"]["matchLabels"].items() <= pod_labels.items()
    # The operator's default job is <namespace>/<name>: the alerts match job="hydra-server".
    assert pod_labels[pm["spec"]["jobLabel"]] == _hydra_job()["job_name"]
    known = {"port", "targetPort", "path", "scheme", "interval", "scrapeTimeout", "honorLabels",
             "relabelings", "metricRelabelings", "params"}
    for ep in pm["spec"]["podMetricsEndpoints"]:
        assert set(ep) <= known, set(ep) - known
        assert ep["port"] in _container_ports()
        assert ep.get("path", "/metrics") == "/metrics"
    assert set(pm["spec"]) <= {"selector", "podMetricsEndpoints", "namespaceSelector", "jobLabel",
                               "podTargetLabels", "sampleLimit"}


def test_deployment_probes_gpu_and_shutdown():
    deploy = _one("Deployment")
    pod = deploy["spec"]["template"]
    assert deploy["spec"]["selector"]["matchLabels"].items() <= pod["metadata"]["labels"].items()
    c = _container()
    ports = _container_ports()
    assert ports["grpc"] == 50051 and ports["metrics"] == 9100
    for probe in ("startupProbe", "readinessProbe", "livenessProbe"):
        assert c[probe]["grpc"]["port"] == ports["grpc"], probe
    startup = c["startupProbe"]
    assert startup["periodSeconds"] * startup["failureThreshold"] >= 120, "model load needs minutes"
    assert str(c["resources"]["limits"]["nvidia.com/gpu"]) == "1"
    args = entrypoint() + list(c.get("args", []))
    assert "command" not in c, "a command would replace the image's ENTRYPOINT"
    _check_flags(args, "Deployment args")
    grace = float(_flag_values(args).get("--grace", "5"))
    pre_stop = c["lifecycle"]["preStop"]
    sleep = float(pre_stop["exec"]["command"][-1]) if "exec" in pre_stop else float(pre_stop["sleep"]["seconds"])
    assert pod["spec"]["terminationGracePeriodSeconds"] >= sleep + grace + 5
    # Liveness must outlast a drain (health NOT_SERVING), or draining pods get restarted.
    live = c["livenessProbe"]
    assert live["periodSeconds"] * live["failureThreshold"] > grace
    annotations = pod["metadata"]["annotations"]
    assert annotations["prometheus.io/scrape"] == "true"
    assert int(annotations["prometheus.io/port"]) == ports["metrics"]
    metrics_port = _flag_values(args).get("--metrics-port", "9100")
    assert int(metrics_port) == ports["metrics"]
    security = pod["spec"]["securityContext"]
    assert security["runAsNonRoot"] is True
    assert str(security["runAsUser"]) == _dockerfile()["USER"][-1].split(":")[0]


def test_headless_service():
    svc = _one("Service")
    pod_labels = _one("Deployment")["spec"]["template"]["metadata"]["labels"]
    assert svc["spec"]["clusterIP"] == "None", "gRPC clients balance over pods only with a headless Service"
    assert svc["spec"]["selector"].items() <= pod_labels.items()
    ports = {p["name"]: p for p in svc["spec"]["ports"]}
    assert ports["grpc"]["appProtocol"] == "grpc"
    assert "metrics" in ports
    container = _container_ports()
    for p in ports.values():
        target = p.get("targetPort", p["port"])
        assert target in container or target in container.values(), p


def test_client_config_is_what_the_fleet_tests_run():
    """client-config.yaml: the target over the headless Service and hydra_client's default service
    config (round_robin, health checks, retries), as tests/test_fleet.py runs them; the probes ask
    for the health service name the clients watch."""
    from hydra_client.client import DEFAULT_CHANNEL_OPTIONS
    from hydra_client.service_config import HEALTH_SERVICE
    from hydra_client.targets import grpc_target

    data = _one("ConfigMap")["data"]
    target = data["HYDRA_TARGET"]
    assert grpc_target(target) == target
    m = re.fullmatch(r"dns:///([a-z0-9-]+)\.([a-z0-9-]+)\.svc\.cluster\.local:(\d+)", target)
    assert m, target
    svc = _one("Service")
    grpc_port = {p["name"]: p["port"] for p in svc["spec"]["ports"]}["grpc"]
    assert (m.group(1), m.group(2), int(m.group(3))) == (
        svc["metadata"]["name"], svc["metadata"].get("namespace", "default"), grpc_port)
    config = json.loads(data["HYDRA_SERVICE_CONFIG"])
    assert config == json.loads(dict(DEFAULT_CHANNEL_OPTIONS)["grpc.service_config"])
    assert config["healthCheckConfig"]["serviceName"] == HEALTH_SERVICE
    c = _container()
    for probe in ("startupProbe", "readinessProbe"):
        assert c[probe]["grpc"].get("service") == HEALTH_SERVICE, probe


def test_hpa_scales_on_queue_depth():
    hpa = _one("HorizontalPodAutoscaler")
    deploy = _one("Deployment")
    ref = hpa["spec"]["scaleTargetRef"]
    assert (ref["apiVersion"], ref["kind"], ref["name"]) == (deploy["apiVersion"], "Deployment",
                                                             deploy["metadata"]["name"])
    assert hpa["spec"]["minReplicas"] >= 1 and hpa["spec"]["maxReplicas"] >= hpa["spec"]["minReplicas"]
    (metric,) = hpa["spec"]["metrics"]
    assert metric["type"] == "Pods", "scale on queued work, not CPU"
    name = metric["pods"]["metric"]["name"]
    assert name in ("hydra_queue_depth", "hydra_requests_in_flight")
    assert CATALOGUE[name][0] == "gauge"
    assert metric["pods"]["target"]["type"] == "AverageValue"
    assert "prometheus-adapter" in (K8S / "hpa.yaml").read_text()
