"""Drive failover between real hydra-servers on loopback: what the robot's command does when the
server holding its stream dies.

    python benchmarks/failover.py [--runs 5] [--process-runs 3] [--ramp-runs 3] [--json FILE]

One client over a fleet (hydra_server/testing/fleet.py), a Drive session with the robot's
defaults (Deadman 1 m/s^2, 2 rad/s^2, 0.5 s link timeout; LinkOptions backoff 0.1 s doubling to
2 s) and the 40 Hz robot loop of hydra_server/testing/robot_loop.py (observations at 4 Hz), tiny
model, one torch thread. Scenarios (hydra_server/testing/failover.py, asserted in
tests/test_fleet.py):

- ``thread``: in-process servers; the holder's gRPC server is stopped at once, without a drain.
  One fleet of runs + 1 servers, each run kills the server the stream is on.
- ``process``: the same with ``hydra-server`` child processes and SIGKILL.
- ``ramp``: the only other server is still warming up (NOT_SERVING) when the holder dies, and is
  warmed up once the command is zero: the deadman's stop, then the reconnect.

Columns, ms from the kill: the dead server's last reply; the deadman's first command; the first
command at exactly zero; the deadman bound (last reply + link timeout + ramp time from the
fastest command of the 2 s before); the first plan of the new stream accepted; the first command
blended with it (the failover time). Medians per scenario at the end.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import time

os.environ.setdefault("GRPC_VERBOSITY", "ERROR")

import torch

from hydra_client import Deadman
from hydra_server.model.config import get_preset
from hydra_server.model.hydra import HydraModel
from hydra_server.testing.failover import DriveFailover
from hydra_server.testing.fleet import Fleet
from hydra_server.testing.robot_loop import wait_until

FIELDS = ("last_message", "deadman", "zero", "bound", "fresh_plan", "fresh_command")


def _row(scenario: str, times) -> dict:
    row = {"scenario": scenario, "before": times.before, "after": times.after}
    row.update({k: None if getattr(times, k) is None else round(1000 * getattr(times, k)) for k in FIELDS})
    return row


def kills(fleet, runs: int, scenario: str) -> list[dict]:
    """``runs`` failovers in one fleet of runs + 1 servers: each kills the stream's server."""
    ep = DriveFailover(fleet, deadman=Deadman())
    rows = []
    try:
        for _ in range(runs):
            if not ep.moving(ep.session.stats().plans_accepted + 3):
                raise RuntimeError(f"never drove: {ep.session.stats()}")
            ep.kill()
            rows.append(_row(scenario, ep.times()))
    finally:
        ep.close()
    return rows


def ramp(model) -> dict:
    with Fleet(model, n=2, cold=1) as fleet:
        ep = DriveFailover(fleet, deadman=Deadman())
        try:
            if not ep.moving():
                raise RuntimeError(f"never drove: {ep.session.stats()}")
            ep.kill()
            wait_until(lambda: ep.robot.first_zero_after(ep.t_kill) is not None, 15.0)
            fleet[1].warm_up()
            return _row("ramp", ep.times())
        finally:
            ep.close()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=5, help="in-process failovers (one fleet of runs + 1)")
    ap.add_argument("--process-runs", type=int, default=3, help="SIGKILL failovers (0 = none)")
    ap.add_argument("--ramp-runs", type=int, default=3, help="failovers with no other server ready")
    ap.add_argument("--json", metavar="FILE", help="also write the rows as JSON")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    torch.manual_seed(0)
    model = HydraModel(get_preset("tiny")).eval()
    rows = []
    with Fleet(model, n=args.runs + 1) as fleet:
        rows += kills(fleet, args.runs, "thread")
    if args.process_runs:
        with Fleet(processes=True, n=args.process_runs + 1) as fleet:
            rows += kills(fleet, args.process_runs, "process")
    rows += [ramp(model) for _ in range(args.ramp_runs)]

    cols = ("scenario", "last_message", "deadman", "zero", "bound", "fresh_plan", "fresh_command")
    print(" | ".join(cols))
    for r in rows:
        print(" | ".join("-" if r[c] is None else str(r[c]) for c in cols))
    medians = {}
    for scenario in dict.fromkeys(r["scenario"] for r in rows):
        mine = [r for r in rows if r["scenario"] == scenario]
        medians[scenario] = {c: statistics.median(r[c] for r in mine) if all(r[c] is not None for r in mine)
                             else None for c in FIELDS}
        print(f"median {scenario} ({len(mine)} runs):", medians[scenario])
    if args.json:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                                check=False).stdout.strip()
        import grpc

        meta = {"commit": commit, "python": sys.version.split()[0], "torch": torch.__version__, "grpcio": grpc.__version__,
                "machine": platform.processor() or platform.machine(), "cpus": os.cpu_count(),
                "load_average": os.getloadavg(), "when": time.strftime("%Y-%m-%d %H:%M")}
        with open(args.json, "w") as f:
            json.dump({"meta": meta, "rows": rows, "medians": medians}, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
