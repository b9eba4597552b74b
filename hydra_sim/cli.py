"""``hydra-sim``: the simulator's command line.

- ``hydra-sim record --out DIR --episodes N --seed S [--families F ...] [--image-size 64]
  [--workers 1] [--perturb-rate R [--perturb-duration LO HI] [--perturb-yaw-rate W]
  [--perturb-speed V] [--perturb-toward P] [--perturb-recovery replan|pursuit]]``: expert
  demonstrations in the GNM layout (see :mod:`hydra_sim.record`), with a summary (kept/discarded
  per family, frames, time); ``--perturb-rate`` > 0 records perturbed demonstrations (DART-style
  bursts the expert recovers from, with a per-trajectory ``perturbed.npy``; off by default).
- ``hydra-sim eval --server HOST:PORT --planner dlp|cem|mppi|expert|pursuit --scenario
  unobstructed|obstructed|corner --trials 10 --seed S [--ablate prior|vq|ent|img]
  [--executor actions|track] [--charge-latency measured|SECONDS] [--plot DIR] [--json FILE]
  [--follow cfg|sampling|dlp --waypoint-spacing M [--via unary|drive]]``:
  the closed-loop evaluation against a running ``hydra-server`` through ``hydra_client`` (see
  :mod:`hydra_sim.evaluate`); ``expert`` and ``pursuit`` are the reference rows (no server).
"""
from __future__ import annotations

import argparse
import math
import os
import sys

from hydra_client.command import (CommandParser, finite_float, int_in, non_negative_float, positive_float, positive_int,
                                  run_command, seed)
from hydra_client.planners import PLANNERS
from hydra_sim.evaluate import FOLLOW_MODES
from hydra_sim.scene import ALL_FAMILIES, FAMILIES, FOLLOW_FAMILIES

MAX_IMAGE_SIZE = 1024  # pixels a side: the paper's model sees 224
MAX_WORKERS = 256  # worker processes: more than any machine's cores
MAX_SIM_SECONDS = 86400.0  # simulated seconds a trial (or wall seconds a Plan call) may take: a day


def _families(values) -> list[str]:
    out = []
    for v in values:
        out += [f for f in v.split(",") if f]
    bad = [f for f in out if f not in ALL_FAMILIES]
    if bad:
        raise argparse.ArgumentTypeError(f"unknown families {bad}; choose from {', '.join(ALL_FAMILIES)}")
    return out


def charge_latency(text: str) -> float | None:
    """``measured`` -> None; a number of seconds >= 0 -> that number."""
    if text == "measured":
        return None
    try:
        v = float(text)
    except ValueError:
        v = -1.0
    if not (v >= 0 and v < 1e6):
        raise argparse.ArgumentTypeError(f"expected 'measured' or seconds >= 0, got {text!r}")
    return v


