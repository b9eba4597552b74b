"""The demonstration expert: A* on the inflated occupancy grid, smoothing, pure pursuit.

It drives the demonstrations the model learns from, so it must reach the goal while keeping
clear of obstacles, and drive a little differently every episode (:meth:`ExpertParams.sample`
draws its speed, lookahead, clearance and the rest from the episode seed). What it commands is
what the robot executes: it rate-limits its own commands with the robot's limits, behind a safety
governor that sheds speed near obstacles. With a :class:`PerturbParams` it injects DART-style
bursts of noise and recovers from them, so the data shows close approaches and recoveries; all
perturbation draws come from their own stream, so without it episodes are unchanged. The search
cost, smoothing, pursuit and perturbation: docs/simulator.md §3.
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
ESCAPE_LOOKAHEAD = 0.3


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


def plan_path(scenario: Scenario, params: ExpertParams, start=None) -> np.ndarray | None:
    """The expert's smoothed world-frame path from the scenario's start (or the world point
    ``start``: a re-plan from where the robot is) to its goal, or None."""
    grid = scenario.occupancy()
    start = np.array(scenario.start[:2] if start is None else start[:2], float)
    raw = astar(grid, start, np.array(scenario.goal), params.inflation,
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
    last_nominal: tuple[float, float] = (0.0, 0.0)
    escape: bool = False
    _blocked: bool = False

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

    def set_path(self, path: np.ndarray):
        """Track ``path`` from its start on (a re-plan), keeping the last command."""
        self.path = np.asarray(path, float)
        seg = np.linalg.norm(np.diff(self.path, axis=0), axis=1)
        self._s = np.concatenate([[0.0], np.cumsum(seg)])
        self._idx = 0

    def __call__(self, pose_world, offset: tuple[float, float] | None = None) -> tuple[float, float]:
        """The command (v, w) at world pose ``pose_world``. ``offset`` (dv, dw), during a
        perturbation burst, is added to the desired command before the rate limits, the bounds and
        the governor; :attr:`last_nominal` is then what the expert alone would have commanded."""
        x, y, yaw = (float(v) for v in pose_world)
        P, pr = self.path, self.params
        # closest point, searched forward from the last one (monotone progress)
        hi = min(len(P), self._idx + 60)
        d2 = (P[self._idx:hi, 0] - x) ** 2 + (P[self._idx:hi, 1] - y) ** 2
        self._idx += int(np.argmin(d2))
        # escape (perturbed episodes only): after the governor held the robot still, aim at a
        # point ESCAPE_LOOKAHEAD ahead on the path, whose direction follows the path's clearance
        lookahead = min(pr.lookahead, ESCAPE_LOOKAHEAD) if self.escape and self._blocked else pr.lookahead
        s_target = self._s[self._idx] + lookahead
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
        if offset is None:
            v, w = self._limited(x, y, yaw, v_des, w_des)
            self.last_nominal = (v, w)
        else:  # a perturbation burst: the expert's own command, and the perturbed one executed
            self.last_nominal = self._limited(x, y, yaw, v_des, w_des)
            v_des = min(max(v_des + float(offset[0]), 0.0), self.max_speed)
            v, w = self._limited(x, y, yaw, v_des, w_des + float(offset[1]))
        self._blocked = v <= 1e-9 and v_des > 0.0
        self._last = (v, w)
        return v, w

    def _limited(self, x, y, yaw, v_des, w_des) -> tuple[float, float]:
        """(v_des, w_des) rate-limited from the last command, clipped to the limits, governed."""
        v0, w0 = self._last
        dv, dw = self.max_accel * self.dt, self.max_yaw_accel * self.dt
        w = float(np.clip(np.clip(w_des, w0 - dw, w0 + dw), -self.max_yaw_rate, self.max_yaw_rate))
        v = float(np.clip(np.clip(v_des, v0 - dv, v0 + dv), -self.max_speed, self.max_speed))
        # safety governor: shed speed (within the deceleration limit) while the arc runs too close
        v_floor = max(0.0, v0 - dv)
        while v > v_floor + 1e-9 and not self._arc_clear(x, y, yaw, v, w):
            v = max(v_floor, v * 0.5 if v > 0.05 else 0.0)
        return v, w


# ------------------------------------------------------------------------------------------------
# Perturbations (DART-style noise injection)


@dataclass(frozen=True)
class PerturbParams:
    """A Poisson process of command perturbations (see the module doc). ``rate``: bursts per
    second of unperturbed driving; ``duration``: (lo, hi) seconds, uniform; ``yaw_rate``: the
    peak |yaw-rate offset| (rad/s; each burst draws 0.5-1 of it); ``speed``: the peak |speed
    offset| (m/s, each burst uniform in +-speed; 0 = yaw only); ``toward``: the probability that a
    burst turns toward the side of the nearer obstacle (0.5: a fair coin, 1: always);
    ``replan``: re-plan A* from the current pose when a burst ends (else pursue the old path).

    Defaults, chosen on 100 ``training`` episodes (render off): 0.1 bursts/s of 1-2 s (about one
    burst per demonstration, 12% of the commands perturbed), a peak of 1.2 rad/s (the expert's
    own turning bound, 0.8 x max_yaw_rate), yaw only, always toward the nearer obstacle (mean
    minimum clearance 0.546 m unperturbed, 0.501 m with these defaults, 0.520 m with a fair
    coin), re-planning (pursuit of the old path alone can leave the robot held by the governor
    beside a wall until the time limit). The pursuit's feedback at 4 Hz pulls the robot back
    within the burst, so a burst moves it only ~0.2-0.6 m off its path."""

    rate: float = 0.1
    duration: tuple[float, float] = (1.0, 2.0)
    yaw_rate: float = 1.2
    speed: float = 0.0
    toward: float = 1.0
    replan: bool = True

    def __post_init__(self):
        lo, hi = (float(v) for v in self.duration)
        object.__setattr__(self, "duration", (lo, hi))
        if not (math.isfinite(self.rate) and self.rate >= 0):
            raise ValueError(f"perturbation rate must be >= 0 bursts/s, got {self.rate!r}")
        if not (math.isfinite(lo) and math.isfinite(hi) and 0 < lo <= hi):
            raise ValueError(f"perturbation duration must be 0 < lo <= hi seconds, got {self.duration!r}")
        if not 0.0 <= self.toward <= 1.0:
            raise ValueError(f"perturbation toward must be a probability in [0, 1], got {self.toward!r}")
        for name in ("yaw_rate", "speed"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"perturbation {name} must be >= 0, got {v!r}")

    @property
    def enabled(self) -> bool:
        return self.rate > 0 and (self.yaw_rate > 0 or self.speed > 0)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["duration"] = list(self.duration)
        return d


PERTURB_STREAM = 0x5EED_DA27
"""Mixed into the expert seed for the perturbation's own random stream (:func:`perturb_seed`)."""


