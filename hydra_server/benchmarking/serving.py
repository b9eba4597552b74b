"""The serving side of ``hydra-bench``: Plan over loopback gRPC against the same plan in-process,
R concurrent robots against one server, and what a robot pays to build a request.

Everything runs in this one process (:class:`LoopbackServer`, a real server on 127.0.0.1 in a
background event-loop thread, and ordinary :class:`hydra_client.HydraClient` s), so client, server
and model worker share the cores and the GIL: on a machine with few cores read the concurrency
rows as a lower bound on what a dedicated server does. :func:`grpc_overhead` interleaves
in-process and gRPC plans in pairs so that machine-load drift hits both alike; :func:`concurrency`
runs R robots calling Plan back to back, batched or not; :func:`client_cost` times building a
request. What each row measures: docs/benchmarking.md §4.
"""

from __future__ import annotations

import asyncio
import math
import threading
import time

import numpy as np
import torch

from ..timing import percentile

__all__ = ["LoopbackServer", "synthetic_observations", "plan_request", "grpc_overhead", "concurrency",
           "client_cost", "batch_robots", "BATCH_METRIC"]

GOAL_XY = (6.0, 1.0)
# Robots per model pass, a histogram the batching worker observes once per batch (if it has one).
BATCH_METRIC = "hydra_batch_robots"


class LoopbackServer:
    """``with LoopbackServer(model) as srv: HydraClient(srv.target)``: a HydraServer on
    127.0.0.1 (any free port) in a background event-loop thread, stopped on exit.

    ``batch_max_robots`` / ``batch_window_ms``: ServerConfig's cross-robot batching (1 = off); a
    server without batching takes them and runs every plan on its own."""

    def __init__(self, model, max_queue: int = 16, start_timeout: float = 120.0, precision: str = "fp32", *,
                 batch_max_robots: int = 1, batch_window_ms: float = 2.0):
        self.model, self.max_queue, self.start_timeout = model, max_queue, start_timeout
        self.precision = precision
        self.batch_max_robots, self.batch_window_ms = batch_max_robots, batch_window_ms
        self.server = self.port = None
        self.loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None

    @property
    def target(self) -> str:
        return f"127.0.0.1:{self.port}"

    def __enter__(self) -> "LoopbackServer":
        from ..serving.server import create_server

        self.loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self.loop.run_forever, name="hydra-bench-server", daemon=True)
        self._thread.start()
        try:
            fut = asyncio.run_coroutine_threadsafe(
                create_server(self.model, port=0, max_queue=self.max_queue, reflection=False,
                              precision=self.precision, batch_max_robots=self.batch_max_robots,
                              batch_window_ms=self.batch_window_ms), self.loop)
            self.server, self.port = fut.result(self.start_timeout)
        except BaseException:
            self._stop_loop()
            raise
        return self

    def _stop_loop(self) -> None:
        self.loop.call_soon_threadsafe(self.loop.stop)
        self._thread.join(10)
        if not self._thread.is_alive():
            self.loop.close()

    def __exit__(self, *exc) -> None:
        try:
            if self.server is not None:
                asyncio.run_coroutine_threadsafe(self.server.stop(grace=1.0), self.loop).result(30)
        finally:
            self._stop_loop()


def synthetic_observations(config, seed: int = 0, size: int | None = None) -> list:
    """K observations (oldest first) of a robot driving straight at 1 m/s at 4 Hz, each with a
    uniform-noise RGB frame (incompressible: the JPEG is as large and slow as a frame gets)."""
    from hydra_client import observation

    K, S = config.context_length, size or config.image_size
    rng = np.random.default_rng(seed)
    dt = config.dt
    return [observation(dt * t, rng.integers(0, 256, (S, S, 3), dtype=np.uint8), pose=(dt * t, 0.0, 0.0),
                        last_action=(1.0, 0.0)) for t in range(K)]


