"""Load and soak: R simulated robots in Drive sessions plus unary Plan callers against one
hydra-server, over loopback, for a bounded time; reports throughput, latency percentiles, stale
drops, errors and the server's memory over the run.

    python benchmarks/soak.py --checkpoint preset:tiny --robots 8 --planners 2 --minutes 3 [--json FILE]

The server is a real ``hydra-server`` subprocess (its RSS is read from /proc, apart from the
robots'); each robot is a thread with a ``DriveSession`` that sends observations (random camera
frames, odometry integrated from its own commands) at ``--obs-hz`` and calls ``command(now)`` at
``--control-hz``. Drive latency is observation stamp -> plan accepted, sampled when the robot sees
its accepted-plan count go up (resolution: one control tick). Unary Plan latency is the call's
round trip. Server-side counters (observations dropped as superseded, status codes) come from
its /metrics endpoint. Memory: RSS after warm-up, then every ``--sample-s`` seconds; "growth" is
the end minus the median of the first third of the samples (the allocator settles early on).
"""
from __future__ import annotations

import argparse
import json
import math
import os
import re
import socket
import statistics
import subprocess
import sys
import threading
import time
import urllib.request

import numpy as np

from hydra_client import HydraClient, HydraError, observation
from hydra_server.timing import percentile


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _rss_mib(pid: int) -> float:
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


def _scrape(port: int) -> str:
    with urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=5) as r:
        return r.read().decode()


def _metric_sum(text: str, name: str, **labels) -> float:
    total = 0.0
    for line in text.splitlines():
        if not line.startswith(name):
            continue
        m = re.match(rf"{re.escape(name)}(\{{[^}}]*\}})?\s+(\S+)$", line)
        if not m:
            continue
        lab = m.group(1) or ""
        if all(f'{k}="{v}"' in lab for k, v in labels.items()):
            total += float(m.group(2))
    return total


class Robot(threading.Thread):
    def __init__(self, idx: int, target: str, image_size: int, args, stop: threading.Event):
        super().__init__(daemon=True, name=f"robot-{idx}")
        self.idx, self.target, self.size, self.args, self.stop = idx, target, image_size, args, stop
        self.latencies: list[float] = []
        self.stats = None
        self.commands = 0
        self.nonfinite = 0

    def run(self):
        a = self.args
        rng = np.random.default_rng(self.idx)
        client = HydraClient(self.target, timeout=10.0, robot_id=f"soak-{self.idx}")
        # A goal far ahead in odometry: the robot drives for the whole run.
        session = client.drive(goal_xy=(100.0, 5.0 * (self.idx - a.robots / 2)), goal_frame="odom",
                               iterations=a.iterations, candidates=a.candidates)
        x = y = yaw = 0.0
        v = w = 0.0
        tick = 1.0 / a.control_hz
        next_obs = time.monotonic()
        accepted = 0
        try:
            while not self.stop.is_set():
                now = time.monotonic()
                if now >= next_obs:
                    frame = rng.integers(0, 255, (self.size, self.size, 3), dtype=np.uint8)
                    session.send_observation(observation(now, frame, pose=(x, y, yaw), last_action=(v, w)))
                    next_obs += 1.0 / a.obs_hz
                v, w = session.command(now)
                self.commands += 1
                if not (math.isfinite(v) and math.isfinite(w)):
                    self.nonfinite += 1
                    v = w = 0.0
                st = session.stats(now)
                if st.plans_accepted > accepted and st.last_plan_age is not None:
                    self.latencies.append(st.last_plan_age)
                    accepted = st.plans_accepted
                x += v * math.cos(yaw) * tick
                y += v * math.sin(yaw) * tick
                yaw += w * tick
                time.sleep(tick)
        finally:
            self.stats = session.stats()
            session.close()
            client.close()


