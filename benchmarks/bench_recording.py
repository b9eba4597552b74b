"""What ``hydra-server --record`` adds to a plan: one server, blocks of plans alternating between the
recorder attached and detached, in one run (drift and load hit both alike).

    python benchmarks/bench_recording.py --checkpoint demo --plans 60 [--block 6] [--json OUT]

The recorder encodes and writes a plan after its reply, while the next plan runs, so what it
costs lands on the plans that follow. Blocks, with each block's first plan left out (it overlaps
the previous block's last record), compare the steady states: every plan beside a record, or none.

Per state: the server's plan time (receipt to reply, ``timing.total_ms``) and the client's round
trip, median and p99, and the differences. The recorder's JPEG/PNG encoding and writing run on
its own thread, so on a small CPU what it costs shows up as contention with the model worker.
Observations are incompressible noise frames (the JPEG/PNG worst case).
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time

import numpy as np

from hydra_client import HydraClient
from hydra_server.benchmarking.serving import synthetic_observations
from hydra_server.model.loading import load_model
from hydra_server.serving.worker import run_in_fresh_thread
from hydra_server.testing.server_thread import ServerThread


def _stats(xs: list[float]) -> dict:
    a = np.asarray(xs)
    return {"median_ms": float(np.median(a)), "p99_ms": float(np.percentile(a, 99)), "n": len(xs)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", default="demo")
    ap.add_argument("--plans", type=int, default=60, help="plans measured per state (recorder on, off)")
    ap.add_argument("--block", type=int, default=6, help="plans per block of one state (the first not measured)")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    loaded = run_in_fresh_thread(load_model, args.checkpoint, "cpu")
    cfg = loaded.model.config
    with tempfile.TemporaryDirectory() as d:
        srv = ServerThread(loaded.model, record_dir=d, trained=loaded.trained)
        recorder = srv.server.service.recorder
        client = HydraClient(srv.address, timeout=120.0, robot_id="bench")
        times: dict[str, dict[str, list[float]]] = {s: {"server": [], "rtt": []} for s in ("on", "off")}
        try:
            per_block = max(1, args.block - 1)
            blocks = 2 * -(-args.plans // per_block)
            i = 0
            for b in range(blocks + 2):  # the first two blocks warm up
                state = "on" if b % 2 == 0 else "off"
                srv.server.service.recorder = recorder if state == "on" else None
                for j in range(per_block + 1):
                    obs = synthetic_observations(cfg, seed=i)
                    t = time.perf_counter()
                    plan = client.plan(obs, goal_xy=(2.0, 0.5), seed=i + 1)
                    rtt = (time.perf_counter() - t) * 1e3
                    i += 1
                    if b >= 2 and j > 0 and len(times[state]["rtt"]) < args.plans:
                        times[state]["server"].append(plan.timing["total_ms"])
                        times[state]["rtt"].append(rtt)
        finally:
            srv.server.service.recorder = recorder
            client.close()
            srv.stop(grace=5.0)
        written, dropped = recorder.written, recorder.dropped
    out = {"checkpoint": args.checkpoint, "plans_per_state": args.plans, "records_written": written,
           "records_dropped": dropped,
           **{f"{state}_{k}": _stats(v) for state in times for k, v in times[state].items()}}
    for k in ("server", "rtt"):
        out[f"added_{k}_median_ms"] = out[f"on_{k}"]["median_ms"] - out[f"off_{k}"]["median_ms"]
        out[f"added_{k}_p99_ms"] = out[f"on_{k}"]["p99_ms"] - out[f"off_{k}"]["p99_ms"]
    print(f"{args.checkpoint}: {args.plans} plans per state, {written} records written, {dropped} dropped")
    print("| | recorder off | recorder on | added |")
    print("|---|---|---|---|")
    for k, name in (("server", "server plan time"), ("rtt", "client round trip")):
        for q in ("median", "p99"):
            off, on = out[f"off_{k}"][f"{q}_ms"], out[f"on_{k}"][f"{q}_ms"]
            print(f"| {name}, {q} | {off:.1f} ms | {on:.1f} ms | {on - off:+.1f} ms |")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=2)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
