"""Seeded scenario generator: rooms and corridors with walls and obstacles, as pure data.

A scenario is fully determined by ``(family, seed)`` (plus, optionally, the start heading offset an
evaluator chooses): :func:`generate_scenario` draws every number from one seeded generator, so the
same pair gives the same walls, obstacles, textures, start and goal, and the same rendered images,
on any machine. The families are the paper's close-range evaluation (``unobstructed``,
``obstructed``, ``corner``), its path-following scenes (``obstructed_goal``, ``long_distance``,
``corridor``) and ``training`` for demonstrations. Scenarios are laid out in a world frame; the
start heading offset never changes the geometry; :meth:`Scenario.occupancy` rasterises it at
0.1 m. Each family, the frames and the occupancy grid: docs/simulator.md §1.
"""
from __future__ import annotations

import colorsys
import dataclasses
import math
import zlib
from dataclasses import dataclass, field
from functools import cached_property
from typing import Union

import cv2
import numpy as np

ROBOT_RADIUS = 0.2
"""Radius (m) of the simulated robot's cylindrical collision body (Jackal-sized)."""
MAX_EXPERT_CLEARANCE = 0.45
"""Largest clearance (m, beyond the robot radius) the expert plans with (hydra_sim.expert)."""
PLAN_INFLATION_MAX = ROBOT_RADIUS + MAX_EXPERT_CLEARANCE + 0.05
"""Inflation (m) at which every generated scenario is still solvable (checked at generation)."""
GRID_RESOLUTION = 0.1
FAMILIES = ("unobstructed", "obstructed", "corner")
# The paper's local-following scenarios (Table local_comparison), for path following.
FOLLOW_FAMILIES = ("obstructed_goal", "long_distance", "corridor")
ALL_FAMILIES = FAMILIES + FOLLOW_FAMILIES + ("training",)
TRAINING_LAYOUTS = ("unobstructed", "obstructed", "corner", "roam")
TRAINING_LAYOUT_PROBS = (0.2, 0.3, 0.2, 0.3)
PAPER_START_YAW_OFFSETS_DEG = (-40.0, -20.0, 0.0, 20.0, 40.0)
PAPER_START_YAW_OFFSETS = tuple(math.radians(d) for d in PAPER_START_YAW_OFFSETS_DEG)
TEXTURE_KINDS = ("plain", "checker", "stripes_h", "stripes_v", "bricks", "tiles", "noise")


# --------------------------------------------------------------------------------------------
# Pure data


@dataclass(frozen=True)
class Texture:
    """A procedural texture: ``kind`` in :data:`TEXTURE_KINDS`, two RGB colours in [0, 1],
    ``scale`` metres per texture repeat, and a ``seed`` for its noise."""

    kind: str
    color_a: tuple[float, float, float]
    color_b: tuple[float, float, float]
    scale: float
    seed: int


@dataclass(frozen=True)
class Box:
    """An upright box standing on the floor: centre (x, y), yaw, half extents (hx, hy), height."""

    x: float
    y: float
    yaw: float
    hx: float
    hy: float
    height: float
    texture: Texture
    shape: str = "box"

    def covers(self, px: np.ndarray, py: np.ndarray, grow: float = 0.0) -> np.ndarray:
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        dx, dy = px - self.x, py - self.y
        lx, ly = c * dx + s * dy, -s * dx + c * dy
        return (np.abs(lx) <= self.hx + grow) & (np.abs(ly) <= self.hy + grow)

    @property
    def radius(self) -> float:
        """Circumscribed footprint radius."""
        return math.hypot(self.hx, self.hy)

    def aabb(self) -> tuple[float, float, float, float]:
        c, s = abs(math.cos(self.yaw)), abs(math.sin(self.yaw))
        ex, ey = c * self.hx + s * self.hy, s * self.hx + c * self.hy
        return (self.x - ex, self.y - ey, self.x + ex, self.y + ey)


@dataclass(frozen=True)
class Cylinder:
    """An upright cylinder standing on the floor: centre (x, y), radius, height."""

    x: float
    y: float
    r: float
    height: float
    texture: Texture
    shape: str = "cylinder"

    def covers(self, px: np.ndarray, py: np.ndarray, grow: float = 0.0) -> np.ndarray:
        return (px - self.x) ** 2 + (py - self.y) ** 2 <= (self.r + grow) ** 2

    @property
    def radius(self) -> float:
        return self.r

    def aabb(self) -> tuple[float, float, float, float]:
        return (self.x - self.r, self.y - self.r, self.x + self.r, self.y + self.r)


Shape = Union[Box, Cylinder]


@dataclass(frozen=True)
class Lighting:
    """TinyRenderer lighting: direction (towards the light), ambient/diffuse/specular coefficients."""

    direction: tuple[float, float, float]
    ambient: float
    diffuse: float
    specular: float


