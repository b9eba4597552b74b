"""R robots against a ``hydra-server`` in its own process, batching off and on, alternated.

    python benchmarks/bench_fleet_subprocess.py --checkpoint preset:small --robots 1 8 --batch 1 8 --rounds 2

``hydra-bench``'s concurrency rows run the robots' clients in the server's own process, so on a
small CPU the clients' threads compete with the server's. Here the server is a subprocess (as on
a workstation serving robots over the network) and each setting is measured ``--rounds`` times,
alternating, in one run. Prints plans/s and p50 latency per run.
"""

from __future__ import annotations

import argparse
import socket
import subprocess
import threading
import time

import numpy as np

from hydra_client import HydraClient
from hydra_server.benchmarking.serving import GOAL_XY, synthetic_observations
from hydra_server.model.loading import load_model


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def run(checkpoint: str, config, batch: int, R: int, plans: int) -> dict:
    port = _free_port()
    proc = subprocess.Popen(["hydra-server", "--checkpoint", checkpoint, "--port", str(port), "--metrics-port", "0",
                             "--batch-max-robots", str(batch), "--max-queue", str(max(16, 2 * R))],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        clients = [HydraClient(f"127.0.0.1:{port}", timeout=300) for _ in range(R)]
        clients[0].wait_ready(300)
        obs = [synthetic_observations(config, seed=r) for r in range(R)]
        for c, o in zip(clients, obs):  # warm-up
            c.plan(o, goal_xy=GOAL_XY, seed=1)
        latencies: list[float] = []
        per = max(2, plans // R)

        def robot(r: int) -> None:
            for i in range(per):
                t = time.perf_counter()
                clients[r].plan(obs[r], goal_xy=GOAL_XY, seed=i + 1)
                latencies.append(time.perf_counter() - t)

        t0 = time.perf_counter()
        threads = [threading.Thread(target=robot, args=(r,)) for r in range(R)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        wall = time.perf_counter() - t0
        for c in clients:
            c.close()
        return {"batch_max_robots": batch, "robots": R, "plans": len(latencies),
                "plans_per_s": len(latencies) / wall, "latency_ms_p50": 1e3 * float(np.median(latencies))}
    finally:
        proc.terminate()
        proc.wait(30)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", default="preset:small")
    ap.add_argument("--robots", type=int, nargs="+", default=[1, 8])
    ap.add_argument("--batch", type=int, nargs="+", default=[1, 8])
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--plans", type=int, default=32)
    args = ap.parse_args(argv)
    config = load_model(args.checkpoint, "cpu").model.config
    print("| robots | batch_max_robots | plans/s | p50 ms |")
    print("|---|---|---|---|")
    for R in args.robots:
        for _ in range(args.rounds):
            for b in args.batch:
                r = run(args.checkpoint, config, b, R, args.plans)
                print(f"| {R} | {b} | {r['plans_per_s']:.2f} | {r['latency_ms_p50']:.0f} |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