def _parser() -> argparse.ArgumentParser:
    ap = CommandParser(prog="hydra-sim", description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="command", required=True)
    rec = sub.add_parser("record", help="record expert demonstrations in the GNM layout")
    rec.add_argument("--out", required=True, help="output folder (one sub-folder per trajectory)")
    rec.add_argument("--episodes", type=positive_int, required=True, help="number of trajectories to record")
    rec.add_argument("--seed", type=seed, default=0, help="base seed (the output is a function of it)")
    rec.add_argument("--families", nargs="+", default=["training"],
                     help=f"scenario families, round-robin over episodes ({', '.join(ALL_FAMILIES)}); "
                          "default: training (a mix of all layouts plus free roaming)")
    rec.add_argument("--image-size", type=int_in(8, MAX_IMAGE_SIZE), default=64, help="square image side in pixels")
    rec.add_argument("--workers", type=int_in(1, MAX_WORKERS), default=1, help="parallel worker processes")
    rec.add_argument("--max-attempts", type=positive_int, default=5,
                     help="attempts per episode before giving it up (failed attempts are discarded)")
    rec.add_argument("--supersample", type=int_in(1, 8), default=2, help="render at k x size and downsample")
    rec.add_argument("--overwrite", action="store_true", help="allow a non-empty output folder")
    rec.add_argument("--quiet", action="store_true")
    pg = rec.add_argument_group(
        "perturbed demonstrations (DART-style; off unless --perturb-rate > 0)",
        "Bursts of a yaw-rate (and optionally speed) offset added to the expert's commands, which stay "
        "rate-limited, bounded and governed; the expert re-plans and recovers after each burst and a "
        "collision still discards the attempt. Writes perturbed.npy ((T+1,) bool) per trajectory; the GNM "
        "loader drops the training windows whose future actions include a perturbed one.")
    # --perturb-rate is checked after parsing, with the flags it switches on (_perturbation).
    pg.add_argument("--perturb-rate", type=float, default=0.0, metavar="R",
                    help="bursts per second of unperturbed driving (Poisson); 0 = off (default); suggested 0.1")
    pg.add_argument("--perturb-duration", type=positive_float, nargs=2, metavar=("LO", "HI"),
                    help="burst duration in seconds, uniform in [LO, HI] (default 1 2)")
    pg.add_argument("--perturb-yaw-rate", type=non_negative_float, metavar="W",
                    help="peak yaw-rate offset in rad/s; each burst draws 0.5-1 x W (default 1.2)")
    pg.add_argument("--perturb-speed", type=non_negative_float, metavar="V",
                    help="peak speed offset in m/s, each burst uniform in +-V (default 0: yaw only)")
    pg.add_argument("--perturb-toward", type=finite_float(0, 1), metavar="P",
                    help="probability that a burst turns toward the nearer obstacle (default 1; 0.5 = random side)")
    pg.add_argument("--perturb-recovery", choices=("replan", "pursuit"),
                    help="after a burst: re-plan A* from the current pose (default) or pursue the old path")
    ev = sub.add_parser("eval", help="closed-loop evaluation against a hydra-server")
    ev.add_argument("--server", help="HOST:PORT of a running hydra-server, or any gRPC target (dns:///NAME:PORT, "
                                     "ipv4:A:P,B:P: several servers, docs/client.md §6); not needed for expert/pursuit")
    ev.add_argument("--planner", default="dlp", choices=(*PLANNERS, "expert", "pursuit"),
                    help="expert = A* on the map (ceiling), pursuit = straight at the goal without a map (floor)")
    ev.add_argument("--scenario", default="obstructed", choices=FAMILIES + FOLLOW_FAMILIES)
    ev.add_argument("--follow", choices=FOLLOW_MODES,
                    help="follow the expert's A* route (waypoints ahead, odometry frame) with FollowPath's cfg "
                         "or sampling mode, or with DLP to the next waypoint, instead of planning to the goal")
    ev.add_argument("--waypoint-spacing", type=positive_float, default=2.0, metavar="M",
                    help="metres between the route's waypoints (with --follow)")
    ev.add_argument("--via", default="unary", choices=("unary", "drive"),
                    help="with --follow cfg|sampling: unary FollowPath calls, or one Drive session (PathUpdates)")
    ev.add_argument("--trials", type=positive_int, default=10)
    ev.add_argument("--seed", type=seed, default=0, help="first scene seed (5 headings per scene)")
    ev.add_argument("--ablate", choices=("prior", "vq", "ent", "img"), help="zero one KPC weight")
    ev.add_argument("--max-time", type=finite_float(0, MAX_SIM_SECONDS, lo_open=True), default=180.0,
                    help="simulated seconds per trial")
    ev.add_argument("--timeout", type=finite_float(0, MAX_SIM_SECONDS, lo_open=True), default=300.0,
                    help="deadline of each Plan call, seconds")
    ev.add_argument("--executor", default="actions", choices=("actions", "track"),
                    help="how the robot executes plans: their action chunks (ACT blending) or their pose "
                         "paths (PathTracker, odometry feedback)")
    ev.add_argument("--charge-latency", default="measured", type=charge_latency, metavar="measured|SECONDS",
                    help="simulated seconds each plan costs: the measured latency, or a fixed charge "
                         "(the paper's 0.9, say) to compare models across machines")
    ev.add_argument("--plot", metavar="DIR", help="write a top-down PNG per trial here")
    ev.add_argument("--json", help="write the summary and per-trial results here")
    ev.add_argument("--quiet", action="store_true")
    return ap