def plan_request(observations, *, iterations: int, candidates: int, horizon: int, seed: int, goal_xy=GOAL_XY):
    """The PlanRequest ``HydraClient.plan`` sends for these arguments (planner DLP)."""
    from hydra_client import requests as rq
    from hydra_client._proto import hydra_pb2 as pb
    from hydra_client.messages import history_to_proto

    return pb.PlanRequest(history=history_to_proto(observations), goal=rq.goal_proto(goal_xy),
                          options=rq.options_proto("dlp", iterations, candidates, horizon, None, None, None, seed,
                                                   False))


def grpc_overhead(model, server: LoopbackServer, *, iterations: int, candidates: int, horizon: int,
                  repeats: int = 20, warmup: int = 2, seed: int = 1, precision: str = "fp32") -> dict:
    """In-process vs loopback-gRPC DLP plans of one request, interleaved; times in ms. Both
    under ``precision`` (the server's, as ``server`` was started with it)."""
    from hydra_client import HydraClient

    from ..planning.registry import build_planner
    from ..serving import wire
    from ..model.precision import autocast_context

    autocast = autocast_context(precision, next(model.parameters()).device)
    c = model.config
    K, S = c.context_length, c.image_size
    obs = synthetic_observations(c, seed=0)
    req = plan_request(obs, iterations=iterations, candidates=candidates, horizon=horizon, seed=seed)
    planner = build_planner("dlp", model, iterations=iterations, candidates=candidates, horizon=horizon)

    def plan_here():
        # What the server does with the decoded request, minus the RPC: decode/validate, plan.
        t0 = time.perf_counter()
        entries = wire.decode_history(req.history, S, K)
        goal = wire.goal_spec(req.goal, S).resolve(entries[-1].pose)
        history = wire.build_history(entries, S, K)
        with autocast():
            plan = planner.plan(history, goal, generator=torch.Generator().manual_seed(seed))
        return plan, (time.perf_counter() - t0) * 1e3

    def in_process():
        # On the server's own model worker (the thread its plans run on, with its OpenMP team),
        # timed inside: a plan on any other thread would run under different threading.
        async def go():
            return (await server.server.worker.submit(lambda job: plan_here())).value

        return asyncio.run_coroutine_threadsafe(go(), server.loop).result()

    local, remote, server_total, per_call, iters = [], [], [], [], set()
    with HydraClient(server.target, timeout=120.0, robot_id="bench-overhead") as client:
        def over_grpc():
            return client.plan(obs, goal_xy=GOAL_XY, iterations=iterations, candidates=candidates, horizon=horizon,
                               seed=seed)

        for _ in range(warmup):
            in_process()
            over_grpc()
        for i in range(repeats):
            # Alternate which path goes first, so whatever one leaves behind (gRPC's threads
            # finishing a call, a warm cache) does not always land on the other.
            for fn in ((in_process, over_grpc) if i % 2 == 0 else (over_grpc, in_process)):
                t0 = time.perf_counter()
                p = fn()
                ms = (time.perf_counter() - t0) * 1e3
                if fn is in_process:
                    p_local, ms = p
                    local.append(ms)
                else:
                    p_remote = p
                    remote.append(ms)
                    server_total.append(p.timing["total_ms"])
                    # Everything but the work the in-process path also does (decode, then the
                    # worker's job), from the same call: no run-to-run noise in it.
                    per_call.append(ms - p.timing["image_decode_ms"] - p.timing["model_ms"])
            iters.add((p_local.iterations_done, p_remote.iterations_done))
        # The floor under any unary call on this host: an empty GetModelInfo back to back, and
        # after sitting idle as long as a plan takes (threads parked, caches cold): the part of
        # the overhead that is the host's wake-up, not this server's work.
        floor, floor_idle = [], []
        for gap, out in ((0.0, floor), (min(1.0, percentile(remote, 50) / 1e3), floor_idle)):
            for _ in range(3 if gap else 20):
                if gap:
                    time.sleep(gap)
                t0 = time.perf_counter()
                client.model_info()
                out.append((time.perf_counter() - t0) * 1e3)
    paired = [r - lo for lo, r in zip(local, remote)]
    transport = [r - s for r, s in zip(remote, server_total)]
    p50_l, p50_r = percentile(local, 50), percentile(remote, 50)
    return {
        "repeats": repeats, "iterations_done": sorted(iters),
        "request_bytes": req.ByteSize(),
        "in_process_ms": local, "grpc_ms": remote, "server_total_ms": server_total,
        "in_process_ms_p50": p50_l, "in_process_ms_p95": percentile(local, 95),
        "grpc_ms_p50": p50_r, "grpc_ms_p95": percentile(remote, 95),
        "server_total_ms_p50": percentile(server_total, 50),
        # Headline: the median of the per-pair differences (each pair ran back to back, so load
        # drift between pairs cancels); on a busy machine it is steadier than the next one.
        "overhead_ms_p50": percentile(paired, 50),
        "overhead_pct": 100.0 * percentile(paired, 50) / p50_l if p50_l > 0 else None,
        # Round trip minus the server's decode and model-worker job for the same call: what the
        # RPC adds (serialisation both ways, HTTP/2, handler, hand-offs to the decode pool and the
        # worker, reply packing). Exact per call, so it resolves a 2 ms budget that the paired
        # difference of two ~0.3 s plans (run-to-run noise of several ms) cannot.
        "overhead_per_call_ms": per_call,
        "overhead_per_call_ms_p50": percentile(per_call, 50),
        "overhead_per_call_ms_p95": percentile(per_call, 95),
        "empty_rpc_ms_p50": percentile(floor, 50), "empty_rpc_after_idle_ms_p50": percentile(floor_idle, 50),
        # The difference of the two medians.
        "overhead_median_diff_ms": p50_r - p50_l,
        # Client round trip minus the server's own receive-to-reply time: serialisation + HTTP/2.
        "transport_ms_p50": percentile(transport, 50),
    }


