"""Prometheus metrics of one server, on its own registry (so a process - or a test - can run
several servers without duplicate-metric errors).

Names are in base units (``_seconds``, ``_bytes``, ``_total``) and every label has a bounded set
of values: the robot label is the client's robot id only when it is in the server's
``--robot-ids``, else ``other``, so a fleet cannot grow the series count by sending new ids. The
metric catalogue (name, type, labels, meaning) is deploy/README.md, "Metric catalogue", which
tests/test_deploy.py checks against this module.
"""

from __future__ import annotations

from collections.abc import Iterable

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, Info, generate_latest, start_http_server
from prometheus_client.core import GaugeMetricFamily

__all__ = ["ServerMetrics", "validate_robot_ids", "STAGES", "RPCS", "PLAN_RPCS", "OTHER_ROBOT", "MAX_ROBOT_IDS"]

STAGES = ("queue", "image_decode", "vae", "encode", "search", "decode")
RPCS = ("Plan", "FollowPath", "Imagine", "Drive", "GetModelInfo")
PLAN_RPCS = ("Plan", "FollowPath", "Drive")
OTHER_ROBOT = "other"
# Each robot id multiplies the plan-duration series by ~13 buckets x 3 RPCs x 5 planners.
MAX_ROBOT_IDS = 64
# Around a 1 s latency budget: fine resolution from 10 ms (a tiny model's plan) to 10 s (a paper
# model's CEM baseline on CPU); slower lands in +Inf.
REQUEST_BUCKETS = (0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 0.75, 1.0, 1.5, 2.5, 5.0, 10.0)
STAGE_BUCKETS = (0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0)


def _buckets_around(budget_s: float) -> tuple[float, ...]:
    """REQUEST_BUCKETS plus edges at 0.5x, 0.8x, 1x and 1.2x the budget, so "p95 over budget"
    and the violation ratio are read off a bucket edge rather than interpolated across one."""
    return tuple(sorted(set(REQUEST_BUCKETS) | {round(budget_s * f, 6) for f in (0.5, 0.8, 1.0, 1.2)}))


def validate_robot_ids(robot_ids: Iterable[str]) -> tuple[str, ...]:
    """The distinct robot ids allowed as label values; ValueError naming what is wrong."""
    robots = tuple(dict.fromkeys(str(r) for r in robot_ids))
    if len(robots) > MAX_ROBOT_IDS:
        raise ValueError(f"robot_ids: {len(robots)} ids given, expected at most {MAX_ROBOT_IDS} "
                         "(each one multiplies the plan-time series)")
    bad = [r for r in robots if not r or len(r) > 64 or r == OTHER_ROBOT]
    if bad:
        raise ValueError(f"robot_ids: {bad!r} invalid: expected non-empty ids of at most 64 characters, "
                         f"not {OTHER_ROBOT!r}")
    return robots


class _DeviceMemoryCollector:
    """CUDA memory of the model's device, read at scrape time (nothing when on the CPU)."""

    def __init__(self, device: str):
        self.device = device

    def describe(self):
        return []

    def collect(self):
        if not self.device.startswith("cuda"):
            return
        try:
            import torch

            dev = torch.device(self.device)
            values = {"allocated": torch.cuda.memory_allocated(dev), "reserved": torch.cuda.memory_reserved(dev),
                      "total": torch.cuda.get_device_properties(dev).total_memory}
        except Exception:  # noqa: BLE001 -- a scrape must never fail because the driver hiccups
            return
        g = GaugeMetricFamily("hydra_device_memory_bytes", "Memory of the model's CUDA device", labels=("kind",))
        for kind, v in values.items():
            g.add_metric((kind,), float(v))
        yield g


