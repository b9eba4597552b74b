"""The lookahead subgoal a path follower tracks on a reference path (Sec. "Path Following via
Global Guidance": "a global planner ... provides a local subgoal g").

Given a whole path, tracking its last waypoint drives straight at a point metres beyond the next
bend, through whatever the path bends around. The subgoal is instead the point the horizon can
reach along the path, pulled back until the straight line to it stays inside a corridor around
the path (so it never cuts a corner by more than the corridor's half-width):

    s* = max { s in [s_0, s_0 + L] : max_{q on [origin, p(s)]} dist(q, path) <= w },

p(s) the path point at arc length s, s_0 the arc length of the path point nearest the robot,
L the reach (the distance the robot covers in h steps), w the corridor half-width. The path
joins the waypoints by straight chords or by the curve through them (:func:`path_curve`), which
is what the followers score against (Eq. chamfer's distances, CFG's path term).
"""

from __future__ import annotations

import torch

__all__ = ["lookahead_subgoal", "densify", "path_curve", "PATH_SHAPES", "CORRIDOR_M", "MIN_REACH_M",
           "DENSE_SPACING_M"]

# Corridor half-width (m): a robot radius (0.2 m) of deviation beside the path, plus slack for
# the plan's own curvature; a corner is never cut by more than this.
CORRIDOR_M = 0.3
# Shortest reach (m): a robot at rest (whose prior barely moves) still needs a subgoal ahead.
MIN_REACH_M = 1.0
_STEP_M = 0.05  # resolution of the search over s and of the chord's samples
# Path points every 10 cm: nearest-point distances (Eq. chamfer) then measure the distance to the
# path itself, not to its waypoints, which a global planner may space metres apart.
DENSE_SPACING_M = 0.1