def perturb_seed(expert_seed: int) -> int:
    """The perturbation seed of an episode, from its expert seed (an independent stream: turning
    perturbation on changes neither the scenario nor the expert's parameters)."""
    return int(np.random.SeedSequence([int(expert_seed), PERTURB_STREAM]).generate_state(1, dtype=np.uint32)[0])


class Perturber:
    """The burst schedule of one episode, drawn from ``seed``: :meth:`offset` at control step k
    (time k*dt) is None outside a burst, else the (dv, dw) offset. Bursts start at the events of a
    Poisson process of ``rate`` per second over the time outside bursts (exponential gaps) and
    last ``duration`` seconds (a whole number of steps, at least one); the offset follows a
    half-sine window over the burst (smooth onset and release), ``dw = side * a * yaw_rate *
    sin(pi (j + 1/2) / n)`` with ``a ~ U(0.5, 1)``, ``dv = b * speed * sin(...)``, ``b ~ U(-1, 1)``.
    Every burst draws (gap, duration, a, a side variate, b) in that order, whatever is enabled,
    so the schedule does not depend on ``speed`` or ``toward``."""

    def __init__(self, params: PerturbParams, seed, dt: float):
        self.params, self.dt = params, float(dt)
        self.rng = np.random.default_rng(seed)
        self.bursts: list[tuple[int, int]] = []  # (first step, steps) of the bursts drawn so far
        self._win = np.zeros(0)
        self._draws = (0.0, 0.0, 0.0)
        self._profile: list[tuple[float, float]] = []
        self._start = self._draw(0.0)

    def _draw(self, t_free: float) -> int:
        """Draw the next burst, starting after ``t_free`` s; returns its first step."""
        p, rng = self.params, self.rng
        gap = rng.exponential(1.0 / p.rate) if p.rate > 0 else math.inf
        dur = rng.uniform(*p.duration)
        self._draws = (rng.uniform(0.5, 1.0), rng.random(), rng.uniform(-1.0, 1.0))
        n = max(1, int(round(dur / self.dt)))
        self._win = np.sin(np.pi * (np.arange(n) + 0.5) / n)
        t = t_free + gap
        return int(math.ceil(t / self.dt - 1e-9)) if math.isfinite(t) else 2 ** 62

    def starts_at(self, k: int) -> bool:
        """True when a burst begins at step k (the caller then reads the side hint)."""
        return k == self._start

    def offset(self, k: int, nearer_side: float | None = None) -> tuple[float, float] | None:
        """The offset at step k (None outside a burst); call it at consecutive steps (a skipped
        step counts as passed). ``nearer_side`` (+1 left, -1 right, or None), read at a burst's
        first call, is the side of the nearer obstacle: the burst turns toward it with
        probability ``toward``; without it the side is a fair coin."""
        while True:
            if k < self._start:
                return None
            if not self._profile:  # the burst begins
                p = self.params
                a, u, b = self._draws
                hint = 1.0 if nearer_side is None else float(np.sign(nearer_side) or 1.0)
                side = hint if u < (0.5 if nearer_side is None else p.toward) else -hint
                self._profile = [(float(b * p.speed * x), float(side * a * p.yaw_rate * x)) for x in self._win]
                self.bursts.append((self._start, len(self._profile)))
            j, n = k - self._start, len(self._profile)
            if j < n:
                break
            self._start, self._profile = self._draw((self._start + n) * self.dt), []  # skipped past it
        off = self._profile[j]
        if j == n - 1:
            self._start, self._profile = self._draw((k + 1) * self.dt), []
        return off


