"""Closed-loop evaluation against a running ``hydra-server`` (Sec. "Planning: Real-Time Feasibility
via Discrete Search", Table global_planning, Table avoidance_cost_ablation).

The paper's protocol (goal ~8 m away, 5 start headings per scene seed, success within 0.5 m and
3 minutes without a collision), with the simulated robot talking to the server only through
:class:`hydra_client.HydraClient` and executing each plan behind its deadman, as a real robot
would. Simulated time advances by the plan latency (measured, or a fixed charge that compares
models across machines); ``follow`` follows the expert's A* route through FollowPath instead.
Every trial is classified and records why it ended; ``expert`` and ``pursuit`` reference rows
bound the table. Executors, latency charge and what a trial records: docs/simulator.md §5.
"""

from __future__ import annotations

import math
import statistics
import time
from collections import Counter, deque
from dataclasses import asdict, dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from hydra_client import ChunkBlender, Deadman, HydraClient, PathTracker, observation
from hydra_client.planners import FOLLOW_MODES as FOLLOW_PATH_MODES
from hydra_sim.scene import PAPER_START_YAW_OFFSETS, generate_scenario

if TYPE_CHECKING:  # pybullet loads with the first trial, not with hydra-sim's parser (FOLLOW_MODES)
    from hydra_sim.world import SimWorld

__all__ = ["TrialResult", "Route", "FOLLOW_MODES", "VIAS", "run_trial", "run_reference_trial", "evaluate", "classify", "plot_trial", "ABLATIONS",
           "SUCCESS_RADIUS", "MAX_TIME", "OUTCOMES", "EXECUTORS", "REFERENCES", "NEAR_RADIUS"]

SUCCESS_RADIUS = 0.5  # metres (paper)
MAX_TIME = 180.0  # seconds of simulated time (paper: 3 minutes)
# A failure that came this close (m) is a near miss: the plan found the goal but not its spot.
NEAR_RADIUS = 1.5
TRACK_CHECK_S = 1.0  # seconds after a plan's stamp at which the tracking error is read
OUTCOMES = ("success", "obstacle_contact", "wall_contact", "missed_lateral", "overshoot", "timeout")
# Path following (Sec. "Path Following via Global Guidance"): FollowPath's modes, and "dlp": the
# simulator gives DLP the route's next waypoint as its goal (the planner given the same guidance).
FOLLOW_MODES = (*FOLLOW_PATH_MODES, "dlp")
VIAS = ("unary", "drive")  # how a path-following trial talks to the server
EXECUTORS = ("actions", "track")
REFERENCES = ("expert", "pursuit")
# An ablation zeroes one KPC weight (Table avoidance_cost_ablation; "img" = Table goal_visibility).
ABLATIONS = ("prior", "vq", "ent", "img")
PLANS_KEPT = 6  # last plans a trial keeps for its plot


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
    outcome: str = "timeout"  # one of OUTCOMES
    contact: str | None = None  # "wall" / "obstacle" when the trial ended in contact
    closest_approach_m: float = math.inf
    goal_at_closest: tuple[float, float] = (math.nan, math.nan)  # goal in the robot frame then (lon, lat)
    tracking_error_m: list[float] = field(default_factory=list)  # per plan, TRACK_CHECK_S after its stamp
    cross_track_m: list[float] = field(default_factory=list)  # then, distance to the plan's path (timing aside)
    plan_time_ms: list[float] = field(default_factory=list)
    iterations_done: list[int] = field(default_factory=list)
    path: list[tuple[float, float]] = field(default_factory=list)  # world-frame positions, one per plan
    driven: list[tuple[float, float]] = field(default_factory=list)  # world-frame positions, every 0.25 s
    last_plans: list[list[tuple[float, float]]] = field(default_factory=list)  # world-frame plan paths
    route: list[tuple[float, float]] = field(default_factory=list)  # path following: the waypoints given


