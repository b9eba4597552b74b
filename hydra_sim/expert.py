"""The demonstration expert: A* on the inflated occupancy grid, smoothing, pure pursuit.

Planning. The scenario's 0.1 m grid is inflated by ``ROBOT_RADIUS + clearance`` (the clearance,
0.25-0.45 m beyond the robot's 0.2 m radius, is drawn per episode), and A* searches it
8-connected (no diagonal squeezing between two occupied cells) with the cost
``step_length * (1 + clearance_weight * max(0, 1 - (d - inflation) / clearance_falloff))``, where
``d`` is the distance (m) to the nearest obstacle cell (averaged over the two cells of a move):
paths keep away from obstacles where there is room; the octile-distance heuristic stays
admissible since every move costs at least its length. If the start or goal cell is
inside the inflation (it never is for generated scenarios), the search starts from the nearest
free cell within 0.5 m of it; otherwise planning fails.

Smoothing. String pulling (greedy shortcuts whose segments stay free in the inflated grid), then
resampling at 5 cm and a moving average (window ~0.6 m, endpoints pinned); the smoothed path is
kept only if it stays free in the grid inflated by ``ROBOT_RADIUS + 0.05``, else the shortcut path
is used.

Tracking. Pure pursuit at 4 Hz: the target is the path point ``lookahead`` metres of arc ahead of
the closest point (progress is monotone); with heading error above ``rotate_angle`` the robot turns
in place, otherwise it drives the pursuit arc at the cruise speed, slowed for curvature
(``|w| <= 0.8 max_yaw_rate``), for heading error (``cos``) and for the goal (``v <= sqrt(2 a d)``
and ``v <= goal_gain * d``). A safety governor then sheds speed (never faster than the
deceleration limit) while holding the command for 0.75 s would bring the robot within 0.1 m of
an obstacle (the swing of a pursuit arc right after turning in place). The expert rate-limits
its own commands with the robot's acceleration limits, so what it commands is what the robot
executes (``actions`` equal the applied commands).

Variation. :meth:`ExpertParams.sample` draws, from the episode seed, the cruise speed (0.4-1.0
m/s), lookahead (0.6-1.2 m), clearance (0.25-0.45 m), clearance weight, rotate-in-place angle
(40-70 deg) and the stop radius (0.2-0.35 m): every demonstration drives a little differently.

Success: the episode ends when the robot is within ``stop_radius`` of the goal (success when also
within 0.5 m and without collision); it fails on a collision, when A* finds no path, or at the
time limit (180 s, the paper's 3 minutes).
"""
from __future__ import annotations

import heapq
import math
from dataclasses import asdict, dataclass, field

import numpy as np

from hydra_sim.scene import ROBOT_RADIUS, OccupancyGrid, Scenario

GOAL_TOLERANCE = 0.5
MAX_EPISODE_SECONDS = 180.0
SAFETY_HORIZON = 0.75
SAFETY_MARGIN = 0.1


@dataclass(frozen=True)
class ExpertParams:
    cruise_speed: float = 0.8
    lookahead: float = 0.8
    clearance: float = 0.35
    clearance_weight: float = 2.0
    clearance_falloff: float = 0.8
    rotate_angle: float = math.radians(70)
    stop_radius: float = 0.25
    goal_gain: float = 1.0

    @property
    def inflation(self) -> float:
        return ROBOT_RADIUS + self.clearance

    @classmethod
    def sample(cls, seed) -> "ExpertParams":
        rng = np.random.default_rng(seed)
        return cls(
            cruise_speed=round(float(rng.uniform(0.4, 1.0)), 3),
            lookahead=round(float(rng.uniform(0.6, 1.2)), 3),
            clearance=round(float(rng.uniform(0.25, 0.45)), 3),
            clearance_weight=round(float(rng.uniform(1.0, 4.0)), 3),
            clearance_falloff=round(float(rng.uniform(0.5, 1.0)), 3),
            rotate_angle=round(float(rng.uniform(math.radians(40), math.radians(70))), 4),
            stop_radius=round(float(rng.uniform(0.2, 0.35)), 3),
            goal_gain=round(float(rng.uniform(0.8, 1.5)), 3),
        )

    def to_dict(self) -> dict:
        return asdict(self)


# ------------------------------------------------------------------------------------------------
# A*


