"""Cross-robot batching at the planner level: R robots' DLP plans made one after another against
the same R plans driven in lock-step by ``planning.batching.run_batched``, interleaved in one run.

    python benchmarks/bench_batching.py --checkpoint preset:small --robots 1 2 4 8 [--device cpu]

Prints ms per plan, the batched/sequential time ratio and whether the plans agree (the same
codes; largest pose difference), then writes ``--json`` if given. This is what decides whether
batching is on by default on a device: it pays when the ratio is below 1.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import numpy as np
import torch

from hydra_server.model.loading import load_model
from hydra_server.planning import Goal, History
from hydra_server.planning.batching import run_batched
from hydra_server.planning.registry import build_planner


def _requests(config, R: int, device) -> list[tuple[History, Goal]]:
    out = []
    for r in range(R):
        g = torch.Generator().manual_seed(100 + r)
        K, S = config.context_length, config.image_size
        hist = History(poses=torch.randn(K, 3, generator=g) * 0.3, actions=torch.rand(K, 2, generator=g),
                       images=(torch.rand(K, 3, S, S, generator=g) * 255).to(torch.uint8))
        out.append((hist, Goal(position=torch.tensor([2.0, 0.5 * r - 1.0]))))
    return out


def _sync(device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()


def measure(model, planner, R: int, repeats: int) -> dict:
    device = next(model.parameters()).device
    reqs = _requests(model.config, R, device)
    gens = lambda: [torch.Generator().manual_seed(10 + r) for r in range(R)]  # noqa: E731
    seq, bat = [], []
    for _ in range(repeats):  # interleaved: drift and load hit both alike
        _sync(device)
        t = time.perf_counter()
        alone = [planner.plan(h, g, generator=gen) for (h, g), gen in zip(reqs, gens())]
        _sync(device)
        seq.append(time.perf_counter() - t)
        t = time.perf_counter()
        batched = run_batched(model, [planner.plan_steps(h, g, generator=gen) for (h, g), gen in zip(reqs, gens())])
        _sync(device)
        bat.append(time.perf_counter() - t)
    same = all(np.array_equal(a.pose_codes, b.pose_codes) for a, b in zip(alone, batched))
    dpose = max(float(np.abs(a.poses - b.poses).max()) for a, b in zip(alone, batched))
    s, b = statistics.median(seq), statistics.median(bat)
    return {"robots": R, "sequential_ms_per_plan": 1e3 * s / R, "batched_ms_per_plan": 1e3 * b / R,
            "ratio": b / s, "same_codes": same, "max_pose_diff_m": dpose}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--checkpoint", default="preset:small")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--robots", type=int, nargs="+", default=[1, 2, 4, 8])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    loaded = load_model(args.checkpoint, args.device)
    model = loaded.model.eval()
    planner = build_planner("dlp", model)
    measure(model, planner, 2, 1)  # warm-up
    rows = [measure(model, planner, R, args.repeats) for R in args.robots]
    print(f"{args.checkpoint} on {args.device}, torch threads {torch.get_num_threads()}, DLP defaults")
    print("| robots | sequential ms/plan | batched ms/plan | batched/sequential | same codes | max pose diff (m) |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['robots']} | {r['sequential_ms_per_plan']:.0f} | {r['batched_ms_per_plan']:.0f} | "
              f"{r['ratio']:.2f} | {r['same_codes']} | {r['max_pose_diff_m']:.1e} |")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"checkpoint": args.checkpoint, "device": args.device, "threads": torch.get_num_threads(),
                       "rows": rows}, f, indent=2)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
