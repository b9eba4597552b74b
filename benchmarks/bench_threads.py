"""Why torch compute stays on one thread: a DLP plan on the model-worker thread when that thread's
OpenMP team is the process's only one, against the same plan once another thread has also run
torch kernels (as it did when ``hydra-server`` loaded its model on the main thread).

    python benchmarks/bench_threads.py [--preset small] [--repeats 7] [--threads N]

Each case runs in its own fresh process (a thread team, once made, lives as long as its thread):

- ``alone``: the model is built on a thread that exits; plans run on a second thread.
- ``second_team``: the model is built on the main thread, which stays alive; plans run on a
  second thread (two teams: libgomp throttles its spin-wait once teams outnumber the cores).
- ``main``: build and plans on the main thread (the reference for an in-process caller).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import threading
import time

CASES = ("alone", "second_team", "main")


def _case(case: str, preset: str, repeats: int, threads: int | None) -> dict:
    import numpy as np
    import torch

    from hydra_server.benchmarking.workloads import random_history
    from hydra_server.model import HydraModel, get_preset
    from hydra_server.planning.registry import build_planner
    from hydra_server.planning.types import Goal
    from hydra_server.serving.worker import run_in_fresh_thread

    if threads:
        torch.set_num_threads(threads)
    cfg = get_preset(preset)

    def build():
        torch.manual_seed(0)
        model = HydraModel(cfg).eval()
        history = random_history(cfg, torch.device("cpu"), torch.Generator().manual_seed(0), images=True)
        return model, history

    def plans(model, history):
        planner = build_planner("dlp", model, iterations=3, candidates=18, horizon=min(12, cfg.horizon))
        goal = Goal(position=[6.0, 1.0])
        planner.plan(history, goal, generator=torch.Generator().manual_seed(1))  # warm-up
        ms = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            planner.plan(history, goal, generator=torch.Generator().manual_seed(1))
            ms.append((time.perf_counter() - t0) * 1e3)
        return float(np.median(ms))

    if case == "main":
        return {"case": case, "plan_ms_p50": plans(*build()), "threads": torch.get_num_threads()}
    built = run_in_fresh_thread(build) if case == "alone" else build()
    out: dict = {}
    t = threading.Thread(target=lambda: out.update(plan_ms_p50=plans(*built)))
    t.start()
    t.join()
    return {"case": case, **out, "threads": torch.get_num_threads()}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="small")
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--case", choices=CASES, help=argparse.SUPPRESS)  # one case, in this process
    args = ap.parse_args(argv)
    if args.case:
        print(json.dumps(_case(args.case, args.preset, args.repeats, args.threads)))
        return 0
    rows = {}
    for case in CASES:
        cmd = [sys.executable, __file__, "--case", case, "--preset", args.preset, "--repeats", str(args.repeats)]
        if args.threads:
            cmd += ["--threads", str(args.threads)]
        rows[case] = json.loads(subprocess.run(cmd, check=True, capture_output=True, text=True).stdout.splitlines()[-1])
    ref = rows["alone"]["plan_ms_p50"]
    print(f"preset={args.preset} DLP 3x18x12, {rows['alone']['threads']} torch threads, p50 of {args.repeats}")
    for case in CASES:
        ms = rows[case]["plan_ms_p50"]
        print(f"{case:12s} {ms:8.1f} ms  x{ms / ref:.2f} of 'alone'")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