_NEIGHBOURS = [(-1, 0, 1.0), (1, 0, 1.0), (0, -1, 1.0), (0, 1, 1.0),
               (-1, -1, math.sqrt(2)), (-1, 1, math.sqrt(2)), (1, -1, math.sqrt(2)), (1, 1, math.sqrt(2))]


def _nearest_free(occ: np.ndarray, r: int, c: int, max_cells: int):
    h, w = occ.shape
    if 0 <= r < h and 0 <= c < w and not occ[r, c]:
        return r, c
    best = None
    for dr in range(-max_cells, max_cells + 1):
        for dc in range(-max_cells, max_cells + 1):
            rr, cc = r + dr, c + dc
            if 0 <= rr < h and 0 <= cc < w and not occ[rr, cc]:
                d = dr * dr + dc * dc
                if d <= max_cells * max_cells and (best is None or d < best[0]):
                    best = (d, rr, cc)
    return None if best is None else (best[1], best[2])


def astar(grid: OccupancyGrid, start, goal, inflation: float, clearance_weight: float = 2.0,
          clearance_falloff: float = 0.8) -> np.ndarray | None:
    """A* from world point ``start`` to ``goal`` on ``grid`` inflated by ``inflation`` (m).

    Returns the (N, 2) world-frame cell-centre path (first point = start, last = goal, both exact)
    or None when no path exists.
    """
    infl = grid.inflate(inflation)
    occ = infl.occ
    h, w = occ.shape
    res = grid.resolution
    r0, c0 = (int(v) for v in grid.world_to_cell(start[0], start[1]))
    r1, c1 = (int(v) for v in grid.world_to_cell(goal[0], goal[1]))
    escape = int(round(0.5 / res))
    s = _nearest_free(occ, r0, c0, escape)
    g = _nearest_free(occ, r1, c1, escape)
    if s is None or g is None:
        return None
    dist = grid.distance_field()
    extra = clearance_weight * np.clip(1.0 - (dist - inflation) / clearance_falloff, 0.0, 1.0)
    mult = (1.0 + extra).ravel().tolist()
    blocked = occ.ravel().tolist()
    start_i, goal_i = s[0] * w + s[1], g[0] * w + g[1]
    gr, gc = g
    gcost = {start_i: 0.0}
    parent = {start_i: -1}
    closed = bytearray(h * w)
    heap = [(math.hypot(s[0] - gr, s[1] - gc), 0.0, start_i)]
    sqrt2 = math.sqrt(2)
    while heap:
        _, gi, i = heapq.heappop(heap)
        if closed[i]:
            continue
        if i == goal_i:
            break
        closed[i] = 1
        r, c = divmod(i, w)
        mi = mult[i]
        for dr, dc, step in _NEIGHBOURS:
            rr, cc = r + dr, c + dc
            if rr < 0 or rr >= h or cc < 0 or cc >= w:
                continue
            j = rr * w + cc
            if blocked[j] or closed[j]:
                continue
            if dr and dc and (blocked[r * w + cc] or blocked[rr * w + c]):
                continue
            ng = gi + step * 0.5 * (mi + mult[j])
            if ng < gcost.get(j, math.inf):
                gcost[j] = ng
                parent[j] = i
                hr, hc = rr - gr, cc - gc
                adr, adc = abs(hr), abs(hc)
                # octile distance: admissible and tighter than Euclidean on an 8-grid
                hval = (adr + adc) + (sqrt2 - 2) * min(adr, adc)
                heapq.heappush(heap, (ng + hval, ng, j))
    else:
        return None
    if goal_i not in parent:
        return None
    cells = []
    i = goal_i
    while i != -1:
        cells.append(divmod(i, w))
        i = parent[i]
    cells.reverse()
    rc = np.array(cells)
    x, y = grid.cell_to_world(rc[:, 0], rc[:, 1])
    path = np.stack([x, y], 1)
    path[0] = start[:2]
    path[-1] = goal[:2]
    return path


def _shortcut(path: np.ndarray, grid: OccupancyGrid) -> np.ndarray:
    out = [path[0]]
    i, n = 0, len(path)
    while i < n - 1:
        j = n - 1
        while j > i + 1 and not grid.segment_free(path[i], path[j]):
            j -= 1
        out.append(path[j])
        i = j
    return np.array(out)


def resample(path: np.ndarray, spacing: float) -> np.ndarray:
    seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    if s[-1] < 1e-9:
        return path[:1].copy()
    n = max(2, int(math.ceil(s[-1] / spacing)) + 1)
    t = np.linspace(0.0, s[-1], n)
    return np.stack([np.interp(t, s, path[:, 0]), np.interp(t, s, path[:, 1])], 1)


