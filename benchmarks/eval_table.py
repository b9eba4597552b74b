"""The paper's planning table in closed loop: planner x scenario (Table global_planning), the
avoidance-cost ablations (Table avoidance_cost_ablation) and the reference rows, on one checkpoint.

Starts one ``hydra-server`` in-process on the checkpoint (port 0), runs ``hydra_sim.evaluate`` for
every requested row through ``hydra_client`` (the robot's own path), writes one JSON per row and
prints a Markdown table with each row's failure classes. ``expert`` (A* with the map: the
ceiling) and ``pursuit`` (straight at the goal without a map: the floor) rows need no model.

    python benchmarks/eval_table.py --checkpoint demo --seed 500 --trials 10 \
        --rows dlp:unobstructed dlp:obstructed dlp:corner expert:corner pursuit:obstructed \
        --charge-latency 0.9 --executor track --plot plots/ --out eval_results/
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
from hydra_client.planners import FOLLOW_MODES as FOLLOW_PATH_MODES
from hydra_client.planners import PLANNERS as SEARCH_PLANNERS
from hydra_sim.cli import charge_latency
from hydra_sim.evaluate import ABLATIONS, EXECUTORS, FOLLOW_MODES, MAX_TIME, OUTCOMES, REFERENCES, evaluate
from hydra_sim.scene import FAMILIES, FOLLOW_FAMILIES

PLANNERS = SEARCH_PLANNERS + REFERENCES
SCENARIOS = FAMILIES + FOLLOW_FAMILIES
# Path-following rows: follow-MODE follows the expert's route (hydra_sim.evaluate, --waypoint-spacing).
FOLLOWERS = tuple(f"follow-{m}" for m in FOLLOW_MODES)


def parse_row(text: str) -> tuple[str, str, str | None]:
    """``planner:scenario[:ablate]`` -> (planner, scenario, ablate); planner may be follow-cfg,
    follow-sampling or follow-dlp (path following of the expert's route)."""
    parts = text.split(":")
    if len(parts) not in (2, 3) or parts[0] not in PLANNERS + FOLLOWERS or parts[1] not in SCENARIOS or (
            len(parts) == 3 and parts[2] not in ABLATIONS):
        raise argparse.ArgumentTypeError(
            f"row {text!r} is invalid: expected planner:scenario[:ablate] with planner in {PLANNERS + FOLLOWERS}, "
            f"scenario in {SCENARIOS}, ablate in {ABLATIONS}")
    return parts[0], parts[1], (parts[2] if len(parts) == 3 else None)


def markdown(rows: list[dict]) -> str:
    head = ("| planner | executor | scenario | ablate | SR | failures | closest (m, median) | time (s) | "
            "track / cross-track err 1 s (m, mean) | plan p50 (ms) | charge | seeds |\n"
            "|---|---|---|---|---|---|---|---|---|---|---|---|")
    lines = [head]

    def num(v, fmt):
        return "-" if v is None or v != v else format(v, fmt)

    for s in rows:
        t, sd = s["traversal_time_s"], s["traversal_time_std_s"]
        seeds = sorted({r["scene_seed"] for r in s["per_trial"]})
        fails = ", ".join(f"{k} {s['outcomes'][k]}" for k in OUTCOMES if k != "success" and s["outcomes"].get(k))
        charge = s["charge_latency"] if isinstance(s["charge_latency"], str) else f"{s['charge_latency']:g} s"
        lines.append(
            f"| {s['planner']}{' @' + format(s['waypoint_spacing_m'], 'g') + ' m' if s.get('follow') else ''}"
            f"{' (Drive)' if s.get('via') == 'drive' else ''} | "
            f"{s['executor'] or '-'} | {s['scenario']} | {s['ablate'] or '-'} | "
            f"{s['successes']}/{s['trials']} | {fails or '-'} | {num(s['closest_approach_median_m'], '.2f')} | "
            f"{'-' if t is None else f'{t:.1f} ± {sd:.1f}'} | {num(s['tracking_error_1s_mean_m'], '.2f')} / "
            f"{num(s.get('cross_track_1s_mean_m'), '.2f')} | "
            f"{num(s['plan_time_p50_ms'], '.0f')} | {charge if s['planner'] not in REFERENCES else '-'} | "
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
    ap.add_argument("--executor", default="actions", choices=EXECUTORS,
                    help="actions: ACT-blended action chunks; track: PathTracker on the plans' pose paths")
    ap.add_argument("--charge-latency", default="measured", type=charge_latency, metavar="measured|SECONDS",
                    help="simulated seconds per plan: the measured latency or a fixed charge (the paper's 0.9)")
    ap.add_argument("--plot", metavar="DIR", help="a top-down PNG per trial in this folder")
    ap.add_argument("--via", default="unary", choices=("unary", "drive"),
                    help="follow-cfg/-sampling rows: unary FollowPath or one Drive session per trial")
    ap.add_argument("--waypoint-spacing", type=float, nargs="+", default=[2.0], metavar="M",
                    help="route waypoint spacing(s) in metres for follow-* rows (each row runs at each spacing)")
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

    from hydra_server.model.loading import load_model
    from hydra_server.serving.server import create_server

    if args.plot:
        Path(args.plot).mkdir(parents=True, exist_ok=True)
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
            jobs = [(p, sc, ab, sp) for p, sc, ab in args.rows
                    for sp in (args.waypoint_spacing if p in FOLLOWERS else [None])]
            for planner, scenario, ablate, spacing in jobs:
                t0 = time.perf_counter()
                follow = planner[len("follow-"):] if planner in FOLLOWERS else None

                def progress(i, r):
                    print(f"  [{planner}:{scenario}:{ablate or '-'} {i + 1}/{args.trials}] seed {r.scene_seed} yaw "
                          f"{r.start_yaw_offset_deg:+.0f}: {r.outcome} {r.time_s:.1f} s, {r.plans} plans, "
                          f"closest {r.closest_approach_m:.2f} m", flush=True)

                s = evaluate(client, family=scenario, planner=planner, trials=args.trials, seed=args.seed,
                             ablate=ablate, image_size=info.image_size, context_length=info.context_length,
                             max_time=args.max_time, progress=progress, weights=weights or None,
                             executor=args.executor, charge_latency=args.charge_latency, plot_dir=args.plot,
                             follow=follow, waypoint_spacing=spacing or 2.0,
                             via=args.via if follow in FOLLOW_PATH_MODES else "unary")
                s["model"] = {"preset": info.preset, "trained": info.trained, "checkpoint": args.checkpoint}
                s["wall_s"] = time.perf_counter() - t0
                s["max_time_s"] = args.max_time
                name = f"{planner}_{scenario}" + (f"_no-{ablate}" if ablate else "") + (
                    f"_{spacing:g}m" if follow else "") + ("_drive" if follow and s["via"] == "drive" else "")
                if planner not in REFERENCES:
                    name += f"_{args.executor}"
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
