"""Closed-loop evaluation against a running ``hydra-server`` (Sec. "Planning: Real-Time Feasibility
via Discrete Search", Table global_planning, Table avoidance_cost_ablation).

Protocol (the paper's): goal about 8 m away; trial i uses scene seed ``seed + i // 5`` and start
heading ``PAPER_START_YAW_OFFSETS[i % 5]`` (-40..40 deg); success = within 0.5 m of the goal in
under 3 minutes of simulated time without a collision.

The simulated robot talks to the server only through :class:`hydra_client.HydraClient` (unary
Plan) and executes with the client's temporal ensembling (:class:`hydra_client.ChunkBlender`)
behind its :class:`hydra_client.Deadman`, exactly as a real robot would. Simulated time advances
by the measured plan latency while the robot keeps executing its previous blended command, so a
slow planner pays for its latency; between plans the robot runs one control period (dt) at
``control_hz``.
"""

from __future__ import annotations

import math
import statistics
import time
from collections import deque
from dataclasses import asdict, dataclass, field

import numpy as np

from hydra_client import ChunkBlender, Deadman, HydraClient, observation
from hydra_sim.scene import PAPER_START_YAW_OFFSETS, generate_scenario
from hydra_sim.world import SimWorld

__all__ = ["TrialResult", "run_trial", "evaluate", "ABLATIONS", "SUCCESS_RADIUS", "MAX_TIME"]

SUCCESS_RADIUS = 0.5  # metres (paper)
MAX_TIME = 180.0  # seconds of simulated time (paper: 3 minutes)
# An ablation zeroes one KPC weight (Table avoidance_cost_ablation; "img" = Table goal_visibility).
ABLATIONS = ("prior", "vq", "ent", "img")


@dataclass
class TrialResult:
    family: str
    scene_seed: int
    start_yaw_offset_deg: float
    success: bool
    collided: bool
    time_s: float  # simulated time at the end of the trial
    final_distance_m: float
    plans: int
    plan_time_ms: list[float] = field(default_factory=list)
    iterations_done: list[int] = field(default_factory=list)
    path: list[tuple[float, float]] = field(default_factory=list)  # world-frame positions, one per plan


def _weights(ablate: str | None) -> dict[str, float] | None:
    if ablate is None:
        return None
    if ablate not in ABLATIONS:
        raise ValueError(f"ablate={ablate!r} is invalid: expected one of {', '.join(ABLATIONS)}")
    return {ablate: 0.0}


