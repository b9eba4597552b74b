"""DLP/MPPI plan time on torch fp32, torch bf16 autocast and ONNX Runtime (encoder, decoder and
heads exported; ``--onnx``), on the same model and inputs, interleaved.

    python benchmarks/bench_precision.py [--preset small] [--repeats 5] [--threads N] [--onnx]

Prints p50 per path, the speedup over fp32, and how far each plan is from the fp32 one (same
seed): max |actions| difference and the relative difference of the elite's total cost.
"""
from __future__ import annotations

import argparse
import statistics
import time

import torch

from hydra_server.benchmarking.workloads import build_planners, random_history
from hydra_server.model.config import get_preset
from hydra_server.model.hydra import HydraModel
from hydra_server.planning.types import Goal
from hydra_server.model.precision import autocast_context, fast_bf16


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="small")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--planners", default="dlp,mppi")
    ap.add_argument("--onnx", action="store_true", help="also time the ONNX Runtime path")
    ap.add_argument("--no-tune-malloc", action="store_true", help="glibc malloc defaults (hydra-server tunes it)")
    args = ap.parse_args(argv)
    if not args.no_tune_malloc:  # as hydra-server runs
        from hydra_server.serving.malloc import tune_malloc

        tune_malloc()
    if args.threads:
        torch.set_num_threads(args.threads)
    cfg = get_preset(args.preset)
    torch.manual_seed(0)
    model = HydraModel(cfg).eval()
    names = [n for n in args.planners.split(",") if n]
    history = random_history(cfg, "cpu", torch.Generator().manual_seed(0))
    goal = Goal(position=[6.0, 1.0])
    paths = {"fp32": (build_planners(model, names, 3, 18, cfg.horizon), autocast_context("fp32", "cpu")),
             "bf16": (build_planners(model, names, 3, 18, cfg.horizon), autocast_context("bf16", "cpu"))}
    if args.onnx:
        from hydra_server.model.onnx_runtime import use_onnxruntime

        torch.manual_seed(0)
        ort_model = use_onnxruntime(HydraModel(cfg).eval())  # same seed: the same weights
        paths["onnxruntime"] = (build_planners(ort_model, names, 3, 18, cfg.horizon), autocast_context("fp32", "cpu"))
    print(f"preset={args.preset} threads={torch.get_num_threads()} native bf16={fast_bf16('cpu')}")
    for name in names:
        times: dict[str, list[float]] = {k: [] for k in paths}
        plans = {}
        order = list(paths)
        for r in range(args.repeats + 1):
            for key in order if r % 2 == 0 else order[::-1]:
                planners, ctx = paths[key]
                t0 = time.perf_counter()
                with torch.inference_mode(), ctx():
                    plans[key] = planners[name].plan(history, goal, generator=torch.Generator().manual_seed(1))
                if r > 0:  # the first round warms up
                    times[key].append((time.perf_counter() - t0) * 1e3)
        p32 = statistics.median(times["fp32"])
        for key in paths:
            p = statistics.median(times[key])
            da = float(abs(plans[key].actions - plans["fp32"].actions).max())
            c32, ck = plans["fp32"].cost_terms["total"], plans[key].cost_terms["total"]
            print(f"{name:<5} {key:<12} p50 {p:8.1f} ms   speedup {p32 / p:4.2f}x   max|d actions| {da:.4f}   "
                  f"d cost {abs(ck - c32) / max(abs(c32), 1e-9):.2%}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
