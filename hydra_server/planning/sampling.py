"""Sampling path following (Sec. "Path Following via Global Guidance", "Sub-Goal Sampling";
App. "Sampling: Candidate Path Guidance").

Candidates come from the shared mechanism (Eq. candidates, goal condition masked: the expert
prior and the pose vocabulary only), each re-quantised and decoded by the deterministic pose
head, then scored against the global planner's reference path (the curve from the robot through its
waypoints, resampled every 10 cm, so sparse waypoints still give the distance to the route they
sample) by the truncated Chamfer distance
with a progress reward (Eq. chamfer) blended with the deviation from the expert trajectory
(Eq. pathcost). The image codebook is not consulted (Sec. "Computational Trade-offs": latency
over visual obstacle checks; avoidance is inherited from the prior). The winner's actions are
the arcs through its poses (:mod:`.kinematics`).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import torch

from .base import Planner
from .candidates import decode_vocabulary_candidates
from .context import PlanningContext
from .kinematics import unicycle_actions
from .subgoal import PATH_SHAPES, densify
from .costs import chamfer_path_cost, path_cost, prior_deviation
from .types import Deadline, Goal, Plan

__all__ = ["SamplingConfig", "SamplingPathFollower"]


@dataclass(frozen=True)
class SamplingConfig:
    # None = the model's horizon H (12 steps = 3 s in the paper).
    horizon: int | None = None
    # As CFG: 1 expert default + 16 pure maneuvers + 16 mixes, one cheap linear decode each.
    num_candidates: int = 33
    # Eq. pathcost: 1 = strict path following; < 1 trusts the obstacle-avoiding prior more;
    # > 1 amplifies the path (the clamped prior term vanishes).
    omega: float = 1.0
    # Eq. chamfer's w_prog: the reward spans [0, w_prog] over the path ahead, so per metre of
    # progress it grows as the path ahead shortens; at 1 it outweighed the off-path distance near
    # the goal and the winner cut the last bend toward it (tuning seeds, corridor at 2 m waypoints:
    # w_prog 1 -> 7/10, 0.5 -> 10/10, 0.25 -> 9/10; obstructed goal, long distance, corner 10/10).
    progress_weight: float = 0.5
    # The shared mechanism's optional smoothed Gaussian perturbation (see CFGConfig); off by default.
    noise_scale: float = 0.0
    noise_alpha: float = 0.3
    # How the waypoints are joined before Eq. chamfer measures the distance to them
    # (subgoal.PATH_SHAPES): the polyline cuts the inside of every bend between two sparse
    # waypoints (tuning seeds, corridor at 2 m: polyline 5/10, spline 8/10).
    path_shape: str = "spline"

    def __post_init__(self) -> None:
        if self.horizon is not None and not (isinstance(self.horizon, int) and self.horizon >= 1):
            raise ValueError(f"sampling.horizon={self.horizon!r} is invalid: expected an integer >= 1 or None")
        if not (isinstance(self.num_candidates, int) and self.num_candidates >= 1):
            raise ValueError(f"sampling.num_candidates={self.num_candidates!r} is invalid: expected an integer >= 1")
        for f in ("omega", "progress_weight", "noise_scale"):
            v = getattr(self, f)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"sampling.{f}={v!r} is invalid: expected a finite number >= 0")
        if not 0 < self.noise_alpha <= 1:
            raise ValueError(f"sampling.noise_alpha={self.noise_alpha!r} is invalid: expected a number in (0, 1]")
        if self.path_shape not in PATH_SHAPES:
            raise ValueError(f"sampling.path_shape={self.path_shape!r} is invalid: expected one of {', '.join(PATH_SHAPES)}")


class SamplingPathFollower(Planner):
    name = "sampling"

    def __init__(self, model, config: SamplingConfig | None = None, motion=None):
        super().__init__(model, motion)
        self.config = config or SamplingConfig()
        H = model.config.horizon
        self.horizon = self.config.horizon or H
        if self.horizon > H:
            raise ValueError(f"sampling.horizon={self.horizon} is invalid: the model predicts at most {H} steps")

    def search(self, ctx: PlanningContext, goal: Goal, deadline: Deadline,
               generator: torch.Generator | None) -> Plan:
        # A single pass: nothing to cut short, so the deadline never truncates it.
        cfg = self.config
        path = densify(goal.reference_path().to(ctx.device), shape=cfg.path_shape)  # (N, 2): the path itself, not its waypoints
        t0 = time.perf_counter()
        pose_codes, poses = decode_vocabulary_candidates(ctx, cfg.num_candidates, generator,
                                                         cfg.noise_scale, cfg.noise_alpha)
        d_path = chamfer_path_cost(poses, path, cfg.progress_weight)  # (B,)
        deviation = prior_deviation(poses, ctx.prior_rollout.poses)  # (B,)
        costs = path_cost(d_path, deviation, cfg.omega)  # (B,)
        b = int(costs.argmin())
        t1 = time.perf_counter()
        actions = unicycle_actions(poses[b:b + 1], self.model.config.dt)  # executes what was scored
        action_codes = ctx.action_codes_for(actions)
        t2 = time.perf_counter()
        # Weighted terms of Eq. pathcost, so they add up to the total.
        terms = {"path": cfg.omega * d_path[b], "prior": max(1.0 - cfg.omega, 0.0) * deviation[b], "total": costs[b]}
        return self._result(
            actions=actions[0], poses=poses[b], cost_terms=terms, candidate_poses=poses, candidate_costs=costs,
            pose_codes=pose_codes[b], action_codes=action_codes[0], iterations_done=1, iterations_requested=1,
            timing={"search": t1 - t0, "decode": t2 - t1})
