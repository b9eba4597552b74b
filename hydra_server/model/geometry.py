"""Planar (SE(2)) pose algebra in the robot frame, as pure tensor functions.

Conventions (``docs/DESIGN.md`` §2): a pose is ``(x, y, yaw)`` in metres and radians; the
robot frame at time t has the current pose at the origin, heading along +x, y to the left,
yaw counter-clockwise. Nothing here normalises by robot speed (App. "The Flaw of Action
Normalization").

The model's pose *targets* are per-step body-frame deltas: step k's delta is pose k expressed in
the frame of pose k-1 (pose 0 = the current pose = origin). A pose code is then a kinodynamic
primitive — a one-step displacement — exactly what App. "Analysis of the Kinodynamic Codebook"
plots (1-step ΔX, ΔY coverage), and a constant code repeated over the horizon integrates to an
arc, which is how App. cfg's "pure maneuvers" read.
"""

from __future__ import annotations

import math

import numpy as np
import torch

__all__ = ["wrap_angle", "to_frame", "poses_to_deltas", "integrate_deltas"]


def wrap_angle(a):
    """Wrap angles to (-pi, pi]: a tensor, or a NumPy array (the planners' host-side recurrences)."""
    floor = torch.floor if isinstance(a, torch.Tensor) else np.floor
    return a - 2 * math.pi * floor((a + math.pi) / (2 * math.pi))


def to_frame(poses: torch.Tensor, origin: torch.Tensor) -> torch.Tensor:
    """Express ``poses`` (..., T, 3) in the frame of ``origin`` (..., 3): T_origin^-1 * T_pose."""
    dx = poses[..., 0] - origin[..., None, 0]
    dy = poses[..., 1] - origin[..., None, 1]
    c, s = torch.cos(origin[..., None, 2]), torch.sin(origin[..., None, 2])
    x = c * dx + s * dy
    y = -s * dx + c * dy
    yaw = wrap_angle(poses[..., 2] - origin[..., None, 2])
    return torch.stack([x, y, yaw], dim=-1)


def poses_to_deltas(poses: torch.Tensor) -> torch.Tensor:
    """Per-step body-frame deltas of a trajectory that starts at the origin.

    poses: (..., H, 3) in the robot frame at t  ->  deltas: (..., H, 3), delta_k = T_{k-1}^-1 T_k.
    """
    origin = torch.zeros_like(poses[..., :1, :])
    prev = torch.cat([origin, poses[..., :-1, :]], dim=-2)  # (..., H, 3)
    dx = poses[..., 0] - prev[..., 0]
    dy = poses[..., 1] - prev[..., 1]
    c, s = torch.cos(prev[..., 2]), torch.sin(prev[..., 2])
    return torch.stack([c * dx + s * dy, -s * dx + c * dy, wrap_angle(poses[..., 2] - prev[..., 2])], dim=-1)


def integrate_deltas(deltas: torch.Tensor) -> torch.Tensor:
    """Compose per-step body-frame deltas (..., H, 3) into poses (..., H, 3) in the robot frame at t.

    yaw_k = sum_{j<=k} dyaw_j;  p_k = sum_{j<=k} R(yaw_{j-1}) [dx_j, dy_j]  (yaw_0 = 0).
    """
    yaw = torch.cumsum(deltas[..., 2], dim=-1)
    prev_yaw = yaw - deltas[..., 2]
    c, s = torch.cos(prev_yaw), torch.sin(prev_yaw)
    x = torch.cumsum(c * deltas[..., 0] - s * deltas[..., 1], dim=-1)
    y = torch.cumsum(s * deltas[..., 0] + c * deltas[..., 1], dim=-1)
    return torch.stack([x, y, wrap_angle(yaw)], dim=-1)
