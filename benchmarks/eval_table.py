"""The paper's planning table in closed loop: planner x scenario (Table global_planning) and the
avoidance-cost ablations (Table avoidance_cost_ablation), on one checkpoint.

Starts one ``hydra-server`` in-process on the checkpoint (port 0), runs ``hydra_sim.evaluate`` for
every requested row through ``hydra_client`` (the robot's own path), writes one JSON per row and
prints a Markdown table.

    python benchmarks/eval_table.py --checkpoint demo --seed 100 --trials 10 \
        --rows dlp:unobstructed dlp:obstructed dlp:corner mppi:obstructed dlp:obstructed:prior \
        --out eval_results/
"""
from __future__ import annotations

import argparse
import asyncio
import json
import sys
import threading
import time
from pathlib import Path

from hydra_client import HydraClient
from hydra_sim.evaluate import ABLATIONS, MAX_TIME, evaluate

PLANNERS = ("dlp", "cem", "mppi")
SCENARIOS = ("unobstructed", "obstructed", "corner")


def parse_row(text: str) -> tuple[str, str, str | None]:
    """``planner:scenario[:ablate]`` -> (planner, scenario, ablate)."""
    parts = text.split(":")
    if len(parts) not in (2, 3) or parts[0] not in PLANNERS or parts[1] not in SCENARIOS or (
            len(parts) == 3 and parts[2] not in ABLATIONS):
        raise argparse.ArgumentTypeError(
            f"row {text!r} is invalid: expected planner:scenario[:ablate] with planner in {PLANNERS}, "
            f"scenario in {SCENARIOS}, ablate in {ABLATIONS}")
    return parts[0], parts[1], (parts[2] if len(parts) == 3 else None)


def markdown(rows: list[dict]) -> str:
    head = ("| planner | scenario | ablate | SR | time (s) | collisions | plan p50 (ms) | plan p95 (ms) | "
            "iterations | seeds |\n|---|---|---|---|---|---|---|---|---|---|")
    lines = [head]
    for s in rows:
        t, sd = s["traversal_time_s"], s["traversal_time_std_s"]
        seeds = sorted({r["scene_seed"] for r in s["per_trial"]})
        lines.append(
            f"| {s['planner']} | {s['scenario']} | {s['ablate'] or '-'} | {s['successes']}/{s['trials']} | "
            f"{'-' if t is None else f'{t:.1f} ± {sd:.1f}'} | {s['collisions']} | "
            f"{s['plan_time_p50_ms']:.0f} | {s['plan_time_p95_ms']:.0f} | {s['iterations_done_mean']:.2f} | "
            f"{seeds[0]}-{seeds[-1]} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", default="demo", help="FILE, preset:NAME or demo")
    ap.add_argument("--device", default="auto")
    ap.add_argument("--rows", nargs="+", type=parse_row,
                    default=[parse_row(f"dlp:{s}") for s in SCENARIOS])
    ap.add_argument("--trials", type=int, default=10)
    ap.add_argument("--seed", type=int, default=100, help="first scene seed (5 headings per scene)")
    ap.add_argument("--max-time", type=float, default=MAX_TIME)
    ap.add_argument("--out", default="eval_results", help="folder for one JSON per row and table.md")
    ap.add_argument("--weights", default="", metavar="TERM=V[,TERM=V...]",
                    help="KPC weights for every row (e.g. prior=0.02); an ablation still zeroes its term")
    ap.add_argument("--threads", type=int, default=None,
                    help="torch CPU threads (default: torch's); 1 lets two evaluations share two cores")
    args = ap.parse_args(argv)
    try:
        weights = {k: float(v) for k, v in (kv.split("=") for kv in args.weights.split(",") if kv)}
    except ValueError:
        ap.error(f"--weights {args.weights!r}: expected TERM=NUMBER[,TERM=NUMBER...]")
    if args.threads is not None:
        import torch

        torch.set_num_threads(args.threads)

    from hydra_server.serving.cli import load_model
    from hydra_server.serving.server import create_server

    loaded = load_model(args.checkpoint, args.device)
    loop = asyncio.new_event_loop()
    threading.Thread(target=loop.run_forever, daemon=True).start()
    server, port = asyncio.run_coroutine_threadsafe(
        create_server(loaded.model, port=0, reflection=False, trained=loaded.trained,
                      checkpoint_metadata=loaded.metadata), loop).result(300)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    done = []
    try:
        with HydraClient(f"127.0.0.1:{port}", timeout=600.0) as client:
            info = client.model_info()
            for planner, scenario, ablate in args.rows:
                t0 = time.perf_counter()

                def progress(i, r):
                    status = "success" if r.success else ("collision" if r.collided else "timeout")
                    print(f"  [{planner}:{scenario}:{ablate or '-'} {i + 1}/{args.trials}] seed {r.scene_seed} yaw "
                          f"{r.start_yaw_offset_deg:+.0f}: {status} {r.time_s:.1f} s, {r.plans} plans, "
                          f"final {r.final_distance_m:.2f} m", flush=True)

                s = evaluate(client, family=scenario, planner=planner, trials=args.trials, seed=args.seed,
                             ablate=ablate, image_size=info.image_size, context_length=info.context_length,
                             max_time=args.max_time, progress=progress, weights=weights or None)
                s["model"] = {"preset": info.preset, "trained": info.trained, "checkpoint": args.checkpoint}
                s["wall_s"] = time.perf_counter() - t0
                s["max_time_s"] = args.max_time
                name = f"{planner}_{scenario}" + (f"_no-{ablate}" if ablate else "")
                (out / f"{name}.json").write_text(json.dumps(s, indent=2))
                done.append(s)
                print(markdown([s]).splitlines()[-1], flush=True)
    finally:
        asyncio.run_coroutine_threadsafe(server.stop(grace=1.0), loop).result(60)
        loop.call_soon_threadsafe(loop.stop)
    table = markdown(done)
    (out / "table.md").write_text(table + "\n")
    print(table)
    return 0


if __name__ == "__main__":
    sys.exit(main())