@dataclass(frozen=True)
class OccupancyGrid:
    """A 2-D occupancy grid: ``occ[row, col]`` True where occupied; row = y, col = x.

    Cell (r, c) covers x in [x0 + c*res, x0 + (c+1)*res), y in [y0 + r*res, ...). Queries outside
    the grid count as occupied.
    """

    occ: np.ndarray
    origin: tuple[float, float]
    resolution: float

    @property
    def shape(self) -> tuple[int, int]:
        return self.occ.shape

    def world_to_cell(self, x, y):
        c = np.floor((np.asarray(x, float) - self.origin[0]) / self.resolution).astype(int)
        r = np.floor((np.asarray(y, float) - self.origin[1]) / self.resolution).astype(int)
        return r, c

    def cell_to_world(self, r, c):
        x = self.origin[0] + (np.asarray(c, float) + 0.5) * self.resolution
        y = self.origin[1] + (np.asarray(r, float) + 0.5) * self.resolution
        return x, y

    def occupied(self, x, y) -> np.ndarray:
        r, c = self.world_to_cell(x, y)
        h, w = self.occ.shape
        inside = (r >= 0) & (r < h) & (c >= 0) & (c < w)
        out = np.ones(np.shape(r), bool)
        out[inside] = self.occ[r[inside], c[inside]]
        return out

    def is_free(self, x: float, y: float) -> bool:
        return not bool(self.occupied(np.array([x]), np.array([y]))[0])

    def segment_free(self, a, b, step: float | None = None) -> bool:
        """True when every point of the segment a->b (sampled at res/4) lies in a free cell."""
        a, b = np.asarray(a, float)[:2], np.asarray(b, float)[:2]
        n = max(2, int(math.ceil(np.linalg.norm(b - a) / (step or self.resolution / 4))) + 1)
        t = np.linspace(0.0, 1.0, n)
        pts = a[None] + t[:, None] * (b - a)[None]
        return not bool(self.occupied(pts[:, 0], pts[:, 1]).any())

    line_of_sight = segment_free

    def distance_field(self) -> np.ndarray:
        """Metres from each cell centre to the nearest occupied cell centre (0 on occupied)."""
        free = (~self.occ).astype(np.uint8)
        if not free.any():
            return np.zeros(self.occ.shape, np.float32)
        if free.all():
            return np.full(self.occ.shape, np.inf, np.float32)
        d = cv2.distanceTransform(free, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
        return d.astype(np.float32) * self.resolution

    def inflate(self, radius: float) -> "OccupancyGrid":
        """Grid with every cell within ``radius`` (m) of an occupied cell marked occupied."""
        if radius <= 0:
            return self
        occ = self.distance_field() <= radius + 1e-6
        return OccupancyGrid(occ | self.occ, self.origin, self.resolution)

    def connected(self, a, b) -> bool:
        """True when free cells of a and b are 8-connected through free cells."""
        ra, ca = self.world_to_cell(a[0], a[1])
        rb, cb = self.world_to_cell(b[0], b[1])
        h, w = self.occ.shape
        for r, c in ((ra, ca), (rb, cb)):
            if not (0 <= r < h and 0 <= c < w) or self.occ[r, c]:
                return False
        _, labels = cv2.connectedComponents((~self.occ).astype(np.uint8), connectivity=8)
        return bool(labels[ra, ca] == labels[rb, cb])


@dataclass(frozen=True)
class Scenario:
    """One navigation scenario, fully determined by (family, seed) and ``start_yaw_offset``.

    ``start`` = (x, y, yaw) and ``goal`` = (x, y) are in the world frame; ``heading_ref`` is the
    reference heading (rad) the start yaw is offset from; ``bounds`` = (xmin, ymin, xmax, ymax) of
    everything built. ``ceiling`` is None for an open (sky) scene.
    """

    family: str
    seed: int
    layout: str
    walls: tuple[Box, ...]
    obstacles: tuple[Shape, ...]
    floor: Texture
    ceiling: Texture | None
    wall_height: float
    lighting: Lighting
    start: tuple[float, float, float]
    goal: tuple[float, float]
    heading_ref: float
    start_yaw_offset: float
    bounds: tuple[float, float, float, float]
    info: dict = field(default_factory=dict, compare=False, hash=False)

    def with_start_yaw_offset(self, offset: float) -> "Scenario":
        """The same geometry with the start heading ``heading_ref + offset`` (rad)."""
        x, y, _ = self.start
        return dataclasses.replace(self, start=(x, y, _wrap(self.heading_ref + offset)),
                                   start_yaw_offset=float(offset))

    @property
    def shapes(self) -> tuple[Shape, ...]:
        return self.walls + self.obstacles

    @cached_property
    def _grid(self) -> OccupancyGrid:
        return rasterize(self.shapes, self.bounds, GRID_RESOLUTION)

    def occupancy(self, resolution: float = GRID_RESOLUTION) -> OccupancyGrid:
        """The 2-D occupancy grid of walls and obstacles (cached at the default 0.1 m)."""
        if abs(resolution - GRID_RESOLUTION) < 1e-12:
            return self._grid
        return rasterize(self.shapes, self.bounds, resolution)

    def straight_distance(self) -> float:
        return math.hypot(self.goal[0] - self.start[0], self.goal[1] - self.start[1])

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d.pop("info")
        return _jsonable(d)


def _jsonable(o):
    if isinstance(o, dict):
        return {k: _jsonable(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_jsonable(v) for v in o]
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    return o


def rasterize(shapes, bounds, resolution: float = GRID_RESOLUTION) -> OccupancyGrid:
    """Occupancy of the shapes' footprints over ``bounds`` (conservative, see module doc)."""
    x0, y0, x1, y1 = bounds
    w = int(math.ceil((x1 - x0) / resolution))
    h = int(math.ceil((y1 - y0) / resolution))
    occ = np.zeros((h, w), bool)
    grow = resolution * math.sqrt(0.5)
    for s in shapes:
        ax0, ay0, ax1, ay1 = s.aabb()
        c0 = max(0, int(math.floor((ax0 - grow - x0) / resolution)))
        c1 = min(w, int(math.ceil((ax1 + grow - x0) / resolution)) + 1)
        r0 = max(0, int(math.floor((ay0 - grow - y0) / resolution)))
        r1 = min(h, int(math.ceil((ay1 + grow - y0) / resolution)) + 1)
        if c0 >= c1 or r0 >= r1:
            continue
        cx = x0 + (np.arange(c0, c1) + 0.5) * resolution
        cy = y0 + (np.arange(r0, r1) + 0.5) * resolution
        px, py = np.meshgrid(cx, cy)
        occ[r0:r1, c0:c1] |= s.covers(px, py, grow)
    return OccupancyGrid(occ, (float(x0), float(y0)), float(resolution))


# --------------------------------------------------------------------------------------------
# Textures (pure numpy; the world writes them to PNG for pybullet)


def texture_image(tex: Texture, size: int = 64) -> np.ndarray:
    """The (size, size, 3) uint8 RGB image of one texture repeat (tileable)."""
    rng = np.random.default_rng(tex.seed)
    u, v = np.meshgrid(np.arange(size) / size, np.arange(size) / size)
    a = np.asarray(tex.color_a, np.float32)
    b = np.asarray(tex.color_b, np.float32)
    k = tex.kind
    if k == "plain":
        m = np.zeros_like(u)
    elif k == "checker":
        n = int(rng.choice([2, 4]))
        m = ((np.floor(u * n) + np.floor(v * n)) % 2).astype(np.float32)
    elif k in ("stripes_h", "stripes_v"):
        n = int(rng.choice([2, 3, 4, 6]))
        t = v if k == "stripes_h" else u
        m = (np.floor(t * n * 2) % 2).astype(np.float32)
    elif k == "bricks":
        rows = int(rng.choice([4, 6]))
        cols = rows // 2
        row = np.floor(v * rows)
        shift = (row % 2) * 0.5 / cols
        fu = ((u + shift) * cols) % 1.0
        fv = (v * rows) % 1.0
        m = ((fu < 0.06) | (fv < 0.12)).astype(np.float32)
    elif k == "tiles":
        n = int(rng.choice([2, 4]))
        fu, fv = (u * n) % 1.0, (v * n) % 1.0
        m = ((fu < 0.08) | (fv < 0.08)).astype(np.float32)
    elif k == "noise":
        m = np.zeros_like(u)
        for _ in range(5):
            k1, k2 = rng.integers(-3, 4, size=2)
            m += rng.uniform(0.3, 1.0) * np.sin(2 * np.pi * (k1 * u + k2 * v) + rng.uniform(0, 2 * np.pi))
        m = (m - m.min()) / max(1e-6, m.max() - m.min())
    else:
        raise ValueError(f"unknown texture kind {k!r}")
    img = a[None, None] * (1 - m[..., None]) + b[None, None] * m[..., None]
    img = img + rng.normal(0.0, 0.015, img.shape)  # a little grain
    return (np.clip(img, 0, 1) * 255 + 0.5).astype(np.uint8)


# --------------------------------------------------------------------------------------------
# Random draws


def _wrap(a: float) -> float:
    return float((a + math.pi) % (2 * math.pi) - math.pi)


def _rng(family: str, seed: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([zlib.crc32(family.encode()), int(seed)]))


def _colour(rng, sat=(0.15, 0.9), val=(0.3, 0.95)) -> tuple[float, float, float]:
    h = rng.uniform()
    r, g, b = colorsys.hsv_to_rgb(h, rng.uniform(*sat), rng.uniform(*val))
    return (round(r, 4), round(g, 4), round(b, 4))


def _texture(rng, kinds=TEXTURE_KINDS, scale=(0.6, 2.5), contrast=(0.15, 0.5)) -> Texture:
    kind = str(rng.choice(kinds))
    a = _colour(rng)
    h, s, v = colorsys.rgb_to_hsv(*a)
    dv = rng.uniform(*contrast) * (1 if v < 0.6 else -1)
    dh = rng.uniform(-0.15, 0.15) if rng.uniform() < 0.6 else rng.uniform(0, 1)
    b = colorsys.hsv_to_rgb((h + dh) % 1.0, float(np.clip(s + rng.uniform(-0.2, 0.2), 0, 1)),
                            float(np.clip(v + dv, 0.05, 1.0)))
    return Texture(kind, a, tuple(round(c, 4) for c in b), round(float(rng.uniform(*scale)), 3),
                   int(rng.integers(0, 2**31 - 1)))


def _wall(x0, y0, x1, y1, thickness, height, tex) -> Box:
    """A wall whose inner face runs along the segment (x0,y0)->(x1,y1), thickness to its right."""
    length = math.hypot(x1 - x0, y1 - y0)
    yaw = math.atan2(y1 - y0, x1 - x0)
    # offset the centre by thickness/2 to the right of the direction of travel
    nx, ny = math.sin(yaw), -math.cos(yaw)
    cx = (x0 + x1) / 2 + nx * thickness / 2
    cy = (y0 + y1) / 2 + ny * thickness / 2
    return Box(round(cx, 4), round(cy, 4), round(yaw, 6), round(length / 2 + thickness, 4),
               round(thickness / 2, 4), round(height, 3), tex)


def _room_walls(rng, x0, y0, x1, y1, height, palette) -> list[Box]:
    """Four walls around the interior rectangle [x0, x1] x [y0, y1] (counter-clockwise)."""
    t = float(rng.uniform(0.15, 0.3))
    corners = [(x0, y0), (x1, y0), (x1, y1), (x0, y1)]
    walls = []
    for i in range(4):
        (ax, ay), (bx, by) = corners[i], corners[(i + 1) % 4]
        # travelling counter-clockwise, the room is on the left, the wall body on the right
        walls.append(_wall(ax, ay, bx, by, t, height, palette[int(rng.integers(len(palette)))]))
    return walls


def _obstacle(rng, x, y, scale: float = 1.0) -> Shape:
    tex = _texture(rng, scale=(0.3, 1.2))
    height = round(float(rng.uniform(0.35, 1.6)), 3)
    if rng.uniform() < 0.55:
        hx = float(rng.uniform(0.15, 0.6)) * scale
        hy = float(rng.uniform(0.15, 0.6)) * scale
        return Box(round(float(x), 4), round(float(y), 4), round(float(rng.uniform(-math.pi, math.pi)), 4),
                   round(hx, 4), round(hy, 4), height, tex)
    return Cylinder(round(float(x), 4), round(float(y), 4), round(float(rng.uniform(0.12, 0.5)) * scale, 4),
                    height, tex)


def _seg_dist(p, a, b) -> float:
    p, a, b = (np.asarray(q, float) for q in (p, a, b))
    ab = b - a
    t = float(np.clip(np.dot(p - a, ab) / max(1e-12, np.dot(ab, ab)), 0, 1))
    return float(np.linalg.norm(p - (a + t * ab)))


def _scene_style(rng):
    floor = _texture(rng, kinds=("plain", "checker", "tiles", "noise", "stripes_h"), scale=(0.8, 3.0))
    n_pal = int(rng.integers(1, 4))
    palette = [_texture(rng) for _ in range(n_pal)]
    wall_height = round(float(rng.uniform(1.6, 3.0)), 3)
    ceiling = _texture(rng, kinds=("plain", "tiles"), scale=(1.0, 3.0)) if rng.uniform() < 0.4 else None
    az = rng.uniform(0, 2 * math.pi)
    el = rng.uniform(0.5, 1.4)
    light = Lighting((round(math.cos(az) * math.cos(el), 4), round(math.sin(az) * math.cos(el), 4),
                      round(math.sin(el), 4)),
                     round(float(rng.uniform(0.45, 0.75)), 3), round(float(rng.uniform(0.3, 0.6)), 3),
                     round(float(rng.uniform(0.0, 0.15)), 3))
    return floor, palette, wall_height, ceiling, light


def _bounds(shapes, margin=1.0):
    boxes = np.array([s.aabb() for s in shapes])
    return (round(float(boxes[:, 0].min() - margin), 3), round(float(boxes[:, 1].min() - margin), 3),
            round(float(boxes[:, 2].max() + margin), 3), round(float(boxes[:, 3].max() + margin), 3))


def _clearance_ok(grid_inflated: OccupancyGrid, *pts) -> bool:
    return all(grid_inflated.is_free(p[0], p[1]) for p in pts)


class _Retry(Exception):
    pass


def _room_layout(rng, kind: str, dist_range, lateral_deg, clutter_range):
    """Unobstructed / obstructed: a rectangular room with the start near one end."""
    floor, palette, wall_height, ceiling, light = _scene_style(rng)
    D = float(rng.uniform(*dist_range))
    width = float(rng.uniform(5.0, 8.5) if kind == "obstructed" else rng.uniform(3.5, 8.5))
    behind = float(rng.uniform(1.0, 2.0))
    beyond = float(rng.uniform(1.5, 3.0))
    margin = PLAN_INFLATION_MAX + 0.15
    half = width / 2
    ys = float(rng.uniform(-half + margin, half - margin))
    max_dy = min(D * math.sin(math.radians(lateral_deg)), width - 2 * margin)
    lo, hi = max(-half + margin, ys - max_dy), min(half - margin, ys + max_dy)
    yg = float(rng.uniform(lo, hi))
    xg = math.sqrt(max(D * D - (yg - ys) ** 2, 1.0))
    start_xy, goal_xy = (0.0, ys), (xg, yg)
    x0, x1 = -behind, xg + beyond
    walls = _room_walls(rng, x0, -half, x1, half, wall_height, palette)
    obstacles: list[Shape] = []
    if kind == "obstructed":
        n_block = 1 if rng.uniform() < 0.6 else 2
        fracs = sorted(rng.uniform(0.3, 0.75, size=n_block))
        if n_block == 2 and fracs[1] - fracs[0] < 0.2:
            fracs[1] = min(0.8, fracs[0] + 0.2)
        heading = math.atan2(yg - ys, xg)
        for f in fracs:
            jitter = float(rng.uniform(-0.15, 0.15))
            cx = f * xg - math.sin(heading) * jitter
            cy = ys + f * (yg - ys) + math.cos(heading) * jitter
            tex = _texture(rng, scale=(0.3, 1.2))
            height = round(float(rng.uniform(0.4, 1.6)), 3)
            if rng.uniform() < 0.6:  # a box across the path (a crate, a bench, a barrier)
                obstacles.append(Box(round(cx, 4), round(cy, 4),
                                     round(heading + math.pi / 2 + float(rng.uniform(-0.35, 0.35)), 4),
                                     round(float(rng.uniform(0.35, 1.0)), 4), round(float(rng.uniform(0.15, 0.45)), 4),
                                     height, tex))
            else:
                obstacles.append(Cylinder(round(cx, 4), round(cy, 4), round(float(rng.uniform(0.3, 0.6)), 4),
                                          height, tex))
    n_clutter = int(rng.integers(clutter_range[0], clutter_range[1] + 1))
    keep_off = 0.95 if kind == "unobstructed" else 0.4
    placed = 0
    for _ in range(n_clutter * 6):
        if placed >= n_clutter:
            break
        ob = _obstacle(rng, rng.uniform(x0 + 0.3, x1 - 0.3), rng.uniform(-half + 0.3, half - 0.3))
        if min(math.hypot(ob.x - p[0], ob.y - p[1]) for p in (start_xy, goal_xy)) < ob.radius + 1.0:
            continue
        if _seg_dist((ob.x, ob.y), start_xy, goal_xy) < ob.radius + keep_off:
            continue
        if any(math.hypot(ob.x - o.x, ob.y - o.y) < ob.radius + o.radius + 0.2 for o in obstacles):
            continue
        obstacles.append(ob)
        placed += 1
    heading_ref = math.atan2(goal_xy[1] - start_xy[1], goal_xy[0] - start_xy[0])
    return dict(walls=walls, obstacles=obstacles, floor=floor, ceiling=ceiling, wall_height=wall_height,
                lighting=light, start_xy=start_xy, goal=goal_xy, heading_ref=heading_ref)


def _corner_layout(rng, path_range):
    """An L-shaped corridor: leg 1 along +x from the start, then a left/right turn into leg 2."""
    floor, palette, wall_height, ceiling, light = _scene_style(rng)
    wall_height = max(wall_height, 2.0)
    W = float(rng.uniform(1.8, 2.8))
    P = float(rng.uniform(*path_range))
    d2 = float(rng.uniform(2.0, 3.5)) * P / 8.0
    L1 = max(2.5, P - d2 - W / 2)
    behind = float(rng.uniform(1.0, 1.8))
    past = float(rng.uniform(1.0, 2.0))
    lat_max = max(0.0, W / 2 - PLAN_INFLATION_MAX - 0.12)
    ys = float(rng.uniform(-lat_max, lat_max))
    xg = L1 + W / 2 + float(rng.uniform(-lat_max, lat_max))
    yg = W / 2 + d2
    t = float(rng.uniform(0.15, 0.3))
    h = wall_height
    tex = lambda: palette[int(rng.integers(len(palette)))]  # noqa: E731
    xb, xe, ye = -behind, L1 + W, W / 2 + d2 + past
    # interior polygon, counter-clockwise: walls on the right of each edge
    poly = [(xb, -W / 2), (xe, -W / 2), (xe, ye), (L1, ye), (L1, W / 2), (xb, W / 2)]
    walls = []
    for i in range(len(poly)):
        (ax, ay), (bx, by) = poly[i], poly[(i + 1) % len(poly)]
        walls.append(_wall(ax, ay, bx, by, t, h, tex()))
    obstacles: list[Shape] = []
    # a little clutter against the outer walls, away from start and goal
    for _ in range(int(rng.integers(0, 3))):
        depth = float(rng.uniform(0.12, 0.3))
        if rng.uniform() < 0.5:  # against the outer wall of leg 1 (y = -W/2)
            x = float(rng.uniform(1.5, L1 + W - 0.5))
            ob = Box(round(x, 4), round(-W / 2 + depth, 4), 0.0, round(float(rng.uniform(0.15, 0.5)), 4),
                     round(depth, 4), round(float(rng.uniform(0.4, 1.4)), 3), _texture(rng, scale=(0.3, 1.2)))
        else:  # against the outer wall of leg 2 (x = L1 + W)
            y = float(rng.uniform(-W / 2 + 0.5, W / 2 + d2 - 0.8))
            ob = Cylinder(round(L1 + W - depth, 4), round(y, 4), round(depth, 4),
                          round(float(rng.uniform(0.4, 1.4)), 3), _texture(rng, scale=(0.3, 1.2)))
        obstacles.append(ob)
    start_xy, goal_xy = (0.0, ys), (xg, yg)
    if rng.uniform() < 0.5:  # turn right instead: mirror y
        walls = [dataclasses.replace(w, y=-w.y, yaw=_wrap(-w.yaw)) for w in walls]
        obstacles = [dataclasses.replace(o, y=-o.y, **({"yaw": _wrap(-o.yaw)} if o.shape == "box" else {}))
                     for o in obstacles]
        start_xy, goal_xy = (0.0, -ys), (xg, -yg)
    return dict(walls=walls, obstacles=obstacles, floor=floor, ceiling=ceiling, wall_height=wall_height,
                lighting=light, start_xy=start_xy, goal=goal_xy, heading_ref=0.0)


def _obstructed_goal_layout(rng):
    """A room; the goal right behind a wide obstacle across the line of sight."""
    floor, palette, wall_height, ceiling, light = _scene_style(rng)
    D = float(rng.uniform(6.0, 9.0))
    width = float(rng.uniform(6.0, 9.0))
    half, margin = width / 2, PLAN_INFLATION_MAX + 0.15
    ys = float(rng.uniform(-half / 3, half / 3))
    yg = float(np.clip(ys + rng.uniform(-1.5, 1.5), -half + margin + 1.0, half - margin - 1.0))
    xg = math.sqrt(max(D * D - (yg - ys) ** 2, 1.0))
    start_xy, goal_xy = (0.0, ys), (xg, yg)
    walls = _room_walls(rng, -float(rng.uniform(1.0, 2.0)), -half, xg + float(rng.uniform(1.5, 2.5)), half,
                        wall_height, palette)
    heading = math.atan2(yg - ys, xg)
    behind = float(rng.uniform(0.8, 1.5))  # goal to the obstacle's centre
    cx, cy = xg - behind * math.cos(heading), yg - behind * math.sin(heading)
    obstacles: list[Shape] = [Box(round(cx, 4), round(cy, 4), round(heading + math.pi / 2, 4),
                                  round(float(rng.uniform(0.8, 1.5)), 4), round(float(rng.uniform(0.2, 0.4)), 4),
                                  round(float(rng.uniform(1.2, 2.0)), 3), _texture(rng, scale=(0.3, 1.2)))]
    for _ in range(int(rng.integers(2, 7)) * 5):
        if len(obstacles) >= 7:
            break
        ob = _obstacle(rng, rng.uniform(0.5, xg + 1.0), rng.uniform(-half + 0.3, half - 0.3))
        if min(math.hypot(ob.x - p[0], ob.y - p[1]) for p in (start_xy, goal_xy)) < ob.radius + 1.2:
            continue
        if any(math.hypot(ob.x - o.x, ob.y - o.y) < ob.radius + o.radius + 0.9 for o in obstacles):
            continue
        obstacles.append(ob)
    return dict(walls=walls, obstacles=obstacles, floor=floor, ceiling=ceiling, wall_height=wall_height,
                lighting=light, start_xy=start_xy, goal=goal_xy, heading_ref=heading)


def _long_distance_layout(rng):
    """A long hall split by a divider with a fork: one side is a dead end."""
    floor, palette, wall_height, ceiling, light = _scene_style(rng)
    L, W = float(rng.uniform(22.0, 27.0)), float(rng.uniform(7.0, 9.0))
    walls = _room_walls(rng, 0.0, -W / 2, L, W / 2, wall_height, palette)
    tex = palette[int(rng.integers(len(palette)))]
    a, b = float(rng.uniform(4.0, 6.0)), L - float(rng.uniform(4.0, 6.0))  # the divider along y = 0
    walls.append(_wall(a, 0.0, b, 0.0, 0.2, wall_height, tex))
    side = 1.0 if rng.uniform() < 0.5 else -1.0  # the dead-end side
    c = float(rng.uniform(a + 0.4 * (b - a), a + 0.7 * (b - a)))  # its cross wall
    walls.append(_wall(c, 0.0, c, side * W / 2, 0.2, wall_height, tex))
    # Start and goal on the dead-end side: the route must cross to the open side at the fork.
    start_xy = (1.5, side * float(rng.uniform(1.0, 2.0)))
    goal_xy = (L - 1.5, side * float(rng.uniform(1.0, 2.0)))
    obstacles: list[Shape] = []
    for _ in range(40):
        if len(obstacles) >= int(rng.integers(3, 9)):
            break
        ob = _obstacle(rng, rng.uniform(1.0, L - 1.0), rng.uniform(-W / 2 + 0.3, W / 2 - 0.3))
        if min(math.hypot(ob.x - p[0], ob.y - p[1]) for p in (start_xy, goal_xy)) < ob.radius + 1.5:
            continue
        # keep the open side passable: obstacles only against the outer walls there
        if abs(ob.y) < W / 2 - 1.0 and a - 1.5 < ob.x < b + 1.5:
            continue
        if any(math.hypot(ob.x - o.x, ob.y - o.y) < ob.radius + o.radius + 0.5 for o in obstacles):
            continue
        obstacles.append(ob)
    return dict(walls=walls, obstacles=obstacles, floor=floor, ceiling=ceiling, wall_height=wall_height,
                lighting=light, start_xy=start_xy, goal=goal_xy, heading_ref=0.0)


def _corridor_layout(rng):
    """An S-shaped corridor: leg 1 along +x, a left turn into leg 2 (+y), a right turn into leg 3 (+x)."""
    floor, palette, wall_height, ceiling, light = _scene_style(rng)
    wall_height = max(wall_height, 2.0)
    W = float(rng.uniform(1.9, 2.4))
    L1, L2, L3 = (float(rng.uniform(3.5, 5.0)), float(rng.uniform(3.0, 5.0)), float(rng.uniform(3.5, 5.0)))
    xb, xe = -float(rng.uniform(1.0, 1.8)), L1 + L3
    h, t = W / 2, float(rng.uniform(0.15, 0.3))
    poly = [(xb, -h), (L1 + h, -h), (L1 + h, L2 - h), (xe, L2 - h), (xe, L2 + h), (L1 - h, L2 + h), (L1 - h, h), (xb, h)]
    tex = lambda: palette[int(rng.integers(len(palette)))]  # noqa: E731
    walls = [_wall(*poly[i], *poly[(i + 1) % len(poly)], t, wall_height, tex()) for i in range(len(poly))]
    start_xy, goal_xy = (0.0, 0.0), (xe - float(rng.uniform(0.8, 1.5)), L2)
    obstacles: list[Shape] = []
    if rng.uniform() < 0.5:  # mirror: a right then a left turn
        walls = [dataclasses.replace(w, y=-w.y, yaw=_wrap(-w.yaw)) for w in walls]
        goal_xy = (goal_xy[0], -goal_xy[1])
    return dict(walls=walls, obstacles=obstacles, floor=floor, ceiling=ceiling, wall_height=wall_height,
                lighting=light, start_xy=start_xy, goal=goal_xy, heading_ref=0.0)


def _roam_layout(rng):
    """A bigger room, maybe split by a partition with a doorway, scattered obstacles, random goal."""
    floor, palette, wall_height, ceiling, light = _scene_style(rng)
    L, W = float(rng.uniform(8.0, 16.0)), float(rng.uniform(6.0, 13.0))
    walls = _room_walls(rng, 0.0, 0.0, L, W, wall_height, palette)
    if rng.uniform() < 0.4:  # a partition across x = xp with a doorway
        xp = float(rng.uniform(0.35, 0.65)) * L
        door_w = float(rng.uniform(1.9, 2.6))
        door_y = float(rng.uniform(door_w / 2 + 0.5, W - door_w / 2 - 0.5))
        t = 0.2
        tex = palette[int(rng.integers(len(palette)))]
        walls.append(_wall(xp, 0.0, xp, door_y - door_w / 2, t, wall_height, tex))
        walls.append(_wall(xp, W, xp, door_y + door_w / 2, t, wall_height, tex))
    obstacles: list[Shape] = []
    n = int(rng.integers(4, 13))
    for _ in range(n * 5):
        ob = _obstacle(rng, rng.uniform(0.4, L - 0.4), rng.uniform(0.4, W - 0.4), scale=float(rng.uniform(0.8, 1.4)))
        if any(math.hypot(ob.x - o.x, ob.y - o.y) < ob.radius + o.radius + 0.3 for o in obstacles):
            continue
        obstacles.append(ob)
        if len(obstacles) >= n:
            break
    grid = rasterize(walls + obstacles, _bounds(walls), GRID_RESOLUTION).inflate(PLAN_INFLATION_MAX + 0.1)
    free_r, free_c = np.nonzero(~grid.occ)
    if len(free_r) < 10:
        raise _Retry
    for _ in range(50):
        i, j = rng.integers(len(free_r), size=2)
        s = grid.cell_to_world(free_r[i], free_c[i])
        g = grid.cell_to_world(free_r[j], free_c[j])
        if 3.0 <= math.hypot(g[0] - s[0], g[1] - s[1]) <= 10.0:
            break
    else:
        raise _Retry
    start_xy = (round(float(s[0]), 4), round(float(s[1]), 4))
    goal_xy = (round(float(g[0]), 4), round(float(g[1]), 4))
    heading_ref = math.atan2(goal_xy[1] - start_xy[1], goal_xy[0] - start_xy[0])
    return dict(walls=walls, obstacles=obstacles, floor=floor, ceiling=ceiling, wall_height=wall_height,
                lighting=light, start_xy=start_xy, goal=goal_xy, heading_ref=heading_ref,
                yaw_offset=float(rng.uniform(-math.pi, math.pi)))


def _validate(layout: str, d: dict, bounds) -> dict:
    """Check the family's defining property; raise _Retry when it does not hold."""
    grid = rasterize(d["walls"] + d["obstacles"], bounds, GRID_RESOLUTION)
    s, g = d["start_xy"], d["goal"]
    plan = grid.inflate(PLAN_INFLATION_MAX)
    if not _clearance_ok(plan, s, g) or not plan.connected(s, g):
        raise _Retry
    info = {}
    if layout == "unobstructed":
        if not plan.segment_free(s, g):
            raise _Retry
    elif layout == "obstructed":
        if grid.inflate(ROBOT_RADIUS).segment_free(s, g):
            raise _Retry
    elif layout in ("corner", "obstructed_goal"):
        if grid.line_of_sight(s, g):
            raise _Retry
    return info


def generate_scenario(family: str, seed: int, start_yaw_offset: float | None = None) -> Scenario:
    """The scenario of ``family`` (one of :data:`ALL_FAMILIES`) and ``seed``.

    ``start_yaw_offset`` (rad) sets the start heading relative to ``heading_ref``; by default it is
    0 for the evaluation families and drawn from the seed for ``training``.
    """
    if family not in ALL_FAMILIES:
        raise ValueError(f"unknown scenario family {family!r}; expected one of {ALL_FAMILIES}")
    rng = _rng(family, seed)
    if family == "training":
        layout = str(rng.choice(TRAINING_LAYOUTS, p=TRAINING_LAYOUT_PROBS))
    else:
        layout = family
    for attempt in range(200):
        try:
            if layout == "corner":
                d = _corner_layout(rng, (7.5, 8.5) if family != "training" else (4.5, 10.0))
            elif layout == "roam":
                d = _roam_layout(rng)
            elif layout == "obstructed_goal":
                d = _obstructed_goal_layout(rng)
            elif layout == "long_distance":
                d = _long_distance_layout(rng)
            elif layout == "corridor":
                d = _corridor_layout(rng)
            elif family == "training":
                d = _room_layout(rng, layout, (4.0, 10.0), 30.0, (0, 10))
            else:
                d = _room_layout(rng, layout, (7.5, 8.5), 20.0, (2, 8))
            bounds = _bounds(d["walls"])
            _validate(layout, d, bounds)
            break
        except _Retry:
            continue
    else:  # pragma: no cover - the ranges above make this practically unreachable
        raise RuntimeError(f"could not generate a valid {family!r} scenario for seed {seed}")
    if start_yaw_offset is None:
        if layout == "roam":
            start_yaw_offset = d["yaw_offset"]
        elif family == "training":
            start_yaw_offset = float(rng.uniform(-math.radians(60), math.radians(60)))
        else:
            start_yaw_offset = 0.0
    heading_ref = round(float(d["heading_ref"]), 6)
    sx, sy = d["start_xy"]
    return Scenario(
        family=family, seed=int(seed), layout=layout,
        walls=tuple(d["walls"]), obstacles=tuple(d["obstacles"]),
        floor=d["floor"], ceiling=d["ceiling"], wall_height=float(d["wall_height"]), lighting=d["lighting"],
        start=(round(float(sx), 4), round(float(sy), 4), _wrap(heading_ref + start_yaw_offset)),
        goal=(round(float(d["goal"][0]), 4), round(float(d["goal"][1]), 4)),
        heading_ref=heading_ref, start_yaw_offset=float(start_yaw_offset), bounds=bounds,
        info={"attempts": attempt + 1},
    )
