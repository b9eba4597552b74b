"""Prometheus metrics of one server, on its own registry (so a process - or a test - can run
several servers without duplicate-metric errors).

Names are in base units (``_seconds``, ``_total``); labels stay low-cardinality: rpc (5 values),
code (gRPC status names), stage (6), planner (5), term (the cost-term names). The robot id is
never a label.

===========================================  =========  ===========================================
metric                                       labels     meaning
===========================================  =========  ===========================================
hydra_request_duration_seconds               rpc, code  whole RPC, receipt to status (streams: the
                                                        whole stream)
hydra_plan_stage_duration_seconds            stage      queue, image_decode, vae, encode, search, decode
hydra_plan_duration_seconds                  planner    receipt to reply, per plan (Drive included)
hydra_latency_budget_violations_total        rpc        plans slower than ``--latency-budget-ms``
hydra_queue_depth                                       jobs waiting for the model worker
hydra_requests_in_flight                     rpc        RPCs being handled
hydra_drive_sessions_active                             open Drive streams
hydra_observations_received_total                       Drive observations received
hydra_observations_dropped_total                        Drive observations superseded before planning
hydra_candidates_evaluated_total             planner    candidate trajectories scored
hydra_plan_elite_cost                        planner,   the last plan's elite cost terms
                                             term
hydra_model_info                                        preset, device, trained, K, H, ...
===========================================  =========  ===========================================
"""

from __future__ import annotations

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, Info, generate_latest, start_http_server

__all__ = ["ServerMetrics", "STAGES"]

STAGES = ("queue", "image_decode", "vae", "encode", "search", "decode")
# Around a 1 s latency budget: fine resolution from 10 ms (a tiny model's plan) to 10 s (a paper
# model's CEM baseline on CPU); slower lands in +Inf.
REQUEST_BUCKETS = (0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 0.75, 1.0, 1.5, 2.5, 5.0, 10.0)
STAGE_BUCKETS = (0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0)


class ServerMetrics:
    """All metrics of one server. ``latency_budget_s``: a plan slower than this counts as a
    budget violation (``--latency-budget-ms``)."""

    def __init__(self, latency_budget_s: float = 1.0, registry: CollectorRegistry | None = None):
        self.registry = registry if registry is not None else CollectorRegistry()
        self.latency_budget_s = latency_budget_s
        r = self.registry
        self.request_duration = Histogram("hydra_request_duration_seconds", "RPC duration by method and status code",
                                          ("rpc", "code"), buckets=REQUEST_BUCKETS, registry=r)
        self.stage_duration = Histogram("hydra_plan_stage_duration_seconds", "Time per planning stage",
                                        ("stage",), buckets=STAGE_BUCKETS, registry=r)
        self.plan_duration = Histogram("hydra_plan_duration_seconds", "Server-side time per plan, receipt to reply",
                                       ("planner",), buckets=REQUEST_BUCKETS, registry=r)
        self.budget_violations = Counter("hydra_latency_budget_violations", "Plans slower than the latency budget",
                                         ("rpc",), registry=r)
        self.queue_depth = Gauge("hydra_queue_depth", "Jobs waiting for the model worker", registry=r)
        self.in_flight = Gauge("hydra_requests_in_flight", "RPCs being handled", ("rpc",), registry=r)
        self.drive_sessions = Gauge("hydra_drive_sessions_active", "Open Drive sessions", registry=r)
        self.observations_received = Counter("hydra_observations_received", "Drive observations received",
                                             registry=r)
        self.observations_dropped = Counter("hydra_observations_dropped",
                                            "Drive observations superseded by a newer one before planning",
                                            registry=r)
        self.candidates = Counter("hydra_candidates_evaluated", "Candidate trajectories scored", ("planner",),
                                  registry=r)
        self.elite_cost = Gauge("hydra_plan_elite_cost", "Cost terms of the last plan's elite", ("planner", "term"),
                                registry=r)
        self.model_info = Info("hydra_model", "The loaded model", registry=r)
        self.budget_gauge = Gauge("hydra_latency_budget_seconds", "The configured latency budget", registry=r)
        self.budget_gauge.set(latency_budget_s)
        self._http = None

    def observe_request(self, rpc: str, code: str, seconds: float) -> None:
        self.request_duration.labels(rpc=rpc, code=code).observe(seconds)

    def observe_plan(self, rpc: str, plan, stages_s: dict[str, float], total_s: float) -> None:
        """One plan: its stage times (seconds), total, candidates and elite cost terms; counts a
        budget violation when ``total_s`` exceeds the latency budget."""
        for stage in STAGES:
            if stage in stages_s:
                self.stage_duration.labels(stage=stage).observe(max(0.0, stages_s[stage]))
        self.plan_duration.labels(planner=plan.planner).observe(total_s)
        if total_s > self.latency_budget_s:
            self.budget_violations.labels(rpc=rpc).inc()
        self.candidates.labels(planner=plan.planner).inc(int(plan.candidate_costs.shape[0]))
        for term, value in plan.cost_terms.items():
            self.elite_cost.labels(planner=plan.planner, term=term).set(value)

    def set_model_info(self, info: dict[str, str]) -> None:
        self.model_info.info({k: str(v) for k, v in info.items()})

    def exposition(self) -> bytes:
        """The text exposition format, as a scrape would see it."""
        return generate_latest(self.registry)

    def start_http(self, port: int, host: str = "127.0.0.1") -> int:
        """Serve /metrics on ``host:port`` (0 = any free port); returns the bound port."""
        self._http, _ = start_http_server(port, addr=host, registry=self.registry)
        return int(self._http.server_port)

    def stop_http(self) -> None:
        if self._http is not None:
            self._http.shutdown()
            self._http.server_close()
            self._http = None
