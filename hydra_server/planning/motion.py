"""Code masking by decoded motion (App. "Emergent Physical Grounding").

Each pose code decodes (deterministic pose head) to a one-step body-frame displacement, and each
action code to a (v, w) command; from these the table knows which codes are fast, which turn
left and which turn right. Computed once per model load; a request's :class:`CodeConstraints`
then becomes boolean masks that every planner applies before choosing a code.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

__all__ = ["CodeConstraints", "CodeMotionTable"]


@dataclass(frozen=True)
class CodeConstraints:
    """What a request forbids. ``max_speed`` in m/s (None = no limit); a code turns when its
    yaw rate exceeds ``turn_threshold`` rad/s (0.1 rad/s ~ 6 deg/s: below it a code is straight)."""

    max_speed: float | None = None
    no_left_turns: bool = False
    no_right_turns: bool = False
    turn_threshold: float = 0.1

    def __post_init__(self) -> None:
        if self.max_speed is not None and not (math.isfinite(self.max_speed) and self.max_speed >= 0):
            raise ValueError(f"constraints.max_speed={self.max_speed!r} is invalid: expected a finite speed >= 0")
        if not (math.isfinite(self.turn_threshold) and self.turn_threshold >= 0):
            raise ValueError(f"constraints.turn_threshold={self.turn_threshold!r} is invalid: expected >= 0")

    @property
    def active(self) -> bool:
        return self.max_speed is not None or self.no_left_turns or self.no_right_turns

    def allows(self, speed: torch.Tensor, yaw_rate: torch.Tensor) -> torch.Tensor:
        ok = torch.ones_like(speed, dtype=torch.bool)
        if self.max_speed is not None:
            ok &= speed <= self.max_speed
        if self.no_left_turns:
            ok &= yaw_rate <= self.turn_threshold
        if self.no_right_turns:
            ok &= yaw_rate >= -self.turn_threshold
        return ok


class CodeMotionTable:
    """One-step decoded motion of every pose and action code of a model."""

    def __init__(self, model):
        dt = model.config.dt
        with torch.no_grad():
            pose_codes = model.pose_codebook.codebook()
            action_codes = model.action_codebook.codebook()
            deltas = model.pose_det(pose_codes).float().cpu()  # (Vp, 3) body-frame step
            actions = model.action_det(action_codes).float().cpu()  # (Va, 2)
        self.pose_delta = deltas
        self.pose_speed = torch.linalg.vector_norm(deltas[:, :2], dim=-1) / dt  # m/s
        self.pose_yaw_rate = deltas[:, 2] / dt  # rad/s, + = left
        self.action_speed = actions[:, 0].abs()
        self.action_yaw_rate = actions[:, 1]
        self.device = pose_codes.device

    def forbidden(self, constraints: CodeConstraints | None) -> tuple[torch.Tensor | None, torch.Tensor | None]:
        """(forbidden pose codes (Vp,), forbidden action codes (Va,)) as bool masks, or (None, None).
        Raises ValueError when the constraints leave no code of a modality."""
        if constraints is None or not constraints.active:
            return None, None
        pose_ok = constraints.allows(self.pose_speed, self.pose_yaw_rate)
        action_ok = constraints.allows(self.action_speed, self.action_yaw_rate)
        if not pose_ok.any():
            raise ValueError("constraints forbid every pose code: relax max_speed or the turn limits")
        if not action_ok.any():
            raise ValueError("constraints forbid every action code: relax max_speed or the turn limits")
        return (~pose_ok).to(self.device), (~action_ok).to(self.device)