def classify(success: bool, contact: str | None, closest: float, goal_at_closest: tuple[float, float]) -> str:
    """A trial's outcome.

    - ``success``: within SUCCESS_RADIUS without contact.
    - a near miss (closest approach under NEAR_RADIUS): ``missed_lateral`` when the goal was more
      to the side than ahead or behind at the closest approach (the path went by beside it),
      ``overshoot`` when it was behind (the robot reached its line and drove on past it), whatever
      happened after (a contact after a near miss is still recorded in ``contact``);
    - otherwise ``obstacle_contact`` / ``wall_contact`` for a trial that ended touching one, or
      ``timeout`` (never near, never touching: lost, stuck or stopped short).
    """
    if success:
        return "success"
    lon, lat = goal_at_closest
    if closest < NEAR_RADIUS and math.isfinite(lon):
        if abs(lat) >= abs(lon):
            return "missed_lateral"
        if lon < 0:
            return "overshoot"
    if contact is not None:
        return f"{contact}_contact"
    return "timeout"


def _weights(ablate: str | None) -> dict[str, float] | None:
    if ablate is None:
        return None
    if ablate not in ABLATIONS:
        raise ValueError(f"ablate={ablate!r} is invalid: expected one of {', '.join(ABLATIONS)}")
    return {ablate: 0.0}


def _to_world(poses: np.ndarray, origin) -> list[tuple[float, float]]:
    ox, oy, oyaw = origin
    c, s = math.cos(oyaw), math.sin(oyaw)
    return [(float(ox + c * x - s * y), float(oy + s * x + c * y)) for x, y in np.asarray(poses)[:, :2]]


def _polyline_distance(p: np.ndarray, pts: np.ndarray) -> float:
    """Distance from point p (2,) to the polyline through pts (n, 2)."""
    a, b = pts[:-1], pts[1:]
    ab = b - a
    t = np.clip(((p - a) * ab).sum(-1) / np.maximum((ab * ab).sum(-1), 1e-12), 0.0, 1.0)
    return float(np.linalg.norm(a + t[:, None] * ab - p, axis=-1).min()) if len(ab) else float(np.linalg.norm(p - pts[0]))


class _Monitor:
    """Per-tick bookkeeping of a trial: closest approach, driven path, tracking error checks."""

    def __init__(self, world: SimWorld, res: TrialResult):
        self.world, self.res = world, res
        self.pending: list[tuple[float, tuple[float, float], np.ndarray]] = []  # (time, expected xy, path)
        self._next_sample = 0.0
        self.tick()

    def expect(self, plan, origin_world) -> None:
        k = int(round(TRACK_CHECK_S / plan.dt))
        if 1 <= k <= len(plan.poses):
            path = np.array([origin_world[:2]] + _to_world(plan.poses, origin_world))
            self.pending.append((plan.observation_stamp + k * plan.dt, tuple(path[k]), path))

    def tick(self) -> None:
        w, res = self.world, self.res
        x, y, yaw = w.world_pose()
        d = w.distance_to_goal()
        if d < res.closest_approach_m:
            res.closest_approach_m = d
            gx, gy = w.scenario.goal
            c, s = math.cos(yaw), math.sin(yaw)
            res.goal_at_closest = (float(c * (gx - x) + s * (gy - y)), float(-s * (gx - x) + c * (gy - y)))
        if w.time >= self._next_sample - 1e-9:
            res.driven.append((float(x), float(y)))
            self._next_sample = w.time + 0.25
        while self.pending and self.pending[0][0] <= w.time + 1e-9:
            _, (ex, ey), path = self.pending.pop(0)
            res.tracking_error_m.append(float(math.hypot(ex - x, ey - y)))
            res.cross_track_m.append(_polyline_distance(np.array([x, y]), path))


