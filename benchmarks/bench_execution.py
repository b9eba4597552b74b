"""Does the robot execute what the planner scored, and does the search cover the maneuvers?

On real simulator observations (the expert drives 2 s into a scene, that is the history), each
planner plans to goals at every bearing in -75..75 deg (15 deg apart, ``--distance`` m away):

- executed-vs-scored gap: the plan's actions integrated as a unicycle at its dt (what a robot
  executing the chunk open loop drives) against the plan's own poses: end-point gap as a
  fraction of the path length (p50, p90) and heading gap (p90, worst);
- search coverage: the spread (5th-95th percentile) of the candidates' end-point lateral offset
  and heading change, beside the same spread over 3 s windows of expert demonstrations
  (``training`` scenes, no rendering);
- can the cost see danger: in obstructed scenes, 18 constant arcs (w from -1.2 to 1.2 rad/s at
  0.6 m/s) are decoded as pose-conditioned queries; their raw C_vq and C_ent (discounted sums)
  are compared between the arcs that hit an obstacle or wall (on the scene's map) and those that
  stay free, and against the normalisation floors; and one plan per history is made again with
  every frame replaced by grey, to see whether the camera changes the plan at all.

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


def histories(seeds, family="unobstructed", warm_steps=8, with_scene=False):
    """Histories after the expert drove ``warm_steps`` steps in each scene (with ``with_scene``:
    (History, scenario, world pose at the newest observation) triples)."""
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
            out.append((hist, sc, world.world_pose()) if with_scene else hist)
            world.close()
    return out


def danger_visibility(model, seeds, dt: float = 0.25) -> dict:
    """Raw C_vq / C_ent of arcs that collide against arcs that stay free, and real vs grey frames."""
    from hydra_server.planning import Goal, History
    from hydra_server.planning.context import PlanningContext
    from hydra_server.planning.costs import NORMALISE_FLOORS, discount, visual_entropy, visual_quantisation_error
    from hydra_server.planning.kinematics import integrate_unicycle
    from hydra_server.planning.registry import build_planner
    from hydra_sim.scene import ROBOT_RADIUS

    h = model.config.horizon
    w = torch.linspace(-1.2, 1.2, 18)
    arcs = integrate_unicycle(torch.stack([torch.full((18, h), 0.6), w[:, None].expand(18, h)], -1), dt)
    g = discount(0.9, h)
    hit_vq, free_vq, hit_ent, free_ent, spread_vq, spread_ent, moved = [], [], [], [], [], [], []
    for hist, sc, (x, y, yaw) in histories(seeds, "obstructed", with_scene=True):
        grid = sc.occupancy().inflate(ROBOT_RADIUS)
        c, s = math.cos(yaw), math.sin(yaw)
        with torch.inference_mode():
            ctx = PlanningContext(model, hist, h)
            it = ctx.decode(model.intent_queries(poses=arcs))
            vq = (g * visual_quantisation_error(it.image.error)).sum(-1)
            ent = (g * visual_entropy(it.image.logits)).sum(-1)
        for b in range(18):
            px = x + c * arcs[b, :, 0] - s * arcs[b, :, 1]
            py = y + s * arcs[b, :, 0] + c * arcs[b, :, 1]
            hit = bool(grid.occupied(px.numpy(), py.numpy()).any())
            (hit_vq if hit else free_vq).append(float(vq[b]))
            (hit_ent if hit else free_ent).append(float(ent[b]))
        spread_vq.append(float(vq.std(correction=0)))
        spread_ent.append(float(ent.std(correction=0)))
        goal = Goal(position=[3.0, 0.0])
        planner = build_planner("dlp", model)
        real = planner.plan(hist, goal, generator=torch.Generator().manual_seed(1))
        grey = History(poses=hist.poses, actions=hist.actions, images=torch.full_like(hist.images, 128))
        blind = planner.plan(grey, goal, generator=torch.Generator().manual_seed(1))
        moved.append(float(np.hypot(*(real.poses[-1, :2] - blind.poses[-1, :2]))))
    mean = lambda xs: float(np.mean(xs)) if xs else float("nan")  # noqa: E731
    return {"arcs_hit": len(hit_vq), "arcs_free": len(free_vq),
            "c_vq_hit_mean": mean(hit_vq), "c_vq_free_mean": mean(free_vq),
            "c_ent_hit_mean": mean(hit_ent), "c_ent_free_mean": mean(free_ent),
            "c_vq_spread_mean": mean(spread_vq), "c_ent_spread_mean": mean(spread_ent),
            "floors": {"vq": NORMALISE_FLOORS["vq"], "ent": NORMALISE_FLOORS["ent"]},
            "real_vs_grey_end_point_m": moved}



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
    ap.add_argument("--no-danger", action="store_true", help="skip the obstructed-scene visibility check")
    ap.add_argument("--json")
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    from hydra_server.planning import CodeMotionTable
    from hydra_server.planning.registry import build_planner
    from hydra_server.model.loading import load_model

    model = load_model(args.checkpoint, "cpu").model
    motion = CodeMotionTable(model)
    planners = {name: build_planner(name, model, motion) for name in args.planners}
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
    if not args.no_danger:
        d = out["danger"] = danger_visibility(model, args.seeds)
        print(f"danger: C_vq hit {d['c_vq_hit_mean']:.4f} vs free {d['c_vq_free_mean']:.4f} "
              f"(spread {d['c_vq_spread_mean']:.4f}, floor {d['floors']['vq']}); C_ent hit {d['c_ent_hit_mean']:.3f} "
              f"vs free {d['c_ent_free_mean']:.3f} (spread {d['c_ent_spread_mean']:.4f}, floor {d['floors']['ent']}); "
              f"{d['arcs_hit']} arcs hit, {d['arcs_free']} free; real vs grey frames move the plan's end by "
              f"{np.mean(d['real_vs_grey_end_point_m']):.3f} m on average", flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