def batch_robots(server: LoopbackServer) -> tuple[float, float] | None:
    """(sum, count) of the server's ``hydra_batch_robots`` histogram over all its label sets, or
    None when the server registers no such metric (no batching worker): the mean batch over an
    interval is the difference of two readings' sums over that of their counts."""
    total = count = 0.0
    found = False
    for family in server.server.metrics.registry.collect():
        if family.name != BATCH_METRIC:
            continue
        for sample in family.samples:
            if sample.name == BATCH_METRIC + "_sum":
                total, found = total + sample.value, True
            elif sample.name == BATCH_METRIC + "_count":
                count += sample.value
    return (total, count) if found else None


def _robots_level(server: LoopbackServer, R: int, per_robot: int, call) -> dict:
    """R threads released together, each doing ``per_robot`` ``call(client)`` after one untimed."""
    from hydra_client import HydraClient

    clients = [HydraClient(server.target, timeout=300.0, robot_id=f"bench-{r}") for r in range(R)]
    lat: list[list[float]] = [[] for _ in range(R)]
    queue_ms: list[float] = []
    server_ms: list[float] = []
    ends = [0.0] * R
    errors: list[BaseException] = []
    gate = threading.Barrier(R + 1)
    lock = threading.Lock()

    def robot(r: int):
        try:
            call(clients[r])  # connect and warm the channel, untimed
        except BaseException as e:  # noqa: BLE001 -- reported after the join
            errors.append(e)
        gate.wait()
        try:
            for _ in range(per_robot):
                t0 = time.perf_counter()
                p = call(clients[r])
                lat[r].append((time.perf_counter() - t0) * 1e3)
                with lock:
                    queue_ms.append(p.timing["queue_ms"])
                    server_ms.append(p.timing["total_ms"])
        except BaseException as e:  # noqa: BLE001
            errors.append(e)
        ends[r] = time.perf_counter()

    threads = [threading.Thread(target=robot, args=(r,), name=f"bench-robot-{r}") for r in range(R)]
    try:
        for t in threads:
            t.start()
        gate.wait()
        t_start = time.perf_counter()
        batches0 = batch_robots(server)
        for t in threads:
            t.join()
        batches1 = batch_robots(server)
    finally:
        for cl in clients:
            cl.close()
    if errors:
        raise RuntimeError(f"concurrency R={R}: {len(errors)} robot(s) failed: {errors[0]!r}") from errors[0]
    wall = max(ends) - t_start
    pooled = [x for xs in lat for x in xs]
    n_batches = batches1[1] - batches0[1] if batches0 and batches1 else 0
    return {
        "robots": R, "batch_max_robots": server.batch_max_robots, "batch_window_ms": server.batch_window_ms,
        # Robots per model pass over the timed plans; None without the server's batch metric.
        "mean_batch_robots": (batches1[0] - batches0[0]) / n_batches if n_batches > 0 else None,
        "plans": len(pooled), "plans_per_robot": per_robot, "wall_s": wall,
        "plans_per_s": len(pooled) / wall if wall > 0 else float("nan"),
        "latency_ms_p50": percentile(pooled, 50), "latency_ms_p95": percentile(pooled, 95),
        "robot_latency_ms_p50": [percentile(xs, 50) for xs in lat],
        "server_queue_ms_p50": percentile(queue_ms, 50), "server_total_ms_p50": percentile(server_ms, 50),
    }


