"""Builders for hydra.v1 request messages from plain Python/numpy arguments.

Shared by :class:`hydra_client.HydraClient` (unary calls) and :class:`hydra_client.DriveSession`.
Every bad argument raises ValueError naming that argument, before anything goes on the wire.
"""
from __future__ import annotations

import math
from typing import Any, Mapping, Optional

import numpy as np

from hydra_client._proto import hydra_pb2 as pb
from hydra_client.messages import IMAGE_FORMATS, _finite_vector, _image_to_proto
from hydra_client.planners import FOLLOW, GOAL, enums

__all__ = [
    "PLANNERS", "FOLLOW_MODES", "FRAMES",
    "frame_enum", "goal_proto", "options_proto", "path_points", "velocities", "image_format_enum",
    "follow_mode_enum", "omega_value", "path_update",
]

PLANNERS = enums(GOAL)  # name -> PlannerKind, from hydra_client.planners
FOLLOW_MODES = enums(FOLLOW)  # name -> FollowMode
FRAMES = {"robot": pb.FRAME_ROBOT, "odom": pb.FRAME_ODOM}
_WEIGHT_KEYS = ("img", "prior", "ent", "vq", "gamma")
_CONSTRAINT_KEYS = ("max_speed", "no_left_turns", "no_right_turns")
_UINT64_MAX = 2**64 - 1


def _choice(value: Any, table: dict, name: str) -> int:
    key = str(value).lower()
    if key not in table:
        raise ValueError(f"{name}: expected one of {sorted(table)}, got {value!r}")
    return table[key]


def frame_enum(frame: str, name: str = "frame") -> int:
    """"robot" (robot frame at the newest observation) or "odom" (the robot's odometry frame)."""
    return _choice(frame, FRAMES, name)


def _positive_int(value: Any, name: str, upper: int = 2**32 - 1) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or not 1 <= int(value) <= upper:
        raise ValueError(f"{name}: expected an integer in 1..{upper}, got {value!r}")
    return int(value)


def _nonneg_float(value: Any, name: str, positive: bool = False) -> float:
    try:
        f = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: expected a number, got {value!r}") from None
    if not math.isfinite(f) or f < 0 or (positive and f == 0):
        raise ValueError(f"{name}: expected a finite number {'>' if positive else '>='} 0, got {value!r}")
    return f


def goal_proto(
    goal_xy: Optional[Any] = None,
    goal_image: Optional[Any] = None,
    goal_visible: bool = False,
    frame: str = "robot",
) -> pb.Goal:
    """A Goal from (x, y) or (x, y, yaw) metres/radians in ``frame`` and/or a goal image.

    ``goal_image`` is a uint8 (H, W, 3) RGB array, JPEG/PNG bytes or a hydra.v1.Image; C_img is
    applied only when ``goal_visible`` (the goal is in view). Yaw is carried but not scored.
    """
    if goal_xy is None and goal_image is None:
        raise ValueError("goal_xy: give a goal position and/or goal_image")
    goal = pb.Goal(frame=frame_enum(frame, "frame"), visible=bool(goal_visible))
    if goal_xy is not None:
        n = int(np.asarray(goal_xy).size)
        if n not in (2, 3):
            raise ValueError(f"goal_xy: expected (x, y) or (x, y, yaw), got {n} numbers")
        vals = _finite_vector(goal_xy, n, "goal_xy", "(x, y[, yaw]) in metres/radians")
        goal.pose.CopyFrom(pb.Pose2D(x=vals[0], y=vals[1], yaw=vals[2] if n == 3 else 0.0))
    if goal_image is not None:
        goal.image.CopyFrom(_image_to_proto(goal_image, "goal_image"))
    return goal


