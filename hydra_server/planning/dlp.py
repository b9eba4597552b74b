"""Discrete Latent Planning (Algorithm 1, App. "Latent Planning Algorithm Details").

Per request: encode the history once; decode the unbiased expert prior (future conditions
masked) and keep its logits for C_prior; then N iterations, each one batched decoder pass over B
candidate queries:

- Site 1: the continuous intent (a trajectory of per-step deltas, starting at the prior's
  rollout) is perturbed, delta_b = intent + sigma_i * std * e~_b with e~ Gaussian noise
  EMA-smoothed over the horizon (alpha_sm), std the training data's per-step delta std and
  sigma_i shrinking geometrically, and carried into the decoder as the query's intended poses;
  candidate 0 is unperturbed, so the current intent itself is always scored.
- Site 2: pose and action codes by top-K Gumbel-max over the cosine logits, the Gumbel noise
  EMA-smoothed over time with alpha_gum_i = min(0.4 + 0.15 i, 1) and temperature
  rho_i = rho_0 0.1^i; candidate 0 decodes greedily. Visual codes are the nearest codes: the
  visual terms of the cost (C_ent, C_vq) read the distribution and the error, not a sample.
- Candidates are decoded with the deterministic heads and ranked by Eq. kpc; the global best over
  all iterations wins; the intent moves with momentum toward the query that carries the
  iteration elite's predicted poses ("momentum update toward P_b*").

Only the winner is flow-decoded (pose/action heads, NFE 10) into the executed poses and actions.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import torch

from ..model.geometry import integrate_deltas, poses_to_deltas
from .base import Planner
from .context import PlanningContext
from .costs import (GOAL_COSTS, KPCWeights, geometric_goal_cost, kpc_cost, prior_nll, visual_entropy,
                    visual_goal_cost, visual_quantisation_error)
from .noise import ema_smooth, gumbel_noise, gumbel_smoothing, gumbel_temperature, topk_gumbel_max
from .types import Deadline, Goal, Plan

__all__ = ["DLPConfig", "DiscreteLatentPlanner"]


@dataclass(frozen=True)
class DLPConfig:
    # Table global_planning: 3 iterations x 18 samples x length 12.
    iterations: int = 3
    candidates: int = 18
    # None = the model's horizon H (12 in the paper).
    horizon: int | None = None
    # Site 2 restricts sampling to the 8 nearest codes: wide enough for alternative maneuvers,
    # narrow enough to stay cosine-near the intent (on-manifold).
    top_k: int = 8
    # rho_0: the cosine logits are cos/0.1 in [-10, 10]; at rho 1 the gaps between neighbouring
    # codes are comparable to Gumbel noise (std 1.28), so iteration 0 explores; rho_2 = 0.01 is greedy.
    rho0: float = 1.0
    # Site 2 on/off (off + sigma0 0 = greedy decoding of the intent).
    gumbel: bool = True
    # Site 1 scale in units of the training data's per-step pose-delta std (the model's
    # pose_target.std), so it transfers across robots and datasets. Before the EMA smoothing
    # (alpha_sm 0.3 leaves ~0.42 of it): ~0.8 std per step, i.e. turns of about +-0.2 rad/s
    # sustained over the horizon on the demo data.
    sigma0: float = 2.0
    # Geometric shrink per iteration: coarse-to-fine, CEM-like.
    sigma_decay: float = 0.5
    # Site 1 EMA coefficient alpha_sm (fixed, not annealed): low = smooth alternate paths.
    alpha_sm: float = 0.3
    # Fraction of the way the intent moves toward the elite's query each iteration.
    momentum: float = 0.5
    weights: KPCWeights = field(default_factory=KPCWeights)
    # C_geo form (costs.geometric_goal_cost): "final" is the paper's. "closest" (closest approach)
    # took the demo checkpoint from 5/10 to 9/10 unobstructed on the tuning scenes (seeds 100-101)
    # but not on the held-out ones (300-301: unobstructed 5/10 either way, obstructed 3/10 -> 1/10),
    # so the paper's form stays the default.
    goal_cost: str = "final"

    def __post_init__(self) -> None:
        if self.goal_cost not in GOAL_COSTS:
            raise ValueError(f"dlp.goal_cost={self.goal_cost!r} is invalid: expected one of {', '.join(GOAL_COSTS)}")
        for f in ("iterations", "candidates", "top_k"):
            v = getattr(self, f)
            if not (isinstance(v, int) and v >= 1):
                raise ValueError(f"dlp.{f}={v!r} is invalid: expected an integer >= 1")
        if self.horizon is not None and not (isinstance(self.horizon, int) and self.horizon >= 1):
            raise ValueError(f"dlp.horizon={self.horizon!r} is invalid: expected an integer >= 1 or None")
        if not self.rho0 > 0:
            raise ValueError(f"dlp.rho0={self.rho0!r} is invalid: expected a temperature > 0")
        if not self.sigma0 >= 0:
            raise ValueError(f"dlp.sigma0={self.sigma0!r} is invalid: expected >= 0")
        for f in ("sigma_decay", "momentum"):
            v = getattr(self, f)
            if not 0 <= v <= 1:
                raise ValueError(f"dlp.{f}={v!r} is invalid: expected a number in [0, 1]")
        if not 0 < self.alpha_sm <= 1:
            raise ValueError(f"dlp.alpha_sm={self.alpha_sm!r} is invalid: expected a number in (0, 1]")


class DiscreteLatentPlanner(Planner):
    name = "dlp"

    def __init__(self, model, config: DLPConfig | None = None, motion=None):
        super().__init__(model, motion)
        self.config = config or DLPConfig()
        H = model.config.horizon
        self.horizon = self.config.horizon or H
        if self.horizon > H:
            raise ValueError(f"dlp.horizon={self.horizon} is invalid: the model predicts at most {H} steps")

    def search(self, ctx: PlanningContext, goal: Goal, deadline: Deadline,
               generator: torch.Generator | None) -> Plan:
        cfg, m, dev = self.config, self.model, ctx.device
        B, h = cfg.candidates, self.horizon
        t_search = time.perf_counter()
        goal_xy = None if goal.position is None else goal.position.to(dev)
        use_img = goal.visible and cfg.weights.img > 0
        goal_lat = ctx.goal_latent(goal) if use_img else None
        prior = ctx.prior
        # The continuous intent is a kinodynamic trajectory, held as per-step body-frame deltas
        # (1, h, 3) and turned into a decoder query by the tokenizer; it starts at the expert
        # prior's rollout. Site 1 perturbs it there, in units of the training data's per-step
        # delta std: the decoder reads pose-carrying queries (that is what it was trained on), so
        # the perturbation reaches the decoded codes, whereas noise added to the query vector
        # itself decodes back to the prior (measured: lateral spread of 18 candidates' end points
        # 0.06 m either way, against a demonstrated turning range of +-0.5 rad/s).
        intent = poses_to_deltas(ctx.prior_rollout.poses)  # (1, h, 3)
        delta_std = m.pose_target.std  # (3,), a buffer: already on the model's device

        best: dict | None = None
        cand_poses, cand_costs = [], []
        done, last_iter = 0, 0.0
        for i in range(cfg.iterations):
            # Anytime: never start an iteration expected to end past the deadline (one always runs).
            if i > 0 and not deadline.allows(last_iter):
                break
            t_it = time.perf_counter()
            # Site 1: smoothed Gaussian noise on the continuous intent; candidate 0 unperturbed.
            eps = ema_smooth(torch.randn(B, h, 3, generator=generator), cfg.alpha_sm).to(dev)  # (B, h, 3)
            eps[0] = 0
            sigma = cfg.sigma0 * cfg.sigma_decay ** i
            queries = m.intent_queries(poses=integrate_deltas(intent + sigma * delta_std * eps))  # (B, h, d)
            it = ctx.decode(queries)  # one batched decoder pass for all B candidates
            # Site 2: top-K Gumbel-max with temporally smoothed Gumbel noise; candidate 0 greedy.
            rho, a_gum = gumbel_temperature(cfg.rho0, i), gumbel_smoothing(i)
            codes = {}
            for name, out in (("pose", it.pose), ("action", it.action)):
                g = None
                if cfg.gumbel:
                    g = ema_smooth(gumbel_noise(out.logits.shape, generator), a_gum).to(dev)  # (B, h, V)
                    g[0] = 0
                codes[name] = topk_gumbel_max(out.logits, cfg.top_k, rho, g)  # (B, h)
            roll = ctx.rollout(codes["pose"], codes["action"])
            pred_lat = None
            if goal_lat is not None:
                pred_lat = m.decode_deterministic(it.pose.quantized, it.action.quantized,
                                                  it.image.quantized).latents  # (B, h, C, h_l, w_l)
            terms = kpc_cost(
                c_geo=geometric_goal_cost(roll.poses, goal_xy, cfg.goal_cost),
                c_img=visual_goal_cost(pred_lat, goal_lat, True) if pred_lat is not None else roll.poses.new_zeros(B, h),
                c_prior=prior_nll(prior.pose.logits, codes["pose"]) + prior_nll(prior.action.logits, codes["action"]),
                c_ent=visual_entropy(it.image.logits),
                c_vq=visual_quantisation_error(it.image.error),
                weights=cfg.weights,
            )
            total = terms["total"]
            cand_poses.append(roll.poses)
            cand_costs.append(total)
            b = int(total.argmin())
            if best is None or float(total[b]) < best["total"]:
                best = {"total": float(total[b]), "terms": {k: v[b] for k, v in terms.items()},
                        "pose_codes": codes["pose"][b:b + 1], "action_codes": codes["action"][b:b + 1],
                        "iteration": i}
            # Momentum update of the intent toward the elite's predicted trajectory.
            intent = intent + cfg.momentum * (poses_to_deltas(roll.poses[b:b + 1]) - intent)
            done += 1
            last_iter = time.perf_counter() - t_it
        t_decode = time.perf_counter()
        # Only the winner is flow-decoded to continuous poses and actions.
        poses, actions = ctx.flow_decode(best["pose_codes"], best["action_codes"], generator)
        t_end = time.perf_counter()
        return self._result(
            actions=actions[0], poses=poses[0], cost_terms=best["terms"],
            candidate_poses=torch.cat(cand_poses), candidate_costs=torch.cat(cand_costs),
            pose_codes=best["pose_codes"][0], action_codes=best["action_codes"][0],
            iterations_done=done, iterations_requested=cfg.iterations,
            timing={"search": t_decode - t_search, "decode": t_end - t_decode})