class Route:
    """The global planner of a path-following trial: the expert's A* route (world frame, default
    :class:`~hydra_sim.expert.ExpertParams`) as waypoints every ``spacing`` m, and the robot's
    progress along it (monotone: the nearest route point, searched forward from the last)."""

    def __init__(self, scenario, spacing: float):
        from hydra_sim.expert import ExpertParams, plan_path, resample

        if not (math.isfinite(spacing) and spacing > 0):
            raise ValueError(f"waypoint_spacing={spacing!r} is invalid: expected metres > 0")
        dense = plan_path(scenario, ExpertParams())
        if dense is None:
            raise ValueError(f"no route to the goal of {scenario.family} seed {scenario.seed}")
        self.dense = dense
        self.s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(dense, axis=0), axis=1))])
        self.waypoints = resample(dense, spacing)[1:]  # (N, 2), the start itself is not a waypoint
        self.waypoint_s = np.linspace(0.0, self.s[-1], len(self.waypoints) + 1)[1:]
        self._i = 0

    def ahead(self, x: float, y: float) -> np.ndarray:
        """The waypoints beyond the robot's progress at world (x, y), nearest first (the goal last)."""
        hi = min(len(self.dense), self._i + 200)
        d2 = (self.dense[self._i:hi, 0] - x) ** 2 + (self.dense[self._i:hi, 1] - y) ** 2
        self._i += int(np.argmin(d2))
        return self.waypoints[self.waypoint_s > self.s[self._i] + 1e-6] if self._i < len(self.dense) - 1 \
            else self.waypoints[-1:]


