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

import numpy as np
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
    Any matching shapes -> (v, w) of the same shape (tensors, or NumPy arrays).
    """
    xp = torch if isinstance(lx, torch.Tensor) else np
    chord = xp.hypot(lx, ly)
    phi = xp.clip(2.0 * xp.arctan2(ly, lx), -math.pi, math.pi)
    half = phi / 2
    # s / c = (phi/2) / sin(phi/2) -> 1 as phi -> 0; sin(half) >= sin(pi/2) > 0 for |half| <= pi/2.
    turning = xp.abs(half) > 1e-6
    ratio = xp.where(turning, half / xp.sin(xp.where(turning, half, 1.0)), 1.0)
    moving = chord >= min_speed * duration
    v = xp.where(moving, chord * ratio / duration, xp.clip(lx, 0, None) / duration)
    w = xp.where(moving, phi / duration, wrap_angle(dyaw) / duration)
    return v, w


# The recurrences below run once per step over every candidate at once, on x, y and yaw apart.
# A search's are tiny (18 candidates) and serial, so a step is dozens of kernels of a few floats:
# without autograd they run on NumPy arrays on the host, where an elementwise op on a few floats
# costs a fraction of a torch kernel's dispatch (and a GPU would launch hundreds of kernels a call).
# Both namespaces run the same lines below; the result comes back as a tensor like the input.

def _host_arrays(t: torch.Tensor):
    """(namespace, per-step arrays): ``t`` (..., h, n) split along its last axis into n arrays of
    shape (h, ...), step-major so that step k is one contiguous row; NumPy when no gradient has to
    flow (float32 unless the tensor is float64), else torch views of ``t`` itself."""
    if t.requires_grad and torch.is_grad_enabled():
        return torch, t.movedim(-2, 0).unbind(-1)
    a = t.detach().to("cpu", torch.float64 if t.dtype == torch.float64 else torch.float32).numpy()
    a = np.ascontiguousarray(np.moveaxis(a, -1, 0))  # (n, ..., h)
    return np, tuple(np.ascontiguousarray(np.moveaxis(c, -1, 0)) for c in a)  # n x (h, ...)


def _as_like(xp, rows: list, like: torch.Tensor) -> torch.Tensor:
    """Per-step results (h x (...)) -> (..., h) on ``like``'s device and dtype."""
    out = xp.stack(rows, -1)
    if xp is np:
        out = torch.from_numpy(out).to(like.device, like.dtype)
    return out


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
    xp, (px, py, pyaw) = _host_arrays(poses)  # (h, ...) each
    x = y = yaw = xp.zeros_like(px[0])  # where the commands so far lead
    vs, ws = [], []
    for k in range(px.shape[0]):
        dx, dy = px[k] - x, py[k] - y
        c, s = xp.cos(yaw), xp.sin(yaw)
        lx, ly = c * dx + s * dy, c * dy - s * dx  # waypoint k in q's frame
        v, w = arc_command(lx, ly, pyaw[k] - yaw, dt, min_speed)
        vs.append(v)
        ws.append(w)
        x, y, yaw = _arc_end(x, y, yaw, v, w, dt)
    return torch.stack([_as_like(xp, vs, poses), _as_like(xp, ws, poses)], dim=-1)  # (..., h, 2)


def _arc_end(x, y, yaw, v, w, dt: float):
    """Pose (x, y, yaw) after holding (v, w) for dt from (x, y, yaw): the exact unicycle arc
    (tensors, or NumPy arrays)."""
    xp = torch if isinstance(x, torch.Tensor) else np
    dth = w * dt
    # Chord of the arc: length v dt sinc(dth / 2), direction th + dth / 2 (exact for any w).
    half = dth / 2
    turning = xp.abs(half) > 1e-6
    sinc = xp.where(turning, xp.sin(half) / xp.where(turning, half, 1.0), 1.0)
    chord = v * dt * sinc
    heading = yaw + half
    return x + chord * xp.cos(heading), y + chord * xp.sin(heading), wrap_angle(yaw + dth)


def integrate_unicycle(actions: torch.Tensor, dt: float) -> torch.Tensor:
    """Poses (..., h, 3) reached from the origin by holding each (v, w) of actions (..., h, 2)
    for dt: the exact arcs (what a robot executing the chunk open loop would drive)."""
    if actions.shape[-1] != 2 or actions.dim() < 2:
        raise ValueError(f"actions: expected shape (..., h, 2), got {tuple(actions.shape)}")
    xp, (v, w) = _host_arrays(actions)  # (h, ...) each
    x = y = yaw = xp.zeros_like(v[0])
    xs, ys, yaws = [], [], []
    for k in range(v.shape[0]):
        x, y, yaw = _arc_end(x, y, yaw, v[k], w[k], dt)
        xs.append(x)
        ys.append(y)
        yaws.append(yaw)
    return torch.stack([_as_like(xp, xs, actions), _as_like(xp, ys, actions), _as_like(xp, yaws, actions)], dim=-1)
