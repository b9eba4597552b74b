"""Plan round trip over loopback gRPC against the same DLP plan called in-process.

    python benchmarks/bench_grpc.py [--preset tiny|small] [--repeats 20]

Same model, same JPEG history, same goal and seed; the two paths are interleaved so drift in
machine load hits both alike. The in-process path includes the same JPEG decode the server does,
so the difference is the wire: serialisation, HTTP/2 on loopback, the worker hand-off.
"""

from __future__ import annotations

import argparse
import asyncio
import statistics
import threading
import time

import numpy as np
import torch

from hydra_client import HydraClient, observation
from hydra_server.model import HydraModel, get_preset
from hydra_server.planning import DiscreteLatentPlanner, Goal, History
from hydra_server.serving.server import create_server


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="small")
    ap.add_argument("--repeats", type=int, default=20)
    args = ap.parse_args(argv)
    cfg = get_preset(args.preset)
    torch.manual_seed(0)
    model = HydraModel(cfg).eval()
    K, S = cfg.context_length, cfg.image_size
    rng = np.random.default_rng(0)
    frames = [rng.integers(0, 255, (S, S, 3), dtype=np.uint8) for _ in range(K)]
    history = [observation(0.25 * t, frames[t], pose=(0.25 * t, 0.0, 0.0), last_action=(1.0, 0.0)) for t in range(K)]

    loop = asyncio.new_event_loop()
    threading.Thread(target=loop.run_forever, daemon=True).start()
    server, port = asyncio.run_coroutine_threadsafe(create_server(model, port=0), loop).result(120)
    client = HydraClient(f"127.0.0.1:{port}", timeout=60.0)

    import cv2

    planner = DiscreteLatentPlanner(model)

    def in_process():
        # The same work the server does per request: JPEG decode, then the plan.
        imgs = []
        for obs in history:
            bgr = cv2.imdecode(np.frombuffer(obs.image.encoded, np.uint8), cv2.IMREAD_COLOR)
            imgs.append(torch.from_numpy(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)).permute(2, 0, 1).float() / 255)
        poses = torch.tensor([[0.25 * (t - K + 1), 0.0, 0.0] for t in range(K)])
        hist = History(poses=poses, actions=torch.tensor([[1.0, 0.0]] * K), images=torch.stack(imgs))
        planner.plan(hist, Goal(position=[6.0, 1.0]), generator=torch.Generator().manual_seed(1))

    def over_grpc():
        client.plan(history, goal_xy=(6.0, 1.0), seed=1)

    for _ in range(2):
        in_process()
        over_grpc()
    local, remote = [], []
    for _ in range(args.repeats):
        for fn, out in ((in_process, local), (over_grpc, remote)):
            t0 = time.perf_counter()
            fn()
            out.append((time.perf_counter() - t0) * 1e3)
    client.close()
    asyncio.run_coroutine_threadsafe(server.stop(grace=1.0), loop).result(30)
    p50_l, p50_r = statistics.median(local), statistics.median(remote)
    print(f"preset={args.preset} repeats={args.repeats} threads={torch.get_num_threads()}")
    print(f"in-process DLP plan  p50 {p50_l:8.1f} ms")
    print(f"gRPC loopback Plan   p50 {p50_r:8.1f} ms")
    print(f"gRPC overhead        p50 {p50_r - p50_l:8.1f} ms  ({100 * (p50_r - p50_l) / p50_l:+.1f} %)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