def run_trial(client: HydraClient, family: str, scene_seed: int, yaw_offset: float, *, planner: str = "dlp",
              ablate: str | None = None, image_size: int = 64, context_length: int = 8,
              max_time: float = MAX_TIME, max_plans: int | None = None, control_hz: float = 20.0,
              use_goal_image: bool = True, seed: int = 0, timeout: float = 120.0,
              on_plan=None, weights: dict[str, float] | None = None, executor: str = "actions",
              charge_latency: float | None = None, follow: str | None = None,
              waypoint_spacing: float = 2.0, via: str = "unary") -> TrialResult:
    """One closed-loop trial; ``max_plans`` bounds the number of plan calls (smoke tests).
    ``on_plan(world, history, plan)`` is called after each plan arrives (before it is executed).
    ``follow`` (one of :data:`FOLLOW_MODES`) follows the expert's route (see the module doc).
    ``via="drive"`` (path following with cfg or sampling) runs it through a
    :class:`hydra_client.DriveSession` on the simulated clock instead of unary FollowPath: the
    route goes out as PathUpdates, each observation as the stream's newest, and the robot executes
    the session's own ``command(now[, pose])`` (its blending or path tracking, and its deadman)."""
    if follow is not None and follow not in FOLLOW_MODES:
        raise ValueError(f"follow={follow!r} is invalid: expected one of {', '.join(FOLLOW_MODES)}")
    if via not in VIAS or (via == "drive" and follow not in FOLLOW_PATH_MODES):
        raise ValueError(f"via={via!r} is invalid: expected one of {', '.join(VIAS)} "
                         f"('drive' with follow {' or '.join(FOLLOW_PATH_MODES)})")
    if executor not in EXECUTORS:
        raise ValueError(f"executor={executor!r} is invalid: expected one of {', '.join(EXECUTORS)}")
    if charge_latency is not None and not (math.isfinite(charge_latency) and charge_latency >= 0):
        raise ValueError(f"charge_latency={charge_latency!r} is invalid: expected seconds >= 0 or None (measured)")
    from hydra_sim.world import SimWorld

    scenario = generate_scenario(family, scene_seed, start_yaw_offset=yaw_offset)
    world = SimWorld(scenario, image_size=image_size)
    world.reset()
    dt = world.dt
    history: deque = deque(maxlen=context_length)
    blender, tracker = ChunkBlender(), PathTracker()
    deadman = Deadman(link_timeout=max_time)  # link liveness = the call's own deadline
    goal_image = None
    if use_goal_image:
        gx, gy = scenario.goal
        sx, sy, _ = world.world_pose()
        goal_image = world.render_at(gx, gy, math.atan2(gy - sy, gx - sx))
    weights = {**(weights or {}), **(_weights(ablate) or {})} or None  # the ablation wins
    route = Route(scenario, waypoint_spacing) if follow is not None else None
    res = TrialResult(family, scene_seed, math.degrees(yaw_offset), False, False, 0.0, world.distance_to_goal(), 0)
    if route is not None:
        res.route = [(float(x), float(y)) for x, y in route.waypoints]
    mon = _Monitor(world, res)

    session = None
    if via == "drive":
        session = client.drive(path=[world.to_odom(*route.waypoints[0])], path_frame="odom",
                               mode=follow, seed=seed, omit_candidates=False, clock=lambda: world.time,
                               deadman=Deadman(link_timeout=max_time), stall_timeout=None)

    def via_drive(hist: list, ahead: np.ndarray):
        session.set_path(ahead, frame="odom", mode=follow)
        stamp = hist[-1].stamp
        session.send_observation(hist[-1])  # the session keeps the stream's window of K on the server
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            p = session.latest_plan
            if p is not None and p.observation_stamp == stamp:
                return p
            time.sleep(0.002)
        raise TimeoutError(f"Drive: no plan for the observation stamped {stamp} within {timeout} s "
                           f"({session.stats()})")

    def request(hist: list, visible: bool):
        if route is None:
            return client.plan(hist, goal_xy=tuple(world.goal_robot()), goal_image=goal_image, goal_visible=visible,
                               planner=planner, weights=weights, seed=seed + res.plans, timeout=timeout)
        wx, wy, _ = world.world_pose()
        ahead = np.array([world.to_odom(float(px), float(py)) for px, py in route.ahead(wx, wy)])  # (N, 2) odom
        if session is not None:
            return via_drive(hist, ahead)
        if follow == "dlp":
            return client.plan(hist, goal_xy=tuple(ahead[0]), goal_frame="odom", planner="dlp", weights=weights,
                               seed=seed + res.plans, timeout=timeout)
        return client.follow_path(hist, path=ahead, frame="odom", mode=follow, seed=seed + res.plans,
                                  timeout=timeout)

    def commanded(now: float):
        if session is not None:
            return session.command(now, pose=world.pose() if executor == "track" else None)
        if executor == "track":
            return tracker.command(now, world.pose())
        return blender.command(now)

    def drive(seconds: float) -> str | None:
        """Execute the deadman-guarded command for ``seconds``, checking the goal and contacts
        every control tick (a robot that passes within the radius has arrived, even if its plan
        would carry it on); "collision", "goal" or None."""
        tick = 1.0 / control_hz
        left = seconds
        while left > 1e-9:
            piece = min(tick, left)
            now = world.time
            v, w = deadman.step(now, commanded(now), link_ok=True)
            hit = world.advance(piece, v, w).collided
            mon.tick()
            if hit:
                return "collision"
            if world.distance_to_goal() <= SUCCESS_RADIUS:
                return "goal"
            left -= piece
        return None

    def finish(event: str | None) -> bool:
        if event == "collision":
            res.collided, res.contact = True, world.last_contact
        elif event == "goal":
            res.success = True
        return event is not None

    last_action = (0.0, 0.0)
    while world.time < max_time and (max_plans is None or res.plans < max_plans):
        stamp = world.time
        odom = tuple(float(v) for v in world.pose())
        origin_world = tuple(float(v) for v in world.world_pose())
        history.append(observation(stamp, world.render(), pose=odom, last_action=last_action))
        visible = bool(use_goal_image and world.goal_visible())
        t0 = time.perf_counter()
        plan = request(list(history), visible)
        latency = time.perf_counter() - t0 if charge_latency is None else charge_latency
        res.plans += 1
        res.plan_time_ms.append((time.perf_counter() - t0) * 1e3)
        res.iterations_done.append(plan.iterations_done)
        res.path.append(origin_world[:2])
        res.last_plans = (res.last_plans + [_to_world(plan.poses, origin_world)])[-PLANS_KEPT:]
        if on_plan is not None:
            on_plan(world, list(history), plan)
        # The robot keeps executing its previous plans while the server plans.
        if finish(drive(min(latency, max_time - world.time))):
            break
        blender.add(plan)
        tracker.add(plan, odom)
        mon.expect(plan, origin_world)
        if finish(drive(dt)):
            break
        last_action = tuple(world.velocity)
    if session is not None:
        session.close()
    _close(res, world)
    return res


def _close(res: TrialResult, world: SimWorld) -> None:
    res.time_s = world.time
    res.final_distance_m = world.distance_to_goal()
    res.outcome = classify(res.success, res.contact, res.closest_approach_m, res.goal_at_closest)
    world.close()