_SIDE_PROBES = [(a, d) for a in (0.0, 0.4, 0.8) for d in (0.3, 0.6, 0.9)]


def nearer_side(grid: OccupancyGrid, dist: np.ndarray, pose_world) -> float:
    """+1 when the nearest obstacle beside/ahead of the robot is on its left, -1 on its right
    (the distance field sampled 0-0.8 m ahead and 0.3-0.9 m to each side)."""
    x, y, yaw = (float(v) for v in pose_world)
    c, s = math.cos(yaw), math.sin(yaw)
    h, w = dist.shape
    best = []
    for side in (1.0, -1.0):
        px = np.array([x + a * c - side * d * s for a, d in _SIDE_PROBES])
        py = np.array([y + a * s + side * d * c for a, d in _SIDE_PROBES])
        r, col = grid.world_to_cell(px, py)
        inside = (r >= 0) & (r < h) & (col >= 0) & (col < w)
        vals = np.where(inside, dist[np.clip(r, 0, h - 1), np.clip(col, 0, w - 1)], 0.0)
        best.append(float(vals.min()))
    return 1.0 if best[0] <= best[1] else -1.0


def clearance(scenario: Scenario, poses_odom: np.ndarray) -> np.ndarray:
    """Clearance (m) of the robot's body at each odometry-frame pose: the distance from its
    centre to the nearest occupied cell centre of the scenario's 0.1 m grid (walls and
    obstacles), minus :data:`ROBOT_RADIUS`."""
    sx, sy, syaw = scenario.start
    p = np.asarray(poses_odom, float)
    c, s = math.cos(syaw), math.sin(syaw)
    x = sx + c * p[:, 0] - s * p[:, 1]
    y = sy + s * p[:, 0] + c * p[:, 1]
    grid = scenario.occupancy()
    dist = grid.distance_field()
    r, col = grid.world_to_cell(x, y)
    h, w = dist.shape
    r, col = np.clip(r, 0, h - 1), np.clip(col, 0, w - 1)
    return dist[r, col].astype(np.float64) - ROBOT_RADIUS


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
    perturbed: np.ndarray | None = None
    nominal: np.ndarray | None = None
    bursts: list = field(default_factory=list)
    replans: int = 0

    @property
    def steps(self) -> int:
        return len(self.poses) - 1


def run_episode(world, params: ExpertParams, render: bool = True,
                max_seconds: float = MAX_EPISODE_SECONDS, perturb: PerturbParams | None = None,
                perturb_seed=None) -> Episode:
    """Drive ``world`` (a :class:`hydra_sim.world.SimWorld`, reset here) with the expert.

    Frame t is rendered at pose t; action t is the command issued after frame t. With ``perturb``
    enabled, bursts drawn from ``perturb_seed`` (:class:`Perturber`) are added to the commands;
    the episode then also holds ``perturbed`` ((T+1,) bool: action t was perturbed; the last row
    repeats like ``actions``), ``nominal`` ((T+1, 2): what the expert alone would have commanded
    at each step) and ``bursts`` ((first step, steps) of each burst begun). Without it those are
    None/empty and the episode is exactly the unperturbed one.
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
    perturber = Perturber(perturb, perturb_seed, world.dt) if perturb is not None and perturb.enabled else None
    ctrl.escape = perturber is not None
    flags, nominal, replans = [], [], 0
    collided, reason = False, "timeout"
    max_steps = int(round(max_seconds / world.dt))
    for k in range(max_steps):
        if world.distance_to_goal() <= params.stop_radius:
            reason = "reached"
            break
        if perturber is None:
            v, w = ctrl(world.world_pose())
        else:
            hint = None
            if perturber.starts_at(k) and perturb.toward != 0.5:
                hint = nearer_side(ctrl.grid, ctrl._dist, world.world_pose())
            off = perturber.offset(k, hint)
            if off is None and flags and flags[-1] and perturb.replan:
                # a burst just ended: the expert re-plans from where it finds itself
                new_path = plan_path(sc, params, start=world.world_pose())
                if new_path is not None:
                    ctrl.set_path(new_path)
                    replans += 1
            v, w = ctrl(world.world_pose(), off)
            flags.append(off is not None)
            nominal.append(ctrl.last_nominal)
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
    extra = {}
    if perturber is not None:
        flags.append(flags[-1] if flags else False)
        nominal.append(nominal[-1] if nominal else (0.0, 0.0))
        extra = dict(perturbed=np.array(flags, bool), nominal=np.array(nominal, np.float32),
                     bursts=list(perturber.bursts), replans=replans)
    return Episode(sc, params, np.array(poses, np.float64), np.array(cmds, np.float32),
                   np.array(applied, np.float32), frames, success, collided, reason, d, path, world.time, **extra)