def _point_at(pts: torch.Tensor, cum: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
    """Points at arc lengths s (N,) on the polyline pts (S, 2) with cumulative lengths cum (S,)."""
    i = torch.searchsorted(cum, s.clamp(0, float(cum[-1]))).clamp(1, pts.shape[0] - 1)  # (N,)
    seg = cum[i] - cum[i - 1]
    f = ((s - cum[i - 1]) / seg.clamp_min(1e-9)).clamp(0, 1)[:, None]
    return pts[i - 1] + f * (pts[i] - pts[i - 1])


def _distance_to(points: torch.Tensor, pts: torch.Tensor) -> torch.Tensor:
    """Distance of points (..., 2) to the polyline pts (S, 2) -> (...)."""
    if pts.shape[0] == 1:
        return torch.linalg.vector_norm(points - pts[0], dim=-1)
    a, b = pts[:-1], pts[1:]  # (S-1, 2)
    ab = b - a
    ap = points[..., None, :] - a  # (..., S-1, 2)
    t = ((ap * ab).sum(-1) / (ab * ab).sum(-1).clamp_min(1e-12)).clamp(0, 1)  # (..., S-1)
    closest = a + t[..., None] * ab
    return torch.linalg.vector_norm(points[..., None, :] - closest, dim=-1).amin(-1)


# How a follower reads the waypoints between them: "polyline" joins them by straight segments;
# "spline" by the centripetal Catmull-Rom curve through them (Eq. catmull_rom). A global planner's
# sparse waypoints are samples of a smooth route, and where it bends the chords between two samples
# cut the inside of the bend (by up to ~0.7 m at a right angle with 2 m spacing) while the curve
# through them stays nearer the route; centripetal parametrisation never loops or overshoots.
PATH_SHAPES = ("polyline", "spline")
_CURVE_SAMPLES = 16  # points per waypoint gap before the arc-length resampling


def catmull_rom(pts: torch.Tensor, samples: int = _CURVE_SAMPLES) -> torch.Tensor:
    """Eq. catmull_rom: the centripetal (alpha = 1/2) Catmull-Rom curve through pts (S, 2),
    S >= 2, each gap [P_i, P_i+1] sampled at ``samples`` points (Barry-Goldman's pyramid)

        t_{j+1} = t_j + |P_{j+1} - P_j|^(1/2),
        A_j = lerp(P_j, P_{j+1}; t), B_j = lerp(A_j, A_{j+1}; t), C = lerp(B_1, B_2; t),

    with reflected end points P_0 - (P_1 - P_0) and P_S + (P_S - P_S-1) (straight ends). Returns
    ((S-1) * samples + 1, 2), P_1 first and P_S last."""
    p = pts.float()
    ext = torch.cat([2 * p[:1] - p[1:2], p, 2 * p[-1:] - p[-2:-1]])  # (S+2, 2)
    knots = torch.cat([ext.new_zeros(1), torch.cumsum(
        torch.linalg.vector_norm(torch.diff(ext, dim=0), dim=-1).clamp_min(1e-6).sqrt(), 0)])  # (S+2,)
    p0, p1, p2, p3 = ext[:-3], ext[1:-2], ext[2:-1], ext[3:]  # (S-1, 2) each: the 4 control points of a gap
    t0, t1, t2, t3 = (knots[i:knots.shape[0] - 3 + i, None, None] for i in range(4))  # (S-1, 1, 1) each
    u = torch.arange(samples, device=p.device, dtype=p.dtype) / samples  # (n,)
    t = t1 + u[None, :, None] * (t2 - t1)  # (S-1, n, 1)

    def lerp(a, b, ta, tb):
        return ((tb - t) * a[:, None] + (t - ta) * b[:, None]) / (tb - ta)

    a1, a2, a3 = lerp(p0, p1, t0, t1), lerp(p1, p2, t1, t2), lerp(p2, p3, t2, t3)  # (S-1, n, 2)
    b1 = ((t2 - t) * a1 + (t - t0) * a2) / (t2 - t0)
    b2 = ((t3 - t) * a2 + (t - t1) * a3) / (t3 - t1)
    c = ((t2 - t) * b1 + (t - t1) * b2) / (t2 - t1)  # (S-1, n, 2)
    return torch.cat([c.reshape(-1, 2), p[-1:]])  # ((S-1)*n + 1, 2)


def path_curve(path: torch.Tensor, shape: str = "polyline") -> torch.Tensor:
    """The path a follower tracks: robot (origin) -> r_1 .. r_S as a polyline (S+1, 2) of its
    waypoints, or of points on the curve through them (``shape="spline"``)."""
    if shape not in PATH_SHAPES:
        raise ValueError(f"path shape={shape!r} is invalid: expected one of {', '.join(PATH_SHAPES)}")
    pts = torch.cat([path.new_zeros(1, 2), path.float()])  # (S+1, 2)
    return catmull_rom(pts) if shape == "spline" and pts.shape[0] > 2 else pts


def densify(path: torch.Tensor, spacing: float = DENSE_SPACING_M, shape: str = "polyline") -> torch.Tensor:
    """The path robot (origin) -> r_1 .. r_S (see :func:`path_curve`) resampled every ``spacing`` m
    of arc length (its last point r_S kept): (S, 2) -> (N, 2), the origin first."""
    pts = path_curve(path, shape)  # (S+1, 2) or the curve's points
    cum = torch.cat([pts.new_zeros(1), torch.cumsum(torch.linalg.vector_norm(torch.diff(pts, dim=0), dim=-1), 0)])
    if float(cum[-1]) < 1e-9:
        return pts[-1:]
    s = torch.cat([torch.arange(0, float(cum[-1]), spacing, device=pts.device), cum[-1:]])
    return _point_at(pts, cum, s)


def lookahead_subgoal(path: torch.Tensor, reach: float, corridor: float = CORRIDOR_M,
                      shape: str = "polyline") -> torch.Tensor:
    """s* above: path (S, 2) waypoints in the robot frame (robot at the origin), nearest first;
    ``reach`` L metres; ``corridor`` w metres; ``shape`` how p(s) joins r_1 .. r_S (see
    :func:`path_curve`) -> the subgoal (2,). A single waypoint is the subgoal itself."""
    pts = path.float()
    if pts.dim() != 2 or pts.shape[-1] != 2 or pts.shape[0] < 1:
        raise ValueError(f"path: expected shape (S >= 1, 2), got {tuple(pts.shape)}")
    if pts.shape[0] == 1:
        return pts[0]
    if shape != "polyline":
        pts = path_curve(pts, shape)[_CURVE_SAMPLES:]  # (N, 2) the curve from r_1 on
    cum = torch.cat([pts.new_zeros(1), torch.cumsum(torch.linalg.vector_norm(torch.diff(pts, dim=0), dim=-1), 0)])
    # s_0: the arc length of the path point nearest the robot, on a fine resampling.
    grid = torch.arange(0, float(cum[-1]) + _STEP_M, _STEP_M, device=pts.device).clamp_max(cum[-1])  # (N,)
    samples = _point_at(pts, cum, grid)  # (N, 2)
    s0 = grid[int(torch.linalg.vector_norm(samples, dim=-1).argmin())]
    cand = grid[(grid >= s0) & (grid <= s0 + max(reach, 0.0))]  # (M,) candidate arc lengths, increasing
    ends = _point_at(pts, cum, cand)  # (M, 2)
    # Chord from the robot to each candidate end, sampled every ~_STEP_M.
    n = max(2, int(float(torch.linalg.vector_norm(ends, dim=-1).max()) / _STEP_M) + 1)
    u = torch.linspace(0, 1, n, device=pts.device)[None, :, None]  # (1, n, 1)
    chords = u * ends[:, None, :]  # (M, n, 2)
    # Only the part of the chord beyond the robot's first corridor-width counts: the robot may
    # start off the path, and the chord's first metre then is its way back onto it.
    dev = _distance_to(chords, pts)  # (M, n)
    far = torch.linalg.vector_norm(chords, dim=-1) > corridor + float(_distance_to(pts.new_zeros(1, 2), pts)[0])
    worst = torch.where(far, dev, torch.zeros_like(dev)).amax(-1)  # (M,)
    ok = (worst <= corridor).nonzero()
    k = int(ok[-1]) if ok.numel() else 0
    return ends[k]
