"""torch.compile of the intent decoder (the search loop's fixed-shape pass) against eager, per
precision, in one process with interleaved repeats.

    python benchmarks/bench_compile.py [--preset small] [--repeats 7] [--precision fp32,bf16]

Reports the compile (warm-up) time, plan p50 eager vs compiled and their ratio, and the largest
action difference between the two plans (same seed). The run happens on one thread whose OpenMP
team is the process's only one, with malloc tuned, as in hydra-server.
"""

from __future__ import annotations

import argparse
import time


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="small")
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--precision", default="fp32,bf16")
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--no-tune-malloc", action="store_true", help="glibc malloc defaults (hydra-server tunes it)")
    args = ap.parse_args(argv)
    if not args.no_tune_malloc:  # as hydra-server runs
        from hydra_server.serving.malloc import tune_malloc

        tune_malloc()

    import numpy as np
    import torch

    from hydra_server.benchmarking.workloads import random_history
    from hydra_server.model import HydraModel, get_preset
    from hydra_server.planning.registry import build_planner
    from hydra_server.planning.types import Goal
    from hydra_server.serving.compile import compile_decoder
    from hydra_server.model.precision import autocast_context
    from hydra_server.serving.worker import run_in_fresh_thread

    if args.threads:
        torch.set_num_threads(args.threads)

    def run():
        cfg = get_preset(args.preset)
        torch.manual_seed(0)
        model = HydraModel(cfg).eval()
        history = random_history(cfg, torch.device("cpu"), torch.Generator().manual_seed(0), images=True)
        planner = build_planner("dlp", model, horizon=min(12, cfg.horizon))
        goal = Goal(position=[6.0, 1.0])
        compiled = compile_decoder(model)
        compiled_forward = model.decoder.forward
        print(f"preset={args.preset} DLP 3x18x{planner.config.horizon or cfg.horizon}, "
              f"{torch.get_num_threads()} torch threads, p50 of {args.repeats} interleaved")
        for prec in args.precision.split(","):
            def plan():
                with autocast_context(prec, torch.device("cpu"))():
                    return planner.plan(history, goal, generator=torch.Generator().manual_seed(1))

            def use(name):
                if name == "eager":
                    model.decoder.__dict__.pop("forward", None)
                else:
                    model.decoder.forward = compiled_forward

            use("eager")
            plan()
            use("compiled")
            t0 = time.perf_counter()
            compiled.warm(lambda: plan())
            warm_s = time.perf_counter() - t0
            ms = {"eager": [], "compiled": []}
            plans = {}
            for i in range(args.repeats):
                for name in (("eager", "compiled") if i % 2 == 0 else ("compiled", "eager")):
                    use(name)
                    t0 = time.perf_counter()
                    plans[name] = plan()
                    ms[name].append((time.perf_counter() - t0) * 1e3)
            e, c = (float(np.median(ms[k])) for k in ("eager", "compiled"))
            diff = float(np.abs(plans["eager"].actions - plans["compiled"].actions).max())
            print(f"{prec:5s} eager {e:7.1f} ms  compiled {c:7.1f} ms  x{e / c:.2f}  "
                  f"(warm-up {warm_s:.1f} s, graphs {compiled.graphs}, max |action diff| {diff:.1e})")
        compiled.remove()

    run_in_fresh_thread(run)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
