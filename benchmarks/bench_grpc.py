"""Plan round trip over loopback gRPC against the same DLP plan called in-process.

    python benchmarks/bench_grpc.py [--preset tiny|small] [--repeats 20] [--threads N]

Same model, same JPEG history, same goal and seed; the two paths are interleaved so drift in
machine load hits both alike. The in-process path runs the server's own request decoding (JPEG
decode, validation, history assembly) and the plan, so the difference is the wire:
serialisation, HTTP/2 on loopback, the worker hand-off, the reply's packing and parsing.

A thin wrapper: the measurement is :func:`hydra_server.benchmarking.serving.grpc_overhead`,
which ``hydra-bench`` also runs (its ``grpc`` section, with concurrency and client-cost rows).
"""

from __future__ import annotations

import argparse

import torch

from hydra_server.bench import PAPER_CANDIDATES, PAPER_HORIZON, PAPER_ITERATIONS
from hydra_server.benchmarking.serving import LoopbackServer, grpc_overhead
from hydra_server.model import HydraModel, get_preset


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="small")
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--threads", type=int, default=None, help="torch intra-op threads (default: torch's)")
    args = ap.parse_args(argv)
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    cfg = get_preset(args.preset)
    torch.manual_seed(0)
    model = HydraModel(cfg).eval()
    h = min(PAPER_HORIZON, cfg.horizon)
    with LoopbackServer(model) as server:
        r = grpc_overhead(model, server, iterations=PAPER_ITERATIONS, candidates=PAPER_CANDIDATES, horizon=h,
                          repeats=args.repeats, warmup=2, seed=1)
    print(f"preset={args.preset} repeats={args.repeats} threads={torch.get_num_threads()}")
    print(f"in-process DLP plan  p50 {r['in_process_ms_p50']:8.1f} ms")
    print(f"gRPC loopback Plan   p50 {r['grpc_ms_p50']:8.1f} ms  (server total p50 {r['server_total_ms_p50']:.1f} ms)")
    print(f"gRPC overhead        p50 {r['overhead_ms_p50']:8.1f} ms  ({r['overhead_pct']:+.1f} %, paired; "
          f"difference of medians {r['overhead_median_diff_ms']:.1f} ms, transport {r['transport_ms_p50']:.1f} ms)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