def run_trial(client: HydraClient, family: str, scene_seed: int, yaw_offset: float, *, planner: str = "dlp",
              ablate: str | None = None, image_size: int = 64, context_length: int = 8,
              max_time: float = MAX_TIME, max_plans: int | None = None, control_hz: float = 20.0,
              use_goal_image: bool = True, seed: int = 0, timeout: float = 120.0,
              on_plan=None, weights: dict[str, float] | None = None) -> TrialResult:
    """One closed-loop trial; ``max_plans`` bounds the number of plan calls (smoke tests).
    ``on_plan(world, history, plan)`` is called after each plan arrives (before it is executed)."""
    scenario = generate_scenario(family, scene_seed, start_yaw_offset=yaw_offset)
    world = SimWorld(scenario, image_size=image_size)
    world.reset()
    dt = world.dt
    history: deque = deque(maxlen=context_length)
    blender, deadman = ChunkBlender(), Deadman(link_timeout=max_time)  # link liveness = the call's own deadline
    goal_image = None
    if use_goal_image:
        gx, gy = scenario.goal
        sx, sy, _ = world.world_pose()
        goal_image = world.render_at(gx, gy, math.atan2(gy - sy, gx - sx))
    weights = {**(weights or {}), **(_weights(ablate) or {})} or None  # the ablation wins
    res = TrialResult(family, scene_seed, math.degrees(yaw_offset), False, False, 0.0, world.distance_to_goal(), 0)

    def drive(seconds: float) -> str | None:
        """Execute the blended, deadman-guarded command for ``seconds``, checking the goal and
        contacts every control tick (a robot that passes within the radius has arrived, even if
        its plan would carry it on); "collision", "goal" or None."""
        tick = 1.0 / control_hz
        left = seconds
        while left > 1e-9:
            piece = min(tick, left)
            now = world.time
            v, w = deadman.step(now, blender.command(now), link_ok=True)
            if world.advance(piece, v, w).collided:
                return "collision"
            if world.distance_to_goal() <= SUCCESS_RADIUS:
                return "goal"
            left -= piece
        return None

    def finish(event: str | None) -> bool:
        if event == "collision":
            res.collided = True
        elif event == "goal":
            res.success = True
        return event is not None

    last_action = (0.0, 0.0)
    while world.time < max_time and (max_plans is None or res.plans < max_plans):
        stamp = world.time
        history.append(observation(stamp, world.render(), pose=tuple(world.pose()), last_action=last_action))
        visible = bool(use_goal_image and world.goal_visible())
        t0 = time.perf_counter()
        plan = client.plan(list(history), goal_xy=tuple(world.goal_robot()), goal_image=goal_image,
                           goal_visible=visible, planner=planner, weights=weights, seed=seed + res.plans,
                           timeout=timeout)
        latency = time.perf_counter() - t0
        res.plans += 1
        res.plan_time_ms.append(latency * 1e3)
        res.iterations_done.append(plan.iterations_done)
        wx, wy, _ = world.world_pose()
        res.path.append((float(wx), float(wy)))
        if on_plan is not None:
            on_plan(world, list(history), plan)
        # The robot keeps executing its previous chunks while the server plans.
        if finish(drive(min(latency, max_time - world.time))):
            break
        blender.add(plan)
        if finish(drive(dt)):
            break
        last_action = tuple(world.velocity)
    res.time_s = world.time
    res.final_distance_m = world.distance_to_goal()
    return res


def _percentile(xs: list[float], q: float) -> float:
    if not xs:
        return float("nan")
    return float(np.percentile(np.asarray(xs), q))


def evaluate(client: HydraClient, *, family: str, planner: str, trials: int, seed: int, ablate: str | None = None,
             image_size: int = 64, context_length: int = 8, max_time: float = MAX_TIME, progress=None,
             weights: dict[str, float] | None = None) -> dict:
    """``trials`` trials of one family; the summary the CLI prints and writes as JSON."""
    results = []
    for i in range(trials):
        r = run_trial(client, family, seed + i // len(PAPER_START_YAW_OFFSETS),
                      PAPER_START_YAW_OFFSETS[i % len(PAPER_START_YAW_OFFSETS)], planner=planner, ablate=ablate,
                      image_size=image_size, context_length=context_length, max_time=max_time, seed=seed,
                      weights=weights)
        results.append(r)
        if progress:
            progress(i, r)
    times = [t for r in results for t in r.plan_time_ms]
    ok = [r for r in results if r.success]
    return {
        "scenario": family, "planner": planner, "ablate": ablate, "weights": weights, "seed": seed, "trials": trials,
        "success_rate": len(ok) / max(trials, 1),
        "successes": len(ok),
        "collisions": sum(r.collided for r in results),
        "traversal_time_s": statistics.mean(r.time_s for r in ok) if ok else None,
        "traversal_time_std_s": statistics.pstdev([r.time_s for r in ok]) if len(ok) > 1 else 0.0,
        "plan_time_p50_ms": _percentile(times, 50),
        "plan_time_p95_ms": _percentile(times, 95),
        "iterations_done_mean": statistics.mean(i for r in results for i in r.iterations_done) if times else None,
        "interventions": 0,  # the simulator never intervenes: a collision ends the trial
        "per_trial": [asdict(r) for r in results],
    }
