"""Unicycle kinematics between a plan's pose path and its (v, w) commands.

The action space is the unicycle's (v m/s, w rad/s), held for dt per step (docs/DESIGN.md §2). The
robot must execute the path the planner scored, so every planner derives its action chunk from
its executed poses with :func:`unicycle_actions` (Eq. arc): the command of step k is the constant
(v, w) arc that starts at the pose the previous commands reach and ends on waypoint k. Integrated
with :func:`integrate_unicycle`, the chunk passes through every waypoint (up to the arc's
reachability), so position errors never accumulate along the horizon. Why the model's own action
head is not used for this: docs/planners.md §1.
"""

from __future__ import annotations

import math

import torch

from ..model.geometry import wrap_angle

__all__ = ["unicycle_actions", "integrate_unicycle", "arc_command", "MIN_ARC_SPEED"]

# Below this speed (m/s) a step is steered by its heading, not by the arc through its waypoint:
# the demonstrations turn in place at such speeds, and through a waypoint a few cm away the arc's
# turn (2 atan2(ly, lx)) follows the waypoint's jitter, not the intended rotation.
MIN_ARC_SPEED = 0.2


def arc_command(lx: torch.Tensor, ly: torch.Tensor, dyaw: torch.Tensor, duration: float,
                min_speed: float = MIN_ARC_SPEED) -> tuple[torch.Tensor, torch.Tensor]:
    """Eq. arc: the constant (v, w) that drives from the origin, heading +x, through the point
    (lx, ly) in ``duration`` seconds.

    The arc tangent to +x through (lx, ly) turns by phi = 2 atan2(ly, lx) and has length
    s = c (phi / 2) / sin(phi / 2), c = |(lx, ly)| its chord; so w = phi / duration and
    v = s / duration (s = c when phi = 0). A point behind the robot (lx < 0) would need a turn of
    more than pi: the step turns toward it by at most pi. When the chord is below
    ``min_speed * duration`` the step turns by the waypoint's heading change ``dyaw`` instead,
    w = dyaw / duration, and drives the point's forward offset, v = max(lx, 0) / duration.
    Any matching shapes -> (v, w) of the same shape.
    """
    chord = torch.hypot(lx, ly)
    phi = 2.0 * torch.atan2(ly, lx)
    phi = phi.clamp(-math.pi, math.pi)
    half = phi / 2
    # s / c = (phi/2) / sin(phi/2) -> 1 as phi -> 0; sin(half) >= sin(pi/2) > 0 for |half| <= pi/2.
    turning = half.abs() > 1e-6
    ratio = torch.where(turning, half / torch.sin(half).where(turning, 1.0), 1.0)
    moving = chord >= min_speed * duration
    v = torch.where(moving, chord * ratio / duration, lx.clamp_min(0) / duration)
    w = torch.where(moving, phi / duration, wrap_angle(dyaw) / duration)
    return v, w


# The recurrences below run once per step over every candidate at once, on x, y and yaw as three
# tensors (not one stacked pose): each step's arithmetic is the same, in fewer small kernels.

def unicycle_actions(poses: torch.Tensor, dt: float, min_speed: float = MIN_ARC_SPEED) -> torch.Tensor:
    """Eq. arc along a path: actions (..., h, 2) that drive a unicycle from the origin through
    the waypoints poses (..., h, 3) (robot frame at t), one step of ``dt`` each.

    Step k aims from the pose q_{k-1} the previous commands actually reach (q_0 = origin), not
    from waypoint k-1, so a waypoint the arc cannot meet exactly (a sideways code) costs only
    that step and the next one corrects it."""
    if poses.shape[-1] != 3 or poses.dim() < 2:
        raise ValueError(f"poses: expected shape (..., h, 3), got {tuple(poses.shape)}")
    if not (math.isfinite(dt) and dt > 0):
        raise ValueError(f"dt={dt!r} is invalid: expected seconds > 0")
    px, py, pyaw = poses.unbind(-1)  # (..., h) each
    x = y = yaw = poses.new_zeros(poses.shape[:-2])  # where the commands so far lead
    vs, ws = [], []
    for k in range(poses.shape[-2]):
        dx, dy = px[..., k] - x, py[..., k] - y
        c, s = torch.cos(yaw), torch.sin(yaw)
        lx, ly = c * dx + s * dy, -s * dx + c * dy  # waypoint k in q's frame
        v, w = arc_command(lx, ly, pyaw[..., k] - yaw, dt, min_speed)
        vs.append(v)
        ws.append(w)
        x, y, yaw = _arc_end(x, y, yaw, v, w, dt)
    return torch.stack([torch.stack(vs, -1), torch.stack(ws, -1)], dim=-1)  # (..., h, 2)


def _arc_end(x: torch.Tensor, y: torch.Tensor, yaw: torch.Tensor, v: torch.Tensor, w: torch.Tensor,
             dt: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Pose (x, y, yaw) after holding (v, w) for dt from (x, y, yaw): the exact unicycle arc."""
    dth = w * dt
    # Chord of the arc: length v dt sinc(dth / 2), direction th + dth / 2 (exact for any w).
    half = dth / 2
    turning = half.abs() > 1e-6
    sinc = torch.where(turning, torch.sin(half) / half.where(turning, 1.0), 1.0)
    chord = v * dt * sinc
    heading = yaw + half
    return x + chord * torch.cos(heading), y + chord * torch.sin(heading), wrap_angle(yaw + dth)


def integrate_unicycle(actions: torch.Tensor, dt: float) -> torch.Tensor:
    """Poses (..., h, 3) reached from the origin by holding each (v, w) of actions (..., h, 2)
    for dt: the exact arcs (what a robot executing the chunk open loop would drive)."""
    if actions.shape[-1] != 2 or actions.dim() < 2:
        raise ValueError(f"actions: expected shape (..., h, 2), got {tuple(actions.shape)}")
    v, w = actions.unbind(-1)
    x = y = yaw = actions.new_zeros(actions.shape[:-2])
    xs, ys, yaws = [], [], []
    for k in range(actions.shape[-2]):
        x, y, yaw = _arc_end(x, y, yaw, v[..., k], w[..., k], dt)
        xs.append(x)
        ys.append(y)
        yaws.append(yaw)
    return torch.stack([torch.stack(xs, -1), torch.stack(ys, -1), torch.stack(yaws, -1)], dim=-1)