def run_reference_trial(kind: str, family: str, scene_seed: int, yaw_offset: float, *,
                        max_time: float = MAX_TIME) -> TrialResult:
    """A reference row's trial, no model involved: ``expert`` drives the demonstrator (A* on the
    scenario's map, smoothing, pure pursuit; default :class:`~hydra_sim.expert.ExpertParams`),
    ``pursuit`` the same pure pursuit on the straight segment to the goal without a map (the
    floor a planner must beat: it drives into whatever is in the way)."""
    from hydra_sim.expert import ExpertParams, PurePursuit, plan_path
    from hydra_sim.world import SimWorld

    if kind not in REFERENCES:
        raise ValueError(f"reference={kind!r} is invalid: expected one of {', '.join(REFERENCES)}")
    scenario = generate_scenario(family, scene_seed, start_yaw_offset=yaw_offset)
    world = SimWorld(scenario, image_size=16)  # never rendered
    world.reset()
    params = ExpertParams()
    res = TrialResult(family, scene_seed, math.degrees(yaw_offset), False, False, 0.0, world.distance_to_goal(), 0)
    mon = _Monitor(world, res)
    if kind == "expert":
        path = plan_path(scenario, params)
        grid = scenario.occupancy()
    else:
        path = np.array([scenario.start[:2], scenario.goal], float)
        n = max(2, int(np.linalg.norm(path[1] - path[0]) / 0.05))
        path = np.linspace(path[0], path[1], n)
        grid = None
    if path is not None:
        ctrl = PurePursuit(path, params, world.dt, world.max_speed, world.max_yaw_rate, world.max_accel,
                           world.max_yaw_accel, grid=grid)
        while world.time < max_time:
            v, w = ctrl(world.world_pose())
            res.plans += 1
            hit = world.step(v, w).collided
            mon.tick()
            if hit:
                res.collided, res.contact = True, world.last_contact
                break
            if world.distance_to_goal() <= SUCCESS_RADIUS:
                res.success = True
                break
    _close(res, world)
    return res


def _percentile(xs: list[float], q: float) -> float:
    if not xs:
        return float("nan")
    return float(np.percentile(np.asarray(xs), q))


def evaluate(client: HydraClient | None, *, family: str, planner: str, trials: int, seed: int,
             ablate: str | None = None, image_size: int = 64, context_length: int = 8, max_time: float = MAX_TIME,
             progress=None, weights: dict[str, float] | None = None, executor: str = "actions",
             charge_latency: float | None = None, plot_dir=None, follow: str | None = None,
             waypoint_spacing: float = 2.0, via: str = "unary") -> dict:
    """``trials`` trials of one family; the summary the CLI prints and writes as JSON. ``planner``
    in :data:`REFERENCES` runs a reference row (no server: ``client`` may be None)."""
    results = []
    for i in range(trials):
        scene_seed = seed + i // len(PAPER_START_YAW_OFFSETS)
        yaw = PAPER_START_YAW_OFFSETS[i % len(PAPER_START_YAW_OFFSETS)]
        if planner in REFERENCES:
            r = run_reference_trial(planner, family, scene_seed, yaw, max_time=max_time)
        else:
            r = run_trial(client, family, scene_seed, yaw, planner=planner, ablate=ablate, image_size=image_size,
                          context_length=context_length, max_time=max_time, seed=seed, weights=weights,
                          executor=executor, charge_latency=charge_latency, follow=follow,
                          waypoint_spacing=waypoint_spacing, via=via)
        results.append(r)
        if plot_dir is not None:
            name = planner if follow is None else f"follow-{follow}-{waypoint_spacing:g}m"
            plot_trial(r, f"{plot_dir}/{name}_{family}_{scene_seed}_{r.start_yaw_offset_deg:+.0f}.png",
                       title=f"{name} ({executor})" if planner not in REFERENCES else planner)
        if progress:
            progress(i, r)
    times = [t for r in results for t in r.plan_time_ms] if planner not in REFERENCES else []
    ok = [r for r in results if r.success]
    track = [e for r in results for e in r.tracking_error_m]
    cross = [e for r in results for e in r.cross_track_m]
    return {
        "scenario": family, "planner": planner if follow is None else f"follow:{follow}", "follow": follow,
        "waypoint_spacing_m": waypoint_spacing if follow is not None else None,
        "via": via if follow is not None else None, "ablate": ablate, "weights": weights, "seed": seed, "trials": trials,
        "executor": executor if planner not in REFERENCES else None,
        "charge_latency": "measured" if charge_latency is None else charge_latency,
        "success_rate": len(ok) / max(trials, 1),
        "successes": len(ok),
        "collisions": sum(r.collided for r in results),
        "outcomes": dict(Counter(r.outcome for r in results)),
        "closest_approach_median_m": statistics.median(r.closest_approach_m for r in results) if results else None,
        "traversal_time_s": statistics.mean(r.time_s for r in ok) if ok else None,
        "traversal_time_std_s": statistics.pstdev([r.time_s for r in ok]) if len(ok) > 1 else 0.0,
        "plan_time_p50_ms": _percentile(times, 50),
        "plan_time_p95_ms": _percentile(times, 95),
        "tracking_error_1s_mean_m": statistics.mean(track) if track else None,
        "tracking_error_1s_p90_m": _percentile(track, 90) if track else None,
        "cross_track_1s_mean_m": statistics.mean(cross) if cross else None,
        "cross_track_1s_p90_m": _percentile(cross, 90) if cross else None,
        "iterations_done_mean": statistics.mean(i for r in results for i in r.iterations_done) if times else None,
        "interventions": 0,  # the simulator never intervenes: a collision ends the trial
        "per_trial": [asdict(r) for r in results],
    }


