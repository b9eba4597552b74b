"""Plain data types shared by every planner: the observation history, the goal, the plan.

Frames and units (docs/DESIGN.md §2): poses are (x m, y m, yaw rad) in the robot frame at the newest
observation (origin, heading +x, y left); actions are (v m/s, w rad/s); images are float
(3, S, S) in [0, 1] or uint8 (3, S, S) in 0..255 at the model's image size; latents are scaled VAE
latents (C, h, w).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np
import torch

__all__ = ["History", "Goal", "Plan", "Deadline", "pixels"]


def pixels(images: torch.Tensor, device) -> torch.Tensor:
    """Images (..., 3, S, S) as float in [0, 1] on ``device``. uint8 (0..255, what the server's
    wire layer keeps: a quarter of the memory to hold and to copy to the device) is scaled here,
    on the planning thread; float passes through unchanged."""
    images = images.to(device)
    return images.float().div_(255.0) if images.dtype == torch.uint8 else images.float()


def _finite(name: str, t: torch.Tensor | None) -> None:
    # Integer images are finite by construction; checking them would only cost a pass.
    if t is not None and t.is_floating_point() and not bool(torch.isfinite(t).all()):
        raise ValueError(f"{name}: expected finite values, got NaN or inf")


@dataclass
class History:
    """K observations O_{t-K+1..t}. Give ``images`` (K, 3, S, S) (float in [0, 1] or uint8) or ``latents``
    (K, C, h, w); ``poses`` (K, 3) in the robot frame at t (the last is the origin);
    ``actions`` (K, 2) = a_{t-K}..a_{t-1}. ``*_valid`` (K,) bool mark missing readings.
    ``image_digests``: each image's :func:`.frame_cache.frame_digest` (None where unknown), where
    the frames were decoded, so a plan with a frame cache need not hash them again. They must be
    these images' digests (replace both together): a stale one hands a plan another frame's latent."""

    poses: torch.Tensor
    actions: torch.Tensor
    images: torch.Tensor | None = None
    latents: torch.Tensor | None = None
    image_valid: torch.Tensor | None = None
    pose_valid: torch.Tensor | None = None
    action_valid: torch.Tensor | None = None
    image_digests: tuple[bytes | None, ...] | None = None

    def __post_init__(self) -> None:
        if (self.images is None) == (self.latents is None):
            raise ValueError("history: expected exactly one of images or latents")
        if self.image_digests is not None:
            self.image_digests = tuple(self.image_digests)
            n = None if self.images is None else self.images.shape[0]
            if len(self.image_digests) != n or not all(d is None or isinstance(d, bytes) for d in self.image_digests):
                raise ValueError(f"history.image_digests: expected one digest (bytes or None) per image "
                                 f"({n if n is not None else 'no images given'}), got {len(self.image_digests)}")
        for name in ("poses", "actions", "images", "latents"):
            _finite(f"history.{name}", getattr(self, name))


@dataclass
class Goal:
    """What to plan toward. Any combination of:

    - ``position`` (2,) metres in the robot frame at t (C_geo, the subgoal g of Eq. subgoal);
    - ``image`` (3, S, S) (float in [0, 1] or uint8) or ``latent`` (C, h, w) of the goal view (C_img), used only
      when ``visible`` says the goal is in view (Table goal_visibility_ablation);
    - ``path`` (S, 2) reference waypoints in the robot frame (Eq. chamfer), nearest first.
    """

    position: torch.Tensor | None = None
    image: torch.Tensor | None = None
    latent: torch.Tensor | None = None
    visible: bool = False
    path: torch.Tensor | None = None

    def __post_init__(self) -> None:
        if self.position is not None:
            self.position = torch.as_tensor(self.position, dtype=torch.float32).reshape(-1)[:2]
            if self.position.numel() != 2:
                raise ValueError("goal.position: expected (x, y)")
        if self.path is not None:
            self.path = torch.as_tensor(self.path, dtype=torch.float32)
            if self.path.dim() != 2 or self.path.shape[1] != 2 or self.path.shape[0] < 1:
                raise ValueError(f"goal.path: expected shape (S >= 1, 2), got {tuple(self.path.shape)}")
        for name in ("position", "image", "latent", "path"):
            _finite(f"goal.{name}", getattr(self, name))

    def reference_path(self) -> torch.Tensor:
        """The path a path follower scores against: the given path, else origin -> position."""
        if self.path is not None:
            return self.path
        if self.position is not None:
            return torch.stack([torch.zeros(2), self.position])
        raise ValueError("goal: expected a position or a path")


@dataclass
class Plan:
    """A planner's answer. Arrays are numpy float32; h = planned horizon."""

    planner: str
    actions: np.ndarray  # (h, 2) v m/s, w rad/s, a_t..a_{t+h-1}
    poses: np.ndarray  # (h, 3) x, y, yaw in the robot frame at t
    cost_terms: dict[str, float]  # the elite's terms (total included)
    candidate_poses: np.ndarray  # (M, h, 3) every evaluated candidate, for a branch-tree view
    candidate_costs: np.ndarray  # (M,)
    pose_codes: np.ndarray  # (h,) the executed plan's pose codes
    action_codes: np.ndarray  # (h,) the executed plan's action codes
    iterations_done: int
    iterations_requested: int
    timing: dict[str, float] = field(default_factory=dict)  # seconds: vae, encode, search, decode, total
    dt: float = 0.25

    @property
    def partial(self) -> bool:
        """True when a deadline cut the search short (best-so-far returned)."""
        return self.iterations_done < self.iterations_requested


class Deadline:
    """A time budget on the monotonic clock. ``Deadline(None)`` never expires.

    Planners call :meth:`allows` before each iteration with the duration of the previous one, so
    a search stops at an iteration boundary and overruns the deadline by at most one iteration.
    """

    def __init__(self, seconds: float | None = None, *, at: float | None = None):
        if seconds is not None and (not math.isfinite(seconds) or seconds < 0):
            raise ValueError(f"deadline seconds={seconds!r} is invalid: expected a finite number >= 0")
        self.at = at if at is not None else (None if seconds is None else time.monotonic() + seconds)

    def remaining(self) -> float:
        return math.inf if self.at is None else self.at - time.monotonic()

    def expired(self) -> bool:
        return self.remaining() <= 0

    def allows(self, next_step_seconds: float) -> bool:
        """Whether a step expected to take ``next_step_seconds`` still ends before the deadline."""
        return self.remaining() > next_step_seconds