def options_proto(
    planner: Optional[str] = None,
    iterations: Optional[int] = None,
    candidates: Optional[int] = None,
    horizon: Optional[int] = None,
    weights: Optional[Mapping[str, float]] = None,
    constraints: Optional[Mapping[str, Any]] = None,
    budget_ms: Optional[float] = None,
    seed: Optional[int] = None,
    omit_candidates: bool = False,
) -> pb.PlanOptions:
    """PlanOptions; None leaves the server default (the paper's N=3, B=18, H=12).

    Args:
        planner: a name in :data:`hydra_client.planners.PLANNERS` (DLP or the CEM / MPPI baselines).
        iterations / candidates / horizon: N, B, steps (1..H); positive integers. Which options
            apply to which planner: ``options`` of its :data:`hydra_client.planners.TABLE` entry.
        weights: KPC weights, keys among img, prior, ent, vq (>= 0), gamma (in (0, 1)) and
            raw_units (bool: apply the lambdas to the raw terms instead of the per-iteration
            normalised ones, see ``CostWeights`` in the proto).
        constraints: max_speed (m/s, > 0), no_left_turns, no_right_turns (bools).
        budget_ms: planner time budget, milliseconds (> 0); the call deadline also bounds it.
        seed: reproducible sampling, 1..2**64-1 (0/None = unseeded).
        omit_candidates: leave candidate poses/costs out of the reply to save bandwidth.
    """
    opts = pb.PlanOptions(omit_candidates=bool(omit_candidates))
    if planner is not None:
        opts.planner = _choice(planner, PLANNERS, "planner")
    if iterations is not None:
        opts.iterations = _positive_int(iterations, "iterations")
    if candidates is not None:
        opts.candidates = _positive_int(candidates, "candidates")
    if horizon is not None:
        opts.horizon = _positive_int(horizon, "horizon")
    if weights is not None:
        if not isinstance(weights, Mapping):
            raise ValueError(f"weights: expected a dict with keys among {_WEIGHT_KEYS}, got {type(weights).__name__}")
        for k, v in weights.items():
            if k == "raw_units":
                if not isinstance(v, (bool, np.bool_)):
                    raise ValueError(f"weights.raw_units: expected a bool, got {v!r}")
                opts.weights.raw_units = bool(v)
                continue
            if k not in _WEIGHT_KEYS:
                raise ValueError(f"weights: unknown key {k!r}; expected keys among {_WEIGHT_KEYS + ('raw_units',)}")
            f = _nonneg_float(v, f"weights.{k}")
            if k == "gamma" and not 0 < f < 1:
                raise ValueError(f"weights.gamma: must be in (0, 1), got {v!r}")
            setattr(opts.weights, k, f)
    if constraints is not None:
        if not isinstance(constraints, Mapping):
            raise ValueError(f"constraints: expected a dict with keys among {_CONSTRAINT_KEYS}")
        for k, v in constraints.items():
            if k not in _CONSTRAINT_KEYS:
                raise ValueError(f"constraints: unknown key {k!r}; expected keys among {_CONSTRAINT_KEYS}")
            if k == "max_speed":
                opts.constraints.max_speed = _nonneg_float(v, "constraints.max_speed", positive=True)
            else:
                setattr(opts.constraints, k, bool(v))
    if budget_ms is not None:
        opts.budget_ms = _nonneg_float(budget_ms, "budget_ms", positive=True)
    if seed is not None and seed != 0:
        opts.seed = _positive_int(seed, "seed", _UINT64_MAX)
    return opts


def path_points(path: Any, name: str = "path") -> list:
    """(N, 2) waypoints in metres, nearest first -> list of Point2D (N >= 1)."""
    try:
        arr = np.asarray(path, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: expected an (N, 2) array of waypoints in metres") from None
    if arr.ndim != 2 or arr.shape[1] != 2 or arr.shape[0] < 1:
        raise ValueError(f"{name}: expected shape (N, 2) with N >= 1, got {list(arr.shape)}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: waypoints must be finite")
    return [pb.Point2D(x=float(x), y=float(y)) for x, y in arr]


def velocities(actions: Any, name: str = "actions") -> list:
    """(S, 2) commands (v m/s, w rad/s) -> list of Velocity (S >= 1)."""
    try:
        arr = np.asarray(actions, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: expected an (S, 2) array of (v m/s, w rad/s)") from None
    if arr.ndim != 2 or arr.shape[1] != 2 or arr.shape[0] < 1:
        raise ValueError(f"{name}: expected shape (S, 2) with S >= 1, got {list(arr.shape)}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: commands must be finite")
    return [pb.Velocity(v=float(v), w=float(w)) for v, w in arr]


def image_format_enum(fmt: str, name: str = "format") -> int:
    key = str(fmt).lower()
    key = "jpeg" if key == "jpg" else key
    return _choice(key, IMAGE_FORMATS, name)


def follow_mode_enum(mode: str, name: str = "mode") -> int:
    return _choice(mode, FOLLOW_MODES, name)


def omega_value(omega: Optional[float], name: str = "omega") -> float:
    """Guidance scale; None = server default (sent as 0)."""
    return 0.0 if omega is None else _nonneg_float(omega, name, positive=True)


def path_update(path: Any, frame: str = "odom", mode: str = "sampling", omega: Optional[float] = None) -> pb.PathUpdate:
    return pb.PathUpdate(path=path_points(path, "path"), frame=frame_enum(frame, "frame"),
                         mode=follow_mode_enum(mode, "mode"), omega=omega_value(omega))