class ServerMetrics:
    """All metrics of one server.

    Args:
        latency_budget_s: a plan slower than this counts as a budget violation (``--latency-budget-ms``).
        robot_ids: the robot ids allowed as a label value (``--robot-ids``); others read ``other``.
        queue_capacity: the worker queue's bound (``--max-queue``), for saturation alerts.
        registry: where to register (default: a fresh one).
    """

    def __init__(self, latency_budget_s: float = 1.0, registry: CollectorRegistry | None = None, *,
                 robot_ids: Iterable[str] = (), queue_capacity: int | None = None):
        self.robot_ids = frozenset(validate_robot_ids(robot_ids))
        self.registry = registry if registry is not None else CollectorRegistry()
        self.latency_budget_s = latency_budget_s
        r = self.registry
        self.request_duration = Histogram("hydra_request_duration_seconds", "RPC duration by method and status code",
                                          ("rpc", "code"), buckets=_buckets_around(latency_budget_s), registry=r)
        self.stage_duration = Histogram("hydra_plan_stage_duration_seconds", "Time per planning stage",
                                        ("stage",), buckets=STAGE_BUCKETS, registry=r)
        self.plan_duration = Histogram("hydra_plan_duration_seconds", "Server-side time per plan, receipt to reply",
                                       ("rpc", "planner", "robot"), buckets=_buckets_around(latency_budget_s),
                                       registry=r)
        self.budget_violations = Counter("hydra_latency_budget_violations", "Plans slower than the latency budget",
                                         ("rpc", "robot"), registry=r)
        self.queue_depth = Gauge("hydra_queue_depth", "Jobs waiting for the model worker", registry=r)
        self.queue_capacity = Gauge("hydra_queue_capacity", "Jobs allowed to wait for the model worker",
                                    registry=r)
        if queue_capacity is not None:
            self.queue_capacity.set(queue_capacity)
        self.in_flight = Gauge("hydra_requests_in_flight", "RPCs being handled", ("rpc",), registry=r)
        self.drive_sessions = Gauge("hydra_drive_sessions_active", "Open Drive sessions", registry=r)
        self.observations_received = Counter("hydra_observations_received", "Drive observations received",
                                             registry=r)
        self.observations_dropped = Counter("hydra_observations_dropped",
                                            "Drive observations superseded by a newer one before planning",
                                            registry=r)
        self.iterations_requested = Counter("hydra_plan_iterations_requested", "Search iterations asked for",
                                            ("planner",), registry=r)
        self.iterations_completed = Counter("hydra_plan_iterations_completed",
                                            "Search iterations completed within the deadline", ("planner",),
                                            registry=r)
        self.anytime_cutoffs = Counter("hydra_plan_anytime_cutoffs",
                                       "Plans returned best-so-far because the deadline cut the search",
                                       ("planner",), registry=r)
        self.candidates = Counter("hydra_candidates_evaluated", "Candidate trajectories scored", ("planner",),
                                  registry=r)
        # Each plan's valid history frames: a hit came from the robot's frame cache, a miss was
        # VAE-encoded (all of them with the cache off).
        self.frame_cache_frames = Counter("hydra_frame_cache_frames", "History frames by frame cache hit or miss",
                                          ("result",), registry=r)
        # Cross-robot batching (--batch-max-robots > 1): plans per batched run and how long the
        # batch waited for company after its first plan.
        self.batch_robots = Histogram("hydra_batch_robots", "Plans sharing one batched run of the model worker",
                                      buckets=(1, 2, 3, 4, 6, 8, 12, 16, 32, 64), registry=r)
        self.batch_wait = Histogram("hydra_batch_wait_seconds", "Time a batch waited for more plans after its first",
                                    buckets=(0.0005, 0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1), registry=r)
        self.recording_dropped = Counter("hydra_recording_dropped",
                                         "Plan records dropped because the recorder's queue was full", registry=r)
        self.recording_errors = Counter("hydra_recording_errors", "Recorder failures (each one ends recording)",
                                        registry=r)
        self.auth_denied = Counter("hydra_auth_denied", "Calls refused for a missing or unknown bearer token",
                                   ("rpc",), registry=r)
        self.elite_cost = Gauge("hydra_plan_elite_cost", "Cost terms of the last plan's elite", ("planner", "term"),
                                registry=r)
        self.model_info = Info("hydra_model", "The loaded model", registry=r)
        self.model_parameters = Gauge("hydra_model_parameters", "Trainable parameters of the loaded model",
                                      registry=r)
        self.budget_gauge = Gauge("hydra_latency_budget_seconds", "The configured latency budget", registry=r)
        self.budget_gauge.set(latency_budget_s)
        # Zero-valued series from the start: rate() and "violations / plans" then read 0, not "no data".
        for rpc in RPCS:
            self.in_flight.labels(rpc=rpc)
            self.auth_denied.labels(rpc=rpc)
        for rpc in PLAN_RPCS:
            for robot in (*sorted(self.robot_ids), OTHER_ROBOT):
                self.budget_violations.labels(rpc=rpc, robot=robot)
        for result in ("hit", "miss"):
            self.frame_cache_frames.labels(result=result)
        self._device_collector: _DeviceMemoryCollector | None = None
        self._http = None

    def robot_label(self, robot_id: str) -> str:
        """The label value for a client's robot id: itself if configured, else ``other``."""
        return robot_id if robot_id in self.robot_ids else OTHER_ROBOT

    def observe_auth_denied(self, method: str) -> None:
        """A call the token interceptor refused; ``method`` is the full gRPC method path (only
        this service's and gRPC's own methods reach here, so the label set stays bounded)."""
        self.auth_denied.labels(rpc=method.rsplit("/", 1)[-1][:64]).inc()

    def observe_request(self, rpc: str, code: str, seconds: float) -> None:
        self.request_duration.labels(rpc=rpc, code=code).observe(seconds)

    def observe_batch(self, plans: int, wait_s: float) -> None:
        """One batchable run of the model worker: how many plans shared it, how long it waited."""
        self.batch_robots.observe(plans)
        self.batch_wait.observe(wait_s)

    def observe_plan(self, rpc: str, plan, stages_s: dict[str, float], total_s: float, robot_id: str = "") -> None:
        """One plan: its stage times (seconds), total, iterations, candidates, frame cache hits and
        misses (``plan.timing``'s frame counts) and elite cost terms; counts a budget violation
        when ``total_s`` exceeds the latency budget."""
        robot = self.robot_label(robot_id)
        for stage in STAGES:
            if stage in stages_s:
                self.stage_duration.labels(stage=stage).observe(max(0.0, stages_s[stage]))
        self.plan_duration.labels(rpc=rpc, planner=plan.planner, robot=robot).observe(total_s)
        if total_s > self.latency_budget_s:
            self.budget_violations.labels(rpc=rpc, robot=robot).inc()
        self.iterations_requested.labels(planner=plan.planner).inc(int(plan.iterations_requested))
        self.iterations_completed.labels(planner=plan.planner).inc(int(plan.iterations_done))
        cutoffs = self.anytime_cutoffs.labels(planner=plan.planner)
        if plan.iterations_done < plan.iterations_requested:
            cutoffs.inc()
        self.candidates.labels(planner=plan.planner).inc(int(plan.candidate_costs.shape[0]))
        self.frame_cache_frames.labels(result="hit").inc(int(plan.timing.get("vae_frames_cached", 0)))
        self.frame_cache_frames.labels(result="miss").inc(int(plan.timing.get("vae_frames_encoded", 0)))
        for term, value in plan.cost_terms.items():
            self.elite_cost.labels(planner=plan.planner, term=term).set(value)

    def set_device(self, device: str) -> None:
        """Export the device's memory at scrape time when it is a CUDA device."""
        if self._device_collector is None and device.startswith("cuda"):
            self._device_collector = _DeviceMemoryCollector(device)
            self.registry.register(self._device_collector)

    def set_model_info(self, info: dict[str, str]) -> None:
        self.model_info.info({k: str(v) for k, v in info.items()})
        if "trainable_parameters" in info:
            self.model_parameters.set(float(info["trainable_parameters"]))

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
