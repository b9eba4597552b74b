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
    ratio = torch.where(half.abs() > 1e-6, half / torch.sin(half).where(half.abs() > 1e-6, torch.ones_like(half)),
                        torch.ones_like(half))
    moving = chord >= min_speed * duration
    v = torch.where(moving, chord * ratio / duration, lx.clamp_min(0) / duration)
    w = torch.where(moving, phi / duration, wrap_angle(dyaw) / duration)
    return v, w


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
    q = torch.zeros_like(poses[..., 0, :])  # (..., 3) where the commands so far lead
    out = []
    for k in range(poses.shape[-2]):
        target = poses[..., k, :]
        dx, dy = target[..., 0] - q[..., 0], target[..., 1] - q[..., 1]
        c, s = torch.cos(q[..., 2]), torch.sin(q[..., 2])
        lx, ly = c * dx + s * dy, -s * dx + c * dy  # waypoint k in q's frame
        v, w = arc_command(lx, ly, target[..., 2] - q[..., 2], dt, min_speed)
        out.append(torch.stack([v, w], dim=-1))
        q = _arc_end(q, v, w, dt)
    return torch.stack(out, dim=-2)  # (..., h, 2)


def _arc_end(q: torch.Tensor, v: torch.Tensor, w: torch.Tensor, dt: float) -> torch.Tensor:
    """Pose after holding (v, w) for dt from q (..., 3): the exact unicycle arc."""
    th = q[..., 2]
    dth = w * dt
    # Chord of the arc: length v dt sinc(dth / 2), direction th + dth / 2 (exact for any w).
    half = dth / 2
    sinc = torch.where(half.abs() > 1e-6, torch.sin(half) / half.where(half.abs() > 1e-6, torch.ones_like(half)),
                       torch.ones_like(half))
    chord = v * dt * sinc
    return torch.stack([q[..., 0] + chord * torch.cos(th + half), q[..., 1] + chord * torch.sin(th + half),
                        wrap_angle(th + dth)], dim=-1)


def integrate_unicycle(actions: torch.Tensor, dt: float) -> torch.Tensor:
    """Poses (..., h, 3) reached from the origin by holding each (v, w) of actions (..., h, 2)
    for dt: the exact arcs (what a robot executing the chunk open loop would drive)."""
    if actions.shape[-1] != 2 or actions.dim() < 2:
        raise ValueError(f"actions: expected shape (..., h, 2), got {tuple(actions.shape)}")
    q = actions.new_zeros(*actions.shape[:-2], 3)
    out = []
    for k in range(actions.shape[-2]):
        q = _arc_end(q, actions[..., k, 0], actions[..., k, 1], dt)
        out.append(q)
    return torch.stack(out, dim=-2)