def concurrency(server: LoopbackServer, *, robots=(1, 2, 4, 8), plans: int = 32, iterations: int,
                candidates: int, horizon: int, config, seed: int = 1) -> list[dict]:
    """For each R: R threads, each with its own channel, each doing ``ceil(plans / R)`` (at least
    2) Plan calls back to back after one untimed call; one row per R."""
    obs = synthetic_observations(config, seed=0)

    def call(client):
        return client.plan(obs, goal_xy=GOAL_XY, iterations=iterations, candidates=candidates, horizon=horizon,
                           seed=seed, omit_candidates=True)

    rows = [_robots_level(server, R, max(2, math.ceil(plans / R)), call) for R in robots]
    base = rows[0]["plans_per_s"] if rows else None
    for row in rows:
        row["speedup_vs_first"] = row["plans_per_s"] / base if base else None
    return rows


def _median_us(fn, repeats: int) -> float:
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts)) * 1e6


def client_cost(config, sizes=None, repeats: int = 50, *, iterations: int, candidates: int, horizon: int) -> list[dict]:
    """Robot-side cost per frame size S (default: the model's, and the paper's 224 when it
    differs): one observation built (JPEG q90 of a noise frame), one PlanRequest of K observations
    built and serialised. Times in microseconds (median of ``repeats``)."""
    from hydra_client import observation
    from hydra_client import requests as rq
    from hydra_client._proto import hydra_pb2 as pb
    from hydra_client.messages import history_to_proto

    K = config.context_length
    sizes = sizes or sorted({config.image_size, 224})
    rng = np.random.default_rng(0)
    rows = []
    for S in sizes:
        frame = rng.integers(0, 256, (S, S, 3), dtype=np.uint8)
        obs_us = _median_us(lambda: observation(1.0, frame, pose=(1.0, 0.0, 0.0), last_action=(1.0, 0.0)), repeats)
        obs = synthetic_observations(config, seed=0, size=S)

        def build():
            return pb.PlanRequest(history=history_to_proto(obs), goal=rq.goal_proto(GOAL_XY),
                                  options=rq.options_proto("dlp", iterations, candidates, horizon, None, None, None,
                                                           1, False))

        req = build()
        build_us = _median_us(build, repeats)
        ser_us = _median_us(req.SerializeToString, repeats)
        data = req.SerializeToString()
        parse_us = _median_us(lambda: pb.PlanRequest.FromString(data), repeats)
        rows.append({
            "image_size": S, "observations": K, "jpeg_bytes": len(obs[-1].image.encoded),
            "observation_build_us": obs_us, "request_build_us": build_us, "request_serialize_us": ser_us,
            "request_parse_us": parse_us, "request_bytes": len(data),
            # A robot's cost per plan when it encodes only its newest frame and reuses the K-1 older
            # observations: one observation, one request build and one serialisation.
            "per_plan_us": obs_us + build_us + ser_us,
        })
    return rows
