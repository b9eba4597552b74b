"""DLP/MPPI plan time at fp32 and under bf16 autocast on the same model and inputs, interleaved.

    python benchmarks/bench_precision.py [--preset small] [--repeats 5] [--threads N]

Prints p50 per precision, the speedup, and how far the bf16 plan is from the fp32 one (same seed):
max |actions| difference and the relative difference of the elite's total cost.
"""
from __future__ import annotations

import argparse
import statistics
import time

import torch

from hydra_server.bench import build_planners, random_history
from hydra_server.model.config import get_preset
from hydra_server.model.hydra import HydraModel
from hydra_server.planning.types import Goal
from hydra_server.serving.precision import autocast_context, fast_bf16


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="small")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--planners", default="dlp,mppi")
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    cfg = get_preset(args.preset)
    torch.manual_seed(0)
    model = HydraModel(cfg).eval()
    names = [n for n in args.planners.split(",") if n]
    planners = build_planners(model, names, 3, 18, cfg.horizon)
    history = random_history(cfg, "cpu", torch.Generator().manual_seed(0))
    goal = Goal(position=[6.0, 1.0])
    ctx = {"fp32": autocast_context("fp32", "cpu"), "bf16": autocast_context("bf16", "cpu")}
    print(f"preset={args.preset} threads={torch.get_num_threads()} native bf16={fast_bf16('cpu')}")
    for name, planner in planners.items():
        times = {"fp32": [], "bf16": []}
        plans = {}
        for r in range(args.repeats + 1):
            for prec in ("fp32", "bf16") if r % 2 == 0 else ("bf16", "fp32"):
                t0 = time.perf_counter()
                with torch.inference_mode(), ctx[prec]():
                    plans[prec] = planner.plan(history, goal, generator=torch.Generator().manual_seed(1))
                if r > 0:  # the first round warms up
                    times[prec].append((time.perf_counter() - t0) * 1e3)
        p32, p16 = statistics.median(times["fp32"]), statistics.median(times["bf16"])
        da = float(abs(plans["bf16"].actions - plans["fp32"].actions).max())
        c32, c16 = plans["fp32"].cost_terms["total"], plans["bf16"].cost_terms["total"]
        print(f"{name:<5} fp32 p50 {p32:8.1f} ms   bf16 p50 {p16:8.1f} ms   speedup {p32 / p16:4.2f}x   "
              f"max|d actions| {da:.4f}   d cost {abs(c16 - c32) / max(abs(c32), 1e-9):.2%}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