def plot_trial(res: TrialResult, out_path: str, *, title: str = "", size: int = 480) -> None:
    """A top-down PNG of one trial: walls and obstacles, start, goal (with the success radius),
    the driven path (blue), the last plans (orange, the newest darkest) and the outcome."""
    import cv2

    sc = generate_scenario(res.family, res.scene_seed, start_yaw_offset=math.radians(res.start_yaw_offset_deg))
    x0, y0, x1, y1 = sc.bounds
    scale = (size - 20) / max(x1 - x0, y1 - y0)
    H = int((y1 - y0) * scale) + 60

    def px(x, y):
        return int(10 + (x - x0) * scale), int(H - 10 - (y - y0) * scale)

    img = np.full((H, size, 3), 255, np.uint8)
    grid = sc.occupancy()
    half = grid.resolution / 2
    for r, c in np.argwhere(grid.occ):
        x, y = grid.cell_to_world(r, c)
        cv2.rectangle(img, px(x - half, y - half), px(x + half, y + half), (150, 150, 150), -1)
    for shape in sc.obstacles:
        xa, ya, xb, yb = shape.aabb()
        cv2.rectangle(img, px(xa, ya), px(xb, yb), (60, 60, 200), 1)
    gx, gy = sc.goal
    cv2.circle(img, px(gx, gy), int(SUCCESS_RADIUS * scale), (40, 170, 40), 2)
    n = len(res.last_plans)
    for i, plan in enumerate(res.last_plans):
        shade = int(200 - 150 * (i + 1) / max(n, 1))
        pts = np.array([px(x, y) for x, y in plan], np.int32)
        cv2.polylines(img, [pts], False, (0, 120 + shade // 3, 255 - shade // 2), 1 if i < n - 1 else 2)
    for x, y in res.route:
        cv2.circle(img, px(x, y), 3, (40, 170, 40), -1)
    if len(res.driven) > 1:
        cv2.polylines(img, [np.array([px(x, y) for x, y in res.driven], np.int32)], False, (200, 80, 0), 2)
    sx, sy, syaw = sc.start
    cv2.arrowedLine(img, px(sx, sy), px(sx + 0.6 * math.cos(syaw), sy + 0.6 * math.sin(syaw)), (0, 0, 0), 2)
    text = (f"{title} {res.family} seed {res.scene_seed} yaw {res.start_yaw_offset_deg:+.0f}: {res.outcome}, "
            f"closest {res.closest_approach_m:.2f} m, {res.time_s:.1f} s")
    cv2.putText(img, text, (8, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.38, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, "blue: driven  orange: last plans (newest bold)  green: goal 0.5 m" + (", route waypoints" if res.route else ""), (8, 36),
                cv2.FONT_HERSHEY_SIMPLEX, 0.36, (60, 60, 60), 1, cv2.LINE_AA)
    cv2.imwrite(str(out_path), img)  # colours above are BGR