def _eval(args) -> int:
    import json

    from hydra_client import HydraClient, HydraError
    from hydra_sim.evaluate import evaluate

    from pathlib import Path

    from hydra_sim.evaluate import REFERENCES

    reference = args.planner in REFERENCES
    if not reference and not args.server:
        raise SystemExit(f"hydra-sim: error: eval: --planner {args.planner} needs --server HOST:PORT")
    if args.plot:
        Path(args.plot).mkdir(parents=True, exist_ok=True)

    def progress(i, r):
        if not args.quiet:
            print(f"[{i + 1}/{args.trials}] seed {r.scene_seed} yaw {r.start_yaw_offset_deg:+.0f} deg: {r.outcome} "
                  f"in {r.time_s:.1f} s, {r.plans} plans, closest {r.closest_approach_m:.2f} m, "
                  f"final distance {r.final_distance_m:.2f} m", flush=True)

    client = None if reference else HydraClient(args.server, timeout=args.timeout)
    info = None
    try:
        image_size, context_length = 64, 8
        if client is not None:
            info = client.model_info()
            image_size, context_length = info.image_size, info.context_length
        summary = evaluate(client, family=args.scenario, planner=args.planner, trials=args.trials, seed=args.seed,
                           ablate=args.ablate, image_size=image_size, context_length=context_length,
                           max_time=args.max_time, progress=progress, executor=args.executor,
                           charge_latency=args.charge_latency, plot_dir=args.plot, follow=args.follow,
                           waypoint_spacing=args.waypoint_spacing, via=args.via)
    except HydraError as e:
        raise SystemExit(f"hydra-sim: error: eval: {e}")
    finally:
        if client is not None:
            client.close()
    if info is not None:
        summary["model"] = {"preset": info.preset, "trained": info.trained}
    t = summary["traversal_time_s"]
    plan_t = "" if reference else (f", plan time p50 {summary['plan_time_p50_ms']:.0f} ms "
                                   f"p95 {summary['plan_time_p95_ms']:.0f} ms")
    print(f"{summary['planner']} on {args.scenario} (ablate={args.ablate}): success {summary['successes']}/{args.trials}, "
          f"outcomes {summary['outcomes']}, time {'-' if t is None else f'{t:.1f} s'}{plan_t}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(summary, f, indent=2)
    return 0


_PERTURB_FLAGS = {"perturb_duration": "duration", "perturb_yaw_rate": "yaw_rate", "perturb_speed": "speed",
                  "perturb_toward": "toward"}


def _perturbation(args):
    """The record subcommand's PerturbParams, or None when --perturb-rate is 0 (the default)."""
    given = [f"--{k.replace('_', '-')}" for k in (*_PERTURB_FLAGS, "perturb_recovery") if getattr(args, k) is not None]
    if not (math.isfinite(args.perturb_rate) and args.perturb_rate >= 0):
        raise SystemExit(f"hydra-sim: error: record: --perturb-rate must be >= 0 bursts/s, got {args.perturb_rate}")
    if args.perturb_rate == 0:
        if given:
            raise SystemExit(f"hydra-sim: error: record: {' '.join(given)} needs --perturb-rate > 0 (perturbation is off)")
        return None
    from hydra_sim.expert import PerturbParams

    kw = {field: getattr(args, k) for k, field in _PERTURB_FLAGS.items() if getattr(args, k) is not None}
    if kw.get("duration") is not None:
        kw["duration"] = tuple(kw["duration"])
    if args.perturb_recovery is not None:
        kw["replan"] = args.perturb_recovery == "replan"
    try:
        return PerturbParams(rate=args.perturb_rate, **kw)
    except ValueError as e:
        raise SystemExit(f"hydra-sim: error: record: {e}")


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    if args.command == "eval":
        return _eval(args)
    try:
        families = _families(args.families)
    except argparse.ArgumentTypeError as e:
        raise SystemExit(f"hydra-sim: error: record: {e}")
    if os.path.exists(args.out) and not os.path.isdir(args.out):
        raise SystemExit(f"hydra-sim: error: record: --out {args.out}: exists and is not a folder")
    perturb = _perturbation(args)
    from hydra_sim.record import record_dataset

    def progress(r, done, total):
        if not args.quiet:
            state = f"kept {r.name} ({r.frames} frames)" if r.kept else "FAILED (all attempts discarded)"
            disc = f", discarded {dict(r.discarded)}" if r.discarded else ""
            print(f"[{done}/{total}] episode {r.index} {r.family}: {state}{disc} in {r.seconds:.2f}s", flush=True)

    try:
        s = record_dataset(args.out, args.episodes, args.seed, families, args.image_size, args.workers,
                           args.max_attempts, args.supersample, args.overwrite, progress, perturb=perturb)
    except (FileExistsError, ValueError) as e:
        raise SystemExit(f"hydra-sim: error: record: {e}")
    print(f"recorded into {args.out}: kept {s['kept']}/{s['episodes_requested']} episodes, "
          f"discarded {s['discarded']} attempts, {s['frames']} frames in {s['seconds']:.1f}s "
          f"({s['frames_per_second']:.0f} frames/s, {args.workers} worker(s))")
    if "perturbation" in s:
        pz = s["perturbation"]
        print(f"  perturbed: {pz['bursts']} bursts, {pz['perturbed_steps']} perturbed steps "
              f"({100 * pz['perturbed_share']:.1f}% of the kept steps)")
    for f, v in s["per_family"].items():
        print(f"  {f}: kept {v['kept']}, discarded {v['discarded']} ({100 * v['discard_rate']:.1f}%)"
              + (f" {v['discarded_by_reason']}" if v["discarded"] else "")
              + (f", gave up on episodes {v['failed_indices']}" if v["failed_indices"] else ""))
    return 0 if s["kept"] == s["episodes_requested"] else 1


def cli() -> int:
    """The ``hydra-sim`` console script: :func:`main` inside :func:`hydra_client.command.run_command`."""
    return run_command(main, prog="hydra-sim")


if __name__ == "__main__":  # pragma: no cover
    sys.exit(cli())
