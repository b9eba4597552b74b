"""Classifier-Free Guidance path following (Sec. "Path Following via Global Guidance";
App. "Classifier-Free Guidance for Navigation Trajectory Generation").

The subgoal is the point the horizon can reach along the path (:mod:`.subgoal`), not its last
waypoint, so a path that bends around an obstacle gets a plan that bends with it. Candidates are
scored by the tracking cost to that subgoal (Eq. subgoal) plus their distance to the path. The
``vocabulary`` variant (the default) scores fixed maneuvers re-quantised through the codebooks and
executes the very decode it scored, and keeps the robot inside a corridor around the path
(Eq. corridor; turning in place when no maneuver can); ``extrapolation`` pushes the prior's intent toward the path's
(z~_g = z_0 + omega (z_g - z_0)), cheaper but able to leave the codebook's manifold. Details:
docs/planners.md §2.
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
from .costs import chamfer_path_cost, corridor_excess, subgoal_tracking_cost
from .subgoal import CORRIDOR_M, MIN_REACH_M, PATH_SHAPES, densify, lookahead_subgoal
from .types import Deadline, Goal, Plan

__all__ = ["CFGConfig", "CFGPathFollower", "guided_intent", "resample_path"]

VARIANTS = ("vocabulary", "extrapolation")
# Cost per metre outside the corridor: 1 cm outweighs any difference in the tracking and path
# terms (metres), so a candidate inside always beats one outside; among candidates that all leave,
# the one that leaves least wins.
CORRIDOR_PENALTY = 1000.0


@dataclass(frozen=True)
class CFGConfig:
    # None = the model's horizon H (12 steps = 3 s in the paper, Table global_planning's length).
    horizon: int | None = None
    # 1 expert default + 16 pure maneuvers + 16 mixes: a quarter of the paper's 64-entry pose
    # vocabulary as pure codes per request, as many mixes near the prior; all snapped and decoded
    # with the linear head (no decoder pass), so N costs microseconds.
    num_candidates: int = 33
    # App. cfg's vocabulary candidates by default: extrapolation risks manifold deviation on
    # long routes (Sec. path-following experiments, Long Distance).
    variant: str = "vocabulary"
    # The subgoal lies this fraction of the prior's 3 s reach along the path (at least 1 m): the
    # robot executes about a third of a plan before the next replaces it, so, like a pure-pursuit
    # lookahead, a nearer subgoal keeps the plan on the part of the path it is about to drive
    # (held-out seeds, 2 m waypoints: 1.0 -> 0.5 took corridor 4/10 -> 7/10, obstructed goal
    # 7/10 -> 10/10; benchmarks/results/path_following.md).
    reach_fraction: float = 0.5
    # Given a path, each candidate also pays this times its mean distance to the path (Eq. chamfer's
    # first term, on the path resampled every 10 cm): the subgoal alone says where to end, not to
    # stay on the path on the way, and a plan toward it could still cut the corner it lies behind.
    # 0 = Eq. subgoal alone (the paper's score).
    path_weight: float = 1.0
    # How the subgoal and the path term join the waypoints (subgoal.PATH_SHAPES): the curve through
    # them stays nearer the route inside its bends, where the chords lead the subgoal across the
    # corner (tuning seeds at 2 m waypoints, fixed 0.22 s charge: corridor 6/10 -> 9/10, long
    # distance seed 102 3/5 -> 4/5).
    path_shape: str = "spline"
    # Vocabulary only: the corridor's half-width (m) around the path (on the path_shape curve) that
    # the plan's first corridor_s seconds must stay inside, Eq. corridor; 0 = no corridor. A
    # global planner's route keeps its clearance (the sim's A*: 0.55 m from the robot's centre);
    # 0.3 m of deviation leaves a 0.2 m robot's footprint clear of what the route passes. The
    # demo codebook's tightest turn is an arc of ~0.7 m radius, which swings wide of a sharp bend and
    # grazes what the route bends around; the path term alone only averages such a miss away.
    corridor_m: float = CORRIDOR_M
    # Only the part the robot executes before the next plan has to fit: it replans every
    # 0.25-0.5 s, so 1 s is twice that; a longer window rejects arcs for bends it will replan for.
    corridor_s: float = 1.0
    # When no maneuver stays inside, one more candidate turns in place toward the subgoal at the
    # allowed action codes' largest yaw rate (the data's fastest turn), so that there is always a
    # way to hold the corridor; it loses to any maneuver inside (it makes no progress).
    turn_in_place: bool = True
    # Extrapolation only: omega = 1 decodes the path-conditioned intent itself; 0 = the prior.
    omega: float = 1.0
    # Vocabulary only: no perturbation by default -- deterministic decode of fixed candidates is
    # reproducible; > 0 adds App. cfg's smoothed per-candidate, per-step Gaussian noise (unit-sphere scale).
    noise_scale: float = 0.0
    # EMA coefficient of that noise over time, as Site 1's alpha_sm (low = smooth perturbations).
    noise_alpha: float = 0.3

    def __post_init__(self) -> None:
        if self.horizon is not None and not (isinstance(self.horizon, int) and self.horizon >= 1):
            raise ValueError(f"cfg.horizon={self.horizon!r} is invalid: expected an integer >= 1 or None")
        if not (isinstance(self.num_candidates, int) and self.num_candidates >= 1):
            raise ValueError(f"cfg.num_candidates={self.num_candidates!r} is invalid: expected an integer >= 1")
        if self.variant not in VARIANTS:
            raise ValueError(f"cfg.variant={self.variant!r} is invalid: expected one of {', '.join(VARIANTS)}")
        if not (math.isfinite(self.reach_fraction) and self.reach_fraction > 0):
            raise ValueError(f"cfg.reach_fraction={self.reach_fraction!r} is invalid: expected a finite number > 0")
        if not (math.isfinite(self.path_weight) and self.path_weight >= 0):
            raise ValueError(f"cfg.path_weight={self.path_weight!r} is invalid: expected a finite number >= 0")
        if self.path_shape not in PATH_SHAPES:
            raise ValueError(f"cfg.path_shape={self.path_shape!r} is invalid: expected one of {', '.join(PATH_SHAPES)}")
        if not (math.isfinite(self.corridor_m) and self.corridor_m >= 0):
            raise ValueError(f"cfg.corridor_m={self.corridor_m!r} is invalid: expected a finite half-width >= 0 m")
        if not (math.isfinite(self.corridor_s) and self.corridor_s > 0):
            raise ValueError(f"cfg.corridor_s={self.corridor_s!r} is invalid: expected a finite number of seconds > 0")
        if not (math.isfinite(self.omega) and self.omega >= 0):
            raise ValueError(f"cfg.omega={self.omega!r} is invalid: expected a finite guidance scale >= 0")
        if not (math.isfinite(self.noise_scale) and self.noise_scale >= 0):
            raise ValueError(f"cfg.noise_scale={self.noise_scale!r} is invalid: expected a finite number >= 0")
        if not 0 < self.noise_alpha <= 1:
            raise ValueError(f"cfg.noise_alpha={self.noise_alpha!r} is invalid: expected a number in (0, 1]")


def guided_intent(z_uncond: torch.Tensor, z_cond: torch.Tensor, omega: float) -> torch.Tensor:
    """Sec. path following: z~_g = z_0 + omega (z_g - z_0). Any matching shapes."""
    return z_uncond + omega * (z_cond - z_uncond)


def resample_path(path: torch.Tensor, steps: int) -> torch.Tensor:
    """The reference path as intended future poses: the polyline robot (origin) -> r_1 .. r_S
    resampled at arc lengths L k / steps, k = 1..steps (evenly by arc length; k = 0 is the robot
    itself, not a future step), yaw along the segment each point lies on. (S, 2) -> (steps, 3),
    robot frame. A path of zero length gives poses at the origin with yaw 0."""
    pts = torch.cat([path.new_zeros(1, 2), path.float()])  # (S+1, 2): start from where the robot is
    seg = torch.diff(pts, dim=0)  # (S, 2)
    seg_len = torch.linalg.vector_norm(seg, dim=-1)  # (S,)
    cum = torch.cat([seg_len.new_zeros(1), torch.cumsum(seg_len, 0)])  # (S+1,) arc length at each vertex
    s = cum[-1] * torch.arange(1, steps + 1, dtype=cum.dtype, device=cum.device) / steps  # (steps,)
    # First vertex at or past s: for s > 0 the segment before it has positive length.
    end = torch.searchsorted(cum, s).clamp(1, pts.shape[0] - 1)  # (steps,)
    frac = ((s - cum[end - 1]) / seg_len[end - 1].clamp_min(1e-9)).clamp(0, 1)
    xy = pts[end - 1] + frac[:, None] * seg[end - 1]  # (steps, 2)
    yaw = torch.atan2(seg[end - 1, 1], seg[end - 1, 0])  # (steps,) atan2(0, 0) = 0 for a null path
    return torch.cat([xy, yaw[:, None]], dim=-1)


class CFGPathFollower(Planner):
    name = "cfg"

    def __init__(self, model, config: CFGConfig | None = None, motion=None):
        super().__init__(model, motion)
        self.config = config or CFGConfig()
        H = model.config.horizon
        self.horizon = self.config.horizon or H
        if self.horizon > H:
            raise ValueError(f"cfg.horizon={self.horizon} is invalid: the model predicts at most {H} steps")

    def search(self, ctx: PlanningContext, goal: Goal, deadline: Deadline,
               generator: torch.Generator | None) -> Plan:
        # A single pass: nothing to cut short, so the deadline never truncates it.
        cfg = self.config
        subgoal = self.subgoal(ctx, goal, cfg.reach_fraction, cfg.path_shape)
        t0 = time.perf_counter()
        if cfg.variant == "vocabulary":
            pose_codes, poses = decode_vocabulary_candidates(ctx, cfg.num_candidates, generator,
                                                             cfg.noise_scale, cfg.noise_alpha)
            path = None if goal.path is None else densify(goal.path.to(poses), shape=cfg.path_shape)  # once a plan
            track = self._score(poses, subgoal, path)  # (B,)
            excess = torch.zeros_like(track)
            if path is not None and cfg.corridor_m > 0:
                steps = max(1, min(self.horizon, math.ceil(cfg.corridor_s / self.model.config.dt - 1e-9)))
                excess = corridor_excess(poses, path, cfg.corridor_m, steps)  # (B,)
                turn = self._turn_in_place(ctx, subgoal) if cfg.turn_in_place and bool((excess > 0).all()) else None
                if turn is not None:
                    pose_codes = torch.cat([pose_codes, turn[0]])
                    poses = torch.cat([poses, turn[1]])
                    track = torch.cat([track, self._score(turn[1], subgoal, path)])
                    excess = torch.cat([excess, corridor_excess(turn[1], path, cfg.corridor_m, steps)])
            costs = track + CORRIDOR_PENALTY * excess
            b = int(costs.argmin())
            t1 = time.perf_counter()
            actions = unicycle_actions(poses[b:b + 1], self.model.config.dt)  # executes what was scored
            action_codes = ctx.action_codes_for(actions)
            terms = {"track": track[b], "corridor": excess[b], "total": costs[b]}
        else:
            pose_codes, action_codes = self._extrapolated_codes(ctx, goal)
            roll = ctx.rollout(pose_codes, action_codes)
            poses, actions = roll.poses, roll.actions
            path = None if goal.path is None else densify(goal.path.to(poses), shape=cfg.path_shape)
            costs = self._score(poses, subgoal, path)
            b = 0
            t1 = time.perf_counter()
            terms = {"track": costs[b], "total": costs[b]}
        t2 = time.perf_counter()
        return self._result(
            actions=actions[0], poses=poses[b], cost_terms=terms,
            candidate_poses=poses, candidate_costs=costs, pose_codes=pose_codes[b], action_codes=action_codes[0],
            iterations_done=1, iterations_requested=1, timing={"search": t1 - t0, "decode": t2 - t1})

    def _score(self, poses: torch.Tensor, subgoal: torch.Tensor, path: torch.Tensor | None) -> torch.Tensor:
        """Eq. subgoal, plus ``path_weight`` x the mean distance to the densified path when one is given."""
        costs = subgoal_tracking_cost(poses, subgoal)  # (B,)
        if path is not None and self.config.path_weight > 0:
            costs = costs + self.config.path_weight * chamfer_path_cost(poses, path, 0.0)
        return costs

    def _turn_in_place(self, ctx: PlanningContext, subgoal: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor] | None:
        """The candidate that turns on the spot toward the subgoal's bearing phi = atan2(g_y, g_x),
        yaw_k = sign(phi) min(w_max k dt, |phi|), at the largest yaw rate w_max of the allowed
        action codes that turn that way -> (pose codes (1, h), poses (1, h, 3)), the codes the
        nearest allowed pose codes to each step; None when the request forbids that turn."""
        dt, h = self.model.config.dt, self.horizon
        bearing = math.atan2(float(subgoal[1]), float(subgoal[0]))
        yaw_rate = self.motion.action_yaw_rate.to(ctx.device)  # (Va,)
        if ctx.forbidden_action is not None:
            yaw_rate = yaw_rate[~ctx.forbidden_action.to(ctx.device)]
        w_max = float((yaw_rate if bearing >= 0 else -yaw_rate).max()) if yaw_rate.numel() else 0.0
        if w_max <= 0 or abs(bearing) < 1e-6:
            return None
        k = torch.arange(1, h + 1, device=ctx.device, dtype=torch.float32)  # (h,)
        yaw = math.copysign(1.0, bearing) * (w_max * dt * k).clamp_max(abs(bearing))  # (h,)
        poses = torch.stack([torch.zeros_like(yaw), torch.zeros_like(yaw), yaw], dim=-1)[None]  # (1, h, 3)
        step = torch.stack([torch.zeros_like(yaw), torch.zeros_like(yaw), torch.diff(yaw, prepend=yaw.new_zeros(1))], -1)
        d = torch.cdist(step, self.motion.pose_delta.to(step))  # (h, Vp) to each code's one-step motion
        if ctx.forbidden_pose is not None:
            d = d.masked_fill(ctx.forbidden_pose.to(d.device), float("inf"))
        return d.argmin(-1)[None], poses

    @staticmethod
    def subgoal(ctx: PlanningContext, goal: Goal, reach_fraction: float = 0.5,
                path_shape: str = "polyline") -> torch.Tensor:
        """g: the goal position, else the path's lookahead subgoal at ``reach_fraction`` of the
        prior's reach, on the path joined as ``path_shape`` (2,)."""
        if goal.position is not None:
            return goal.position.to(ctx.device)
        if goal.path is None:
            raise ValueError("goal: expected a position or a path")
        prior = ctx.prior_rollout.poses[0, :, :2]  # (h, 2) where the unconditioned model would drive
        steps = torch.diff(torch.cat([prior.new_zeros(1, 2), prior]), dim=0)
        reach = max(reach_fraction * float(torch.linalg.vector_norm(steps, dim=-1).sum()), MIN_REACH_M)
        return lookahead_subgoal(goal.path.to(ctx.device), reach, shape=path_shape)

    def _extrapolated_codes(self, ctx: PlanningContext, goal: Goal) -> tuple[torch.Tensor, torch.Tensor]:
        """z~_g for the pose and action intents, re-quantised with the request's masks -> codes (1, h) each."""
        m = self.model
        intended = resample_path(goal.reference_path(), self.horizon).to(ctx.device)  # (h, 3)
        cond = ctx.decode(m.intent_queries(poses=intended[None]))  # z_g: the path unmasked as the pose condition
        w = self.config.omega
        pose_z = guided_intent(ctx.prior.pose.z, cond.pose.z, w)  # (1, h, D)
        action_z = guided_intent(ctx.prior.action.z, cond.action.z, w)  # (1, h, D)
        return ctx.decode_pose_intents(pose_z), m.action_codebook(action_z, ctx.forbidden_action).codes
