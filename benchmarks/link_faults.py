"""Link faults between a DriveSession and a real hydra-server: what the robot's command does.

    python benchmarks/link_faults.py [--preset tiny] [--threads 1] [--json FILE]

Each fault runs once, in a fresh session (hydra_server/testing/: TCP proxy, Drive reorder proxy,
simulated robot at 40 Hz with observations at 4 Hz, deadman 1 m/s^2, 2 rad/s^2, link timeout
0.5 s): drive until plans flow, inject the fault, hold it until the command is zero (or a fixed
time for faults that should not stop the robot), clear it, wait for the robot to move again.

Columns: what the command did; fault onset -> first command tick at exactly 0 (ms; ticks are 25 ms
apart, so up to one tick past the bound); the deadman bound for this
episode (last command the deadman passed through + its ramp-down time, from onset; ms); fault
cleared -> first non-zero command from a new plan (ms); plans the session rejected as stale
(older than, or as old as, an accepted one) and late (arrived at or after valid_until) during the
episode; reconnects. The same scenarios are asserted in tests/test_link_faults.py.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time

os.environ.setdefault("GRPC_VERBOSITY", "ERROR")  # transport INFO lines (e.g. GOAWAY) would split the table

import numpy as np
import torch

from hydra_client import Deadman, HydraClient  # noqa: E402
from hydra_server.model.config import get_preset  # noqa: E402
from hydra_server.model.hydra import HydraModel  # noqa: E402
from hydra_server.testing.fault_proxy import FaultProxy, ReorderProxy  # noqa: E402
from hydra_server.testing.robot_loop import ReplyTap, Robot, wait_until  # noqa: E402
from hydra_server.testing.server_thread import ServerThread  # noqa: E402

LINK_TIMEOUT = 0.5
KEEPALIVE = [("grpc.keepalive_time_ms", 1000), ("grpc.http2.ping_timeout_ms", 1000)]


class Episode:
    def __init__(self, address, options=None, stall_timeout=5.0):
        self.dm = Deadman(max_decel_v=1.0, max_decel_w=2.0, link_timeout=LINK_TIMEOUT)
        self.client = HydraClient(address, timeout=20.0, options=options)
        self.session = self.client.drive(goal_xy=(3.0, 0.0), goal_frame="odom", iterations=1, candidates=4,
                                         deadman=self.dm, backoff_initial=0.05, backoff_max=0.3,
                                         stall_timeout=stall_timeout, start=False)
        self.tap = ReplyTap(self.session)
        self.session.start()
        self.robot = Robot(self.session)

    def moving_since(self, t):
        """First non-zero command at or after t given while a plan accepted after t is held."""
        acc = self.tap.of("accepted", since=t)
        if not acc:
            return None
        for r in self.robot.since(acc[0][0]):
            if not r[3] and (r[1] != 0.0 or r[2] != 0.0):
                return r[0]
        return None

    def close(self):
        self.robot.stop()
        self.session.close()
        self.client.close()


def run(name, address, inject, clear, *, expect_stop=True, hold=2.0, options=None, stall_timeout=5.0,
        resume_wait=10.0, until=None):
    """One episode. ``hold``: how long a fault that should not stop the robot lasts; ``until``:
    a further condition (on the episode) to hold the fault for, after the command reached 0."""
    e = Episode(address, options=options, stall_timeout=stall_timeout)
    try:
        ok = wait_until(lambda: len(e.tap.of("accepted")) >= 3 and not e.dm.stopping, 20.0)
        if not ok:
            return {"fault": name, "command": f"never drove: {e.session.stats()}"}
        s0 = e.session.stats()
        t_fault = time.monotonic()
        inject()
        if expect_stop:
            wait_until(lambda: e.robot.first_zero_after(t_fault) is not None, 10.0)
            time.sleep(0.3)
            if until is not None:
                wait_until(lambda: until(e, t_fault), 10.0)
        else:
            time.sleep(hold)
        t_zero = e.robot.first_zero_after(t_fault)
        # The deadman bound of this episode: last pass-through command + its ramp-down time.
        valid = [r for r in e.robot.since(t_fault - 2.0) if not r[3] and r[0] <= (t_zero or np.inf)]
        bound = None
        if t_zero is not None and valid:
            t_v, v, w, _ = valid[-1]
            bound = t_v + e.dm.stop_time_bound(v, w) - t_fault
        ramp = [r for r in e.robot.since(t_fault) if r[3] and (r[1] != 0.0 or r[2] != 0.0)]
        t_clear = time.monotonic()
        if clear is not None:
            clear()
        else:
            t_clear = t_fault  # a fault that stays: resume is measured from its onset
        wait_until(lambda: e.moving_since(t_clear) is not None, resume_wait)
        t_move = e.moving_since(t_clear)
        time.sleep(0.3)
        s1 = e.session.stats()
        acc = [r[1] for r in e.tap.of("accepted")]  # observation stamps of the accepted plans
        if t_zero is None:
            did = "slowed (ramp), resumed before 0" if ramp else "kept driving"
        else:
            did = "ramped to 0" if ramp else "stepped to 0"
        if t_move is None:
            did += ", did not resume"
        ms = lambda x: None if x is None else round(1000 * x)  # noqa: E731
        return {
            "fault": name,
            "command": did,
            "to_zero_ms": ms(None if t_zero is None else t_zero - t_fault),
            "bound_ms": ms(bound),
            "resume_ms": ms(None if t_move is None else t_move - t_clear),
            "stale": s1.plans_ignored_stale - s0.plans_ignored_stale,
            "late": s1.plans_ignored_late - s0.plans_ignored_late,
            "reconnects": s1.reconnects - s0.reconnects,
            "accepted_increasing": all(b > a for a, b in zip(acc, acc[1:])),
            "ignored_never_executed": not ({r[1] for r in e.tap.replies if r[3] in ("stale", "late")}
                                           - {r[1] for r in e.tap.of("accepted")}) & e.robot.executed,
        }
    finally:
        e.close()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="tiny")
    ap.add_argument("--threads", type=int, default=1,
                    help="torch threads (1: the server shares a small CPU with the client and robot)")
    ap.add_argument("--json", metavar="FILE", help="also write the rows as JSON")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    model = HydraModel(get_preset(args.preset)).eval()
    srv = ServerThread(model)
    rows = []
    try:
        with FaultProxy(srv.port) as px:
            rows.append(run("stall (half-open link, all connections)", px.address, px.stall, px.unstall,
                            stall_timeout=30.0))

            def drop_outage():
                px.refuse(True)
                px.drop()
            rows.append(run("drop + link down until stopped", px.address, drop_outage, lambda: px.refuse(False)))
            rows.append(run("drop, instant reconnect", px.address, px.drop, None, expect_stop=False, hold=1.5))

            validity = 4 * 0.25
            info = HydraClient(srv.address, timeout=20.0)
            try:
                m = info.model_info()
                validity = m.horizon * m.dt
            finally:
                info.close()
            rows.append(run(f"delay {0.6 * validity:.1f} s each way (validity {validity:.1f} s)", px.address,
                            lambda: px.delay(0.6 * validity), lambda: px.delay(0.0), stall_timeout=30.0,
                            until=lambda e, t: len(e.tap.of("late", since=t)) >= 4))
            rows.append(run("half-open, default channel options", px.address,
                            lambda: px.stall(new_connections=False), None, stall_timeout=0.5, resume_wait=8.0))
            px.unstall()
            rows.append(run("half-open, keepalive options", px.address,
                            lambda: px.stall(new_connections=False), None, options=KEEPALIVE,
                            stall_timeout=0.5, resume_wait=8.0))
            px.unstall()

        with ReorderProxy(srv.address) as rp:
            def reorder_on():
                rp.reorder = True

            def reorder_off():
                rp.reorder = False
            rows.append(run("reorder (reply pairs swapped)", rp.address, reorder_on, reorder_off,
                            expect_stop=False, hold=2.0))

        port = srv.port
        state = {"srv": srv}

        def restart():
            state["srv"] = ServerThread(model, port=port)
        rows.append(run("server restart, same port", srv.address, srv.stop, restart))
    finally:
        srv.stop()
        if "state" in locals():
            state["srv"].stop()

    cols = [("fault", "fault", 42), ("command", "robot command", 31), ("to_zero_ms", "to 0 (ms)", 9),
            ("bound_ms", "bound (ms)", 10), ("resume_ms", "resume (ms)", 11), ("stale", "stale", 5),
            ("late", "late", 4), ("reconnects", "reconn.", 7)]
    fmt = lambda v: "-" if v is None else str(v)  # noqa: E731
    print(" | ".join(h.ljust(w) for _, h, w in cols))
    print("-|-".join("-" * w for *_, w in cols))
    for r in rows:
        print(" | ".join(fmt(r.get(k)).ljust(w) for k, _, w in cols))
    bad = [r["fault"] for r in rows if not (r.get("accepted_increasing", True) and r.get("ignored_never_executed", True))]
    print("accepted plans strictly newer, ignored plans never executed:", "yes" if not bad else f"NO: {bad}")
    if args.json:
        meta = {"preset": args.preset, "torch_threads": args.threads, "cpus": os.cpu_count(),
                "python": platform.python_version(), "link_timeout_s": LINK_TIMEOUT,
                "max_decel": [1.0, 2.0]}
        with open(args.json, "w") as f:
            json.dump({"meta": meta, "rows": rows}, f, indent=2)
    return 0 if not bad else 1


if __name__ == "__main__":
    sys.exit(main())