def smooth_path(path: np.ndarray, grid: OccupancyGrid, inflation: float, spacing: float = 0.05,
                window: float = 0.6) -> np.ndarray:
    """Shortcut + resample + moving average (see module doc); (M, 2) world points."""
    infl = grid.inflate(inflation)
    sc = _shortcut(path, infl) if len(path) > 2 else path
    dense = resample(sc, spacing)
    k = max(1, int(round(window / spacing)) // 2)
    if len(dense) <= 2 * k + 1:
        return dense
    pad = np.concatenate([np.repeat(dense[:1], k, 0), dense, np.repeat(dense[-1:], k, 0)])
    ker = np.ones(2 * k + 1) / (2 * k + 1)
    sm = np.stack([np.convolve(pad[:, d], ker, mode="valid") for d in range(2)], 1)
    sm[0], sm[-1] = dense[0], dense[-1]
    safe = grid.inflate(ROBOT_RADIUS + 0.05)
    if safe.occupied(sm[:, 0], sm[:, 1]).any():
        return dense
    return sm


def plan_path(scenario: Scenario, params: ExpertParams) -> np.ndarray | None:
    """The expert's smoothed world-frame path from the scenario's start to its goal, or None."""
    grid = scenario.occupancy()
    raw = astar(grid, np.array(scenario.start[:2]), np.array(scenario.goal), params.inflation,
                params.clearance_weight, params.clearance_falloff)
    if raw is None:
        return None
    return smooth_path(raw, grid, params.inflation)


# ------------------------------------------------------------------------------------------------
# Pure pursuit


@dataclass
class PurePursuit:
    """Stateful pure-pursuit tracker of a world-frame path (see module doc)."""

    path: np.ndarray
    params: ExpertParams
    dt: float = 0.25
    max_speed: float = 1.0
    max_yaw_rate: float = 1.5
    max_accel: float = 1.0
    max_yaw_accel: float = 3.0
    grid: OccupancyGrid | None = None
    _idx: int = 0
    _last: tuple[float, float] = (0.0, 0.0)
    _s: np.ndarray = field(default=None, repr=False)
    _dist: np.ndarray | None = field(default=None, repr=False)

    def __post_init__(self):
        seg = np.linalg.norm(np.diff(self.path, axis=0), axis=1)
        self._s = np.concatenate([[0.0], np.cumsum(seg)])
        if self.grid is not None:
            self._dist = self.grid.distance_field()

    def _arc_clear(self, x, y, yaw, v, w) -> bool:
        """True when holding (v, w) for SAFETY_HORIZON s keeps SAFETY_MARGIN of clearance."""
        if self._dist is None or v <= 0:
            return True
        n = 8
        h = SAFETY_HORIZON / n
        xs, ys = [], []
        for _ in range(n):
            x, y, yaw = x + v * h * math.cos(yaw + 0.5 * w * h), y + v * h * math.sin(yaw + 0.5 * w * h), yaw + w * h
            xs.append(x)
            ys.append(y)
        g = self.grid
        r, c = g.world_to_cell(np.array(xs), np.array(ys))
        hh, ww = self._dist.shape
        if (r < 0).any() or (r >= hh).any() or (c < 0).any() or (c >= ww).any():
            return False
        return bool(self._dist[r, c].min() >= ROBOT_RADIUS + SAFETY_MARGIN)

    def reset(self, v: float = 0.0, w: float = 0.0):
        self._idx, self._last = 0, (float(v), float(w))

    def __call__(self, pose_world) -> tuple[float, float]:
        x, y, yaw = (float(v) for v in pose_world)
        P, pr = self.path, self.params
        # closest point, searched forward from the last one (monotone progress)
        hi = min(len(P), self._idx + 60)
        d2 = (P[self._idx:hi, 0] - x) ** 2 + (P[self._idx:hi, 1] - y) ** 2
        self._idx += int(np.argmin(d2))
        s_target = self._s[self._idx] + pr.lookahead
        j = int(np.searchsorted(self._s, s_target))
        tx, ty = P[min(j, len(P) - 1)]
        gx, gy = P[-1]
        c, s = math.cos(yaw), math.sin(yaw)
        dx, dy = tx - x, ty - y
        lx, ly = c * dx + s * dy, -s * dx + c * dy
        alpha = math.atan2(ly, lx)
        d_goal = math.hypot(gx - x, gy - y)
        if abs(alpha) > pr.rotate_angle:
            v_des = 0.0
            w_des = math.copysign(min(self.max_yaw_rate * 0.8, 2.0 * abs(alpha)), alpha)
        else:
            L2 = max(lx * lx + ly * ly, 1e-6)
            kappa = 2.0 * ly / L2
            v_des = pr.cruise_speed * max(0.0, math.cos(alpha))
            if abs(kappa) > 1e-6:
                v_des = min(v_des, 0.8 * self.max_yaw_rate / abs(kappa))
            v_goal = max(0.0, d_goal - 0.5 * pr.stop_radius)
            v_des = min(v_des, math.sqrt(2.0 * 0.8 * self.max_accel * v_goal), pr.goal_gain * v_goal + 0.05)
            v_des = max(v_des, 0.0)
            w_des = v_des * kappa
            if v_des < 0.1:  # creeping: steer by heading error directly
                w_des = float(np.clip(1.5 * alpha, -0.8 * self.max_yaw_rate, 0.8 * self.max_yaw_rate))
        v0, w0 = self._last
        dv, dw = self.max_accel * self.dt, self.max_yaw_accel * self.dt
        w = float(np.clip(np.clip(w_des, w0 - dw, w0 + dw), -self.max_yaw_rate, self.max_yaw_rate))
        v = float(np.clip(np.clip(v_des, v0 - dv, v0 + dv), -self.max_speed, self.max_speed))
        # safety governor: shed speed (within the deceleration limit) while the arc runs too close
        v_floor = max(0.0, v0 - dv)
        while v > v_floor + 1e-9 and not self._arc_clear(x, y, yaw, v, w):
            v = max(v_floor, v * 0.5 if v > 0.05 else 0.0)
        self._last = (v, w)
        return v, w


# ------------------------------------------------------------------------------------------------
# Episodes


@dataclass
class Episode:
    """One expert rollout. ``poses`` (T+1, 3) odometry frame; ``actions`` (T+1, 2) commanded (v, w)
    after each frame (last row repeats the one before); ``applied`` likewise the executed ones;
    ``frames`` T+1 uint8 images (empty when not rendered)."""

    scenario: Scenario
    params: ExpertParams
    poses: np.ndarray
    actions: np.ndarray
    applied: np.ndarray
    frames: list
    success: bool
    collided: bool
    reason: str
    final_distance: float
    path: np.ndarray | None
    duration: float

    @property
    def steps(self) -> int:
        return len(self.poses) - 1


def run_episode(world, params: ExpertParams, render: bool = True,
                max_seconds: float = MAX_EPISODE_SECONDS) -> Episode:
    """Drive ``world`` (a :class:`hydra_sim.world.SimWorld`, reset here) with the expert.

    Frame t is rendered at pose t; action t is the command issued after frame t.
    """
    sc = world.scenario
    world.reset()
    path = plan_path(sc, params)
    poses = [world.pose()]
    frames = [world.render()] if render else []
    cmds, applied = [], []
    if path is None:
        return Episode(sc, params, np.array(poses), np.zeros((1, 2), np.float32), np.zeros((1, 2), np.float32),
                       frames, False, False, "no_path", world.distance_to_goal(), None, 0.0)
    ctrl = PurePursuit(path, params, world.dt, world.max_speed, world.max_yaw_rate, world.max_accel,
                       world.max_yaw_accel, grid=sc.occupancy())
    collided, reason = False, "timeout"
    max_steps = int(round(max_seconds / world.dt))
    for _ in range(max_steps):
        if world.distance_to_goal() <= params.stop_radius:
            reason = "reached"
            break
        v, w = ctrl(world.world_pose())
        info = world.step(v, w)
        cmds.append(info.commanded)
        applied.append(info.applied)
        poses.append(info.pose)
        if render:
            frames.append(world.render())
        if info.collided:
            collided, reason = True, "collision"
            break
    else:
        if world.distance_to_goal() <= params.stop_radius:
            reason = "reached"
    d = world.distance_to_goal()
    success = reason == "reached" and d <= GOAL_TOLERANCE and not collided
    cmds.append(cmds[-1] if cmds else (0.0, 0.0))
    applied.append(applied[-1] if applied else (0.0, 0.0))
    return Episode(sc, params, np.array(poses, np.float64), np.array(cmds, np.float32),
                   np.array(applied, np.float32), frames, success, collided, reason, d, path, world.time)
