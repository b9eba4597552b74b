"""Does the robot execute what the planner scored, and does the search cover the maneuvers?

On real simulator observations (the expert drives 2 s into a scene, that is the history), each
planner plans to goals at every bearing in -75..75 deg (15 deg apart, ``--distance`` m away):

- executed-vs-scored gap: the plan's actions integrated as a unicycle at its dt (what a robot
  executing the chunk open loop drives) against the plan's own poses: end-point gap as a
  fraction of the path length (p50, p90) and heading gap (p90, worst);
- search coverage: the spread (5th-95th percentile) of the candidates' end-point lateral offset
  and heading change, beside the same spread over 3 s windows of expert demonstrations
  (``training`` scenes, no rendering).

    python benchmarks/bench_execution.py --checkpoint demo --planners dlp mppi --json out.json
"""
from __future__ import annotations

import argparse
import json
import math
import sys

import numpy as np
import torch


def integrate(actions: np.ndarray, dt: float) -> np.ndarray:
    """Exact unicycle arcs from the origin: (h, 2) -> (h, 3)."""
    x = y = th = 0.0
    out = []
    for v, w in actions:
        half = w * dt / 2
        chord = v * dt * (math.sin(half) / half if abs(half) > 1e-9 else 1.0)
        x, y, th = x + chord * math.cos(th + half), y + chord * math.sin(th + half), th + 2 * half
        out.append((x, y, th))
    return np.array(out)


