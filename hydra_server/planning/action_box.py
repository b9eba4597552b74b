"""The box continuous-action planners (the CEM and MPPI baselines) sample and clip in.

A planner's own limits (max speed, max yaw rate) give the box; a request's code constraints
narrow it. The constraints reach :meth:`Planner.search` only as forbidden-code masks inside the
:class:`PlanningContext`, so the box is narrowed to the motion envelope of the *allowed* action
codes (their decoded (v, w), :class:`CodeMotionTable`): a continuous command outside every
allowed code's range is one the request forbids (too fast, or turning the forbidden way).
Backward motion is never sampled: v >= 0, as in the training data (GNM filters backward motion).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from .motion import CodeMotionTable

__all__ = ["ActionBox"]


@dataclass(frozen=True)
class ActionBox:
    """v in [0, v_max] m/s, w in [w_min, w_max] rad/s."""

    v_max: float
    w_min: float
    w_max: float

    @classmethod
    def from_limits(cls, max_speed: float, max_yaw_rate: float, motion: CodeMotionTable | None = None,
                    forbidden_action: torch.Tensor | None = None) -> "ActionBox":
        """The planner's limits, intersected with the allowed action codes' envelope when a mask
        is given. Where the two do not overlap the constraints win (they are the request's hard
        limits; the planner's are only its sampling range)."""
        v_max, w_min, w_max = max_speed, -max_yaw_rate, max_yaw_rate
        if motion is not None and forbidden_action is not None:
            ok = ~forbidden_action.cpu()
            speed, yaw = motion.action_speed[ok], motion.action_yaw_rate[ok]
            v_max = min(v_max, float(speed.max()))
            lo, hi = float(yaw.min()), float(yaw.max())
            w_min, w_max = max(w_min, lo), min(w_max, hi)
            if w_min > w_max:
                w_min, w_max = lo, hi
        return cls(v_max=v_max, w_min=w_min, w_max=w_max)

    def clip(self, actions: torch.Tensor) -> torch.Tensor:
        """Clamp (..., 2) actions (v, w) into the box."""
        v = actions[..., 0].clamp(0.0, self.v_max)
        w = actions[..., 1].clamp(self.w_min, self.w_max)
        return torch.stack([v, w], dim=-1)