class Planner(threading.Thread):
    """Unary Plan calls back to back (a robot that plans on demand)."""

    def __init__(self, idx: int, target: str, image_size: int, context: int, args, stop: threading.Event):
        super().__init__(daemon=True, name=f"planner-{idx}")
        self.idx, self.target, self.size, self.k, self.args, self.stop = idx, target, image_size, context, args, stop
        self.latencies: list[float] = []
        self.errors: dict[str, int] = {}

    def run(self):
        rng = np.random.default_rng(1000 + self.idx)
        client = HydraClient(self.target, timeout=10.0, robot_id=f"plan-{self.idx}")
        try:
            while not self.stop.is_set():
                t = time.monotonic()
                hist = [observation(t - 0.25 * (self.k - 1 - i),
                                    rng.integers(0, 255, (self.size, self.size, 3), dtype=np.uint8),
                                    pose=(0.25 * i, 0.0, 0.0), last_action=(1.0, 0.0)) for i in range(self.k)]
                t0 = time.perf_counter()
                try:
                    client.plan(hist, goal_xy=(5.0, 1.0), iterations=self.args.iterations,
                                candidates=self.args.candidates)
                    self.latencies.append(time.perf_counter() - t0)
                except HydraError as e:
                    self.errors[e.code_name] = self.errors.get(e.code_name, 0) + 1
                    time.sleep(0.05)
                if self.args.plan_pause > 0:
                    time.sleep(self.args.plan_pause)
        finally:
            client.close()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", default="preset:tiny", help="hydra-server --checkpoint (default preset:tiny)")
    ap.add_argument("--robots", type=int, default=8, help="Drive sessions (default 8)")
    ap.add_argument("--planners", type=int, default=2, help="threads calling unary Plan (default 2)")
    ap.add_argument("--minutes", type=float, default=3.0, help="soak duration (default 3)")
    ap.add_argument("--obs-hz", type=float, default=4.0, help="observations per robot per second (default 4)")
    ap.add_argument("--control-hz", type=float, default=20.0, help="robot control loop rate (default 20)")
    ap.add_argument("--iterations", type=int, default=3, help="DLP iterations per plan (default 3)")
    ap.add_argument("--candidates", type=int, default=18, help="DLP candidates (default 18)")
    ap.add_argument("--plan-pause", type=float, default=0.1, help="pause between unary Plans, s (default 0.1)")
    ap.add_argument("--max-queue", type=int, default=16, help="server --max-queue (default 16)")
    ap.add_argument("--threads", type=int, default=0, help="server torch threads (0 = torch default)")
    ap.add_argument("--sample-s", type=float, default=10.0, help="RSS sampling period, s (default 10)")
    ap.add_argument("--json", help="write the report here")
    args = ap.parse_args(argv)
    if args.robots < 0 or args.planners < 0 or args.robots + args.planners == 0:
        ap.error("--robots/--planners: need at least one client")
    if not args.minutes > 0:
        ap.error("--minutes: expected > 0")

    port, mport = _free_port(), _free_port()
    env = dict(os.environ)
    if args.threads:
        env["OMP_NUM_THREADS"] = str(args.threads)
    cmd = [sys.executable, "-m", "hydra_server.serving.cli", "--checkpoint", args.checkpoint, "--port", str(port),
           "--metrics-port", str(mport), "--max-queue", str(args.max_queue), "--robot-ids", "",
           "--max-streams-per-client", str(max(8, args.robots + args.planners)), "--log-level", "WARNING"]
    server = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    target = f"127.0.0.1:{port}"
    try:
        probe = HydraClient(target, timeout=5.0)
        t_end = time.monotonic() + 120
        while True:
            try:
                info = probe.model_info()
                break
            except HydraError:
                if server.poll() is not None or time.monotonic() > t_end:
                    raise SystemExit(f"server did not start: {server.stderr.read()[-2000:]}")
                time.sleep(0.5)
        probe.close()
        rss = [(0.0, _rss_mib(server.pid))]
        stop = threading.Event()
        robots = [Robot(i, target, info.image_size, args, stop) for i in range(args.robots)]
        planners = [Planner(i, target, info.image_size, info.context_length, args, stop)
                    for i in range(args.planners)]
        t0 = time.monotonic()
        for th in (*robots, *planners):
            th.start()
        duration = args.minutes * 60.0
        while time.monotonic() - t0 < duration:
            time.sleep(min(args.sample_s, max(0.0, duration - (time.monotonic() - t0))))
            rss.append((time.monotonic() - t0, _rss_mib(server.pid)))
            print(f"t={rss[-1][0]:6.0f} s  server RSS {rss[-1][1]:7.1f} MiB", file=sys.stderr, flush=True)
        stop.set()
        for th in (*robots, *planners):
            th.join(30)
        elapsed = time.monotonic() - t0
        text = _scrape(mport)
    finally:
        server.terminate()
        try:
            server.wait(30)
        except subprocess.TimeoutExpired:
            server.kill()

    drive_lat = [x for r in robots for x in r.latencies]
    plan_lat = [x for p in planners for x in p.latencies]
    unary_errors: dict[str, int] = {}
    for p in planners:
        for k, v in p.errors.items():
            unary_errors[k] = unary_errors.get(k, 0) + v
    sts = [r.stats for r in robots if r.stats is not None]
    early = [m for t, m in rss if t <= elapsed / 3] or [rss[0][1]]
    codes = {}
    for line in text.splitlines():
        m = re.match(r'hydra_request_duration_seconds_count\{code="(\w+)",rpc="(\w+)"\}\s+(\S+)', line)
        if m and float(m.group(3)) > 0:
            codes[f"{m.group(2)}:{m.group(1)}"] = int(float(m.group(3)))
    report = {
        "checkpoint": args.checkpoint, "preset": info.preset, "robots": args.robots, "planners": args.planners,
        "duration_s": round(elapsed, 1), "obs_hz": args.obs_hz, "iterations": args.iterations,
        "candidates": args.candidates,
        "drive_plans": sum(s.plans_accepted for s in sts),
        "drive_plans_per_s": round(sum(s.plans_accepted for s in sts) / elapsed, 2),
        "drive_latency_ms": {q: round(percentile(drive_lat, p) * 1e3, 1) for q, p in (("p50", 50), ("p95", 95),
                                                                                ("p99", 99))},
        "unary_plans": len(plan_lat), "unary_plans_per_s": round(len(plan_lat) / elapsed, 2),
        "unary_latency_ms": {q: round(percentile(plan_lat, p) * 1e3, 1) for q, p in (("p50", 50), ("p95", 95),
                                                                                ("p99", 99))},
        "observations_sent": sum(s.observations_sent for s in sts),
        "server_observations_dropped": int(_metric_sum(text, "hydra_observations_dropped_total")),
        "server_observations_received": int(_metric_sum(text, "hydra_observations_received_total")),
        "client_plans_ignored_stale": sum(s.plans_ignored_stale for s in sts),
        "client_plans_ignored_late": sum(s.plans_ignored_late for s in sts),
        "client_plans_invalid": sum(s.plans_invalid for s in sts),
        "reconnects": sum(s.reconnects for s in sts),
        "deadman_stops": sum(s.deadman_stops for s in sts),
        "nonfinite_commands": sum(r.nonfinite for r in robots),
        "unary_errors": unary_errors,
        "server_status_counts": codes,
        "server_rss_mib": {"start": round(rss[0][1], 1), "end": round(rss[-1][1], 1),
                           "max": round(max(m for _, m in rss), 1),
                           "growth_after_warmup": round(rss[-1][1] - statistics.median(early), 1)},
        "rss_samples": [(round(t, 1), round(m, 1)) for t, m in rss],
    }
    print(json.dumps({k: v for k, v in report.items() if k != "rss_samples"}, indent=1))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(report, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