def _wrap(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


def histories(seeds, family="unobstructed", warm_steps=8):
    """(History, world) after the expert drove ``warm_steps`` steps in each scene."""
    from hydra_sim.expert import ExpertParams, PurePursuit, plan_path
    from hydra_sim.scene import generate_scenario
    from hydra_sim.world import SimWorld

    from hydra_server.model.geometry import to_frame
    from hydra_server.planning import History

    out = []
    for seed in seeds:
        for yaw in (-0.35, 0.0, 0.35):
            sc = generate_scenario(family, seed, start_yaw_offset=yaw)
            world = SimWorld(sc, image_size=64)
            params = ExpertParams()
            ctrl = PurePursuit(plan_path(sc, params), params, world.dt, grid=sc.occupancy())
            poses, images, actions, last = [], [], [], (0.0, 0.0)
            for _ in range(warm_steps):
                poses.append(world.pose())
                images.append(world.render())
                actions.append(last)
                v, w = ctrl(world.world_pose())
                world.step(v, w)
                last = world.velocity
            p = torch.tensor(np.array(poses), dtype=torch.float64)
            hist = History(poses=to_frame(p, p[-1]).float(), actions=torch.tensor(actions, dtype=torch.float32),
                           images=torch.from_numpy(np.stack(images)).permute(0, 3, 1, 2).contiguous())
            out.append(hist)
            world.close()
    return out


def demonstration_spread(episodes: int = 12, horizon: int = 12) -> dict:
    """5-95 % spread of end lateral offset and heading change over 3 s expert windows."""
    from hydra_sim.expert import ExpertParams, run_episode
    from hydra_sim.scene import generate_scenario
    from hydra_sim.world import SimWorld

    lat, yaw = [], []
    for i in range(episodes):
        sc = generate_scenario("training", 9000 + i)
        world = SimWorld(sc, image_size=16)
        ep = run_episode(world, ExpertParams.sample(9000 + i), render=False)
        world.close()
        P = ep.poses
        for t in range(0, len(P) - horizon, 2):
            o = P[t]
            c, s = math.cos(o[2]), math.sin(o[2])
            d = P[t + horizon] - o
            lat.append(-s * d[0] + c * d[1])
            yaw.append(_wrap(d[2]))
    return {"lateral_m": [float(np.percentile(lat, 5)), float(np.percentile(lat, 95))],
            "yaw_rad": [float(np.percentile(yaw, 5)), float(np.percentile(yaw, 95))], "windows": len(lat)}


def measure(planner, hists, distance: float, seed: int = 0) -> dict:
    from hydra_server.planning import Goal

    gaps, heads, lat, yaw = [], [], [], []
    rows = []
    for hi, hist in enumerate(hists):
        for bearing in range(-75, 76, 15):
            b = math.radians(bearing)
            goal = Goal(position=[distance * math.cos(b), distance * math.sin(b)])
            plan = planner.plan(hist, goal, generator=torch.Generator().manual_seed(seed + hi * 100 + bearing))
            ex = integrate(plan.actions, plan.dt)
            P = plan.poses
            length = float(np.linalg.norm(np.diff(np.vstack([[0, 0], P[:, :2]]), axis=0), axis=1).sum())
            gap = float(np.hypot(*(ex[-1, :2] - P[-1, :2])))
            head = float(abs(_wrap(ex[-1, 2] - P[-1, 2])))
            gaps.append(gap / max(length, 1e-6))
            heads.append(math.degrees(head))
            cp = plan.candidate_poses
            lat += list(cp[:, -1, 1])
            yaw += list(cp[:, -1, 2])
            rows.append({"history": hi, "bearing_deg": bearing, "path_m": length, "gap_m": gap,
                         "heading_gap_deg": math.degrees(head), "end_yaw_deg": math.degrees(float(P[-1, 2]))})
    return {
        "gap_fraction_p50": float(np.percentile(gaps, 50)), "gap_fraction_p90": float(np.percentile(gaps, 90)),
        "heading_gap_p90_deg": float(np.percentile(heads, 90)), "heading_gap_max_deg": float(max(heads)),
        "candidates_lateral_m": [float(np.percentile(lat, 5)), float(np.percentile(lat, 95))],
        "candidates_yaw_rad": [float(np.percentile(yaw, 5)), float(np.percentile(yaw, 95))],
        "per_plan": rows,
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", default="demo")
    ap.add_argument("--planners", nargs="+", default=["dlp"])
    ap.add_argument("--seeds", nargs="+", type=int, default=[100, 101], help="unobstructed scene seeds")
    ap.add_argument("--distance", type=float, default=3.0, help="goal distance (m)")
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--json")
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    from hydra_server.planning import CFGPathFollower, CodeMotionTable, DiscreteLatentPlanner, MPPIPlanner
    from hydra_server.planning import SamplingPathFollower
    from hydra_server.serving.cli import load_model

    model = load_model(args.checkpoint, "cpu").model
    motion = CodeMotionTable(model)
    planners = {"dlp": DiscreteLatentPlanner(model, motion=motion), "mppi": MPPIPlanner(model, motion=motion),
                "cfg": CFGPathFollower(model, motion=motion), "sampling": SamplingPathFollower(model, motion=motion)}
    hists = histories(args.seeds)
    out = {"demonstrations": demonstration_spread()}
    d = out["demonstrations"]
    print(f"demonstrations (3 s windows, {d['windows']}): lateral {d['lateral_m'][0]:+.2f}..{d['lateral_m'][1]:+.2f} m, "
          f"yaw {math.degrees(d['yaw_rad'][0]):+.0f}..{math.degrees(d['yaw_rad'][1]):+.0f} deg")
    for name in args.planners:
        r = measure(planners[name], hists, args.distance)
        out[name] = r
        print(f"{name}: executed-vs-scored end gap p50 {100 * r['gap_fraction_p50']:.1f} % p90 "
              f"{100 * r['gap_fraction_p90']:.1f} % of the path, heading gap p90 {r['heading_gap_p90_deg']:.1f} deg "
              f"max {r['heading_gap_max_deg']:.1f} deg; candidates lateral {r['candidates_lateral_m'][0]:+.2f}.."
              f"{r['candidates_lateral_m'][1]:+.2f} m, yaw {math.degrees(r['candidates_yaw_rad'][0]):+.0f}.."
              f"{math.degrees(r['candidates_yaw_rad'][1]):+.0f} deg", flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
