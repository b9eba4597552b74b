"""Discrete Latent Planning (Algorithm 1, App. "Latent Planning Algorithm Details").

Search in the model's discrete latent space: encode the history once, decode the expert prior,
then N iterations of B candidates, each perturbed at Site 1 (the intended commands) and Site 2
(Gumbel-max over the pose codes), ranked by Eq. kpc on one normalisation for the whole search.
A candidate's commands are the arcs through its own decoded poses and its image terms read its
own rollout, so what is scored is what the robot drives, and the winner is executed as it was
scored (``execute="scored"``; ``"flow"`` flow-decodes it as Alg. 1's last line). Written as a
generator of model calls so several robots' plans can share passes (:mod:`.batching`).
Step by step: docs/planners.md §1.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import torch

from .base import Planner
from .batching import Steps, run_alone
from .context import PlanningContext
from .costs import (GOAL_COSTS, KPCWeights, geometric_goal_cost, kpc_cost, kpc_reference, prior_nll,
                    visual_entropy, visual_goal_cost, visual_quantisation_error)
from .kinematics import integrate_unicycle, unicycle_actions
from .noise import ema_gain, ema_smooth, gumbel_noise, gumbel_smoothing, gumbel_temperature, topk_gumbel_max
from .types import Deadline, Goal, Plan

__all__ = ["DLPConfig", "DiscreteLatentPlanner", "EXECUTE", "SAFETY_FROM"]

EXECUTE = ("scored", "flow")
# Which decoder pass the image terms (C_img, C_ent, C_vq) read: "executed" decodes the candidates'
# own rollouts (poses and the commands through them) once more, so the safety terms judge the
# path C_geo scores and the robot drives; "query" reads the pass that proposed them (the Site-1
# query's intended poses, or the prior's at iteration 0), one decoder pass fewer per iteration.
SAFETY_FROM = ("executed", "query")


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
    # Site 1 scale at iteration 1, in units of the training data's (v, w) std (the model's
    # action_target.std), so it transfers across robots and datasets; the smoothed noise has unit
    # stationary std, so sigma0 is the per-step spread of the perturbed commands. At 1.5 the
    # candidates' 3 s end headings span the demonstrations' (benchmarks/bench_execution.py).
    sigma0: float = 1.5
    # Geometric shrink per iteration after the first perturbed one: coarse-to-fine, CEM-like.
    sigma_decay: float = 0.5
    # Site 1 EMA coefficient alpha_sm (fixed, not annealed): low = smooth alternate paths.
    alpha_sm: float = 0.3
    # Fraction of the way the intent moves toward the best candidate so far each iteration;
    # 1 = the next iteration searches around it (Alg. 1: "queries around c_best").
    momentum: float = 1.0
    # How the winner is executed (docs/planners.md §1): as scored, or flow-decoded.
    execute: str = "scored"
    weights: KPCWeights = field(default_factory=KPCWeights)
    # C_geo form (costs.geometric_goal_cost): "final" is the paper's ||p_T - g||, which barely
    # sees a plan drifting off the goal's bearing while the goal is far; "reach" (closest approach
    # plus a turning-radius heading term) charges the drift while there is still room to turn
    # (benchmarks/results/closed_loop.md has the tuning and held-out numbers).
    goal_cost: str = "reach"
    # What the image terms judge (see SAFETY_FROM): the executed path, whatever it costs.
    safety_from: str = "executed"

    def __post_init__(self) -> None:
        if self.safety_from not in SAFETY_FROM:
            raise ValueError(f"dlp.safety_from={self.safety_from!r} is invalid: expected one of "
                             f"{', '.join(SAFETY_FROM)}")
        if self.execute not in EXECUTE:
            raise ValueError(f"dlp.execute={self.execute!r} is invalid: expected one of {', '.join(EXECUTE)}")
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

    @staticmethod
    def _keep_best(cands: dict, terms: dict, iteration: int, best: dict | None) -> dict:
        """The better of ``best`` and this candidate set's lowest total."""
        total = terms["total"]
        b = int(total.argmin())
        if best is not None and float(total[b]) >= best["total"]:
            return best
        return {"total": float(total[b]), "terms": {k: v[b] for k, v in terms.items()},
                "pose_codes": cands["pose_codes"][b:b + 1], "action_codes": cands["action_codes"][b:b + 1],
                "poses": cands["poses"][b:b + 1], "actions": cands["actions"][b:b + 1], "iteration": iteration}

    def __init__(self, model, config: DLPConfig | None = None, motion=None):
        super().__init__(model, motion)
        self.config = config or DLPConfig()
        H = model.config.horizon
        self.horizon = self.config.horizon or H
        if self.horizon > H:
            raise ValueError(f"dlp.horizon={self.horizon} is invalid: the model predicts at most {H} steps")

    batchable = True

    def search(self, ctx: PlanningContext, goal: Goal, deadline: Deadline,
               generator: torch.Generator | None) -> Plan:
        return run_alone(self.model, self.search_steps(ctx, goal, deadline, generator))

    def search_steps(self, ctx: PlanningContext, goal: Goal, deadline: Deadline,
                     generator: torch.Generator | None) -> Steps:
        """The search; each iteration's decoder pass is yielded (``.batching``)."""
        cfg, m, dev = self.config, self.model, ctx.device
        B, h, dt = cfg.candidates, self.horizon, m.config.dt
        t_search = time.perf_counter()
        goal_xy = None if goal.position is None else goal.position.to(dev)
        use_img = goal.visible and cfg.weights.img > 0
        goal_lat = ctx.goal_latent(goal) if use_img else None
        prior = ctx.prior
        # The continuous intent: commands (1, h, 2) that realise the prior's rollout.
        intent = unicycle_actions(ctx.prior_rollout.poses, dt)
        action_std = m.action_target.std  # (2,), a buffer: already on the model's device
        gain = ema_gain(cfg.alpha_sm, h)  # (h,) stationary std of the smoothed noise per step

        best: dict | None = None
        cand_poses, cand_costs = [], []
        first: dict | None = None  # iteration 0's cost inputs and candidates, scored again at iteration 1
        reference = None  # the shared normalisation, fixed once a perturbed iteration exists
        done, last_iter = 0, 0.0
        for i in range(cfg.iterations):
            # Anytime: never start an iteration expected to end past the deadline (one always runs).
            if i > 0 and not deadline.allows(last_iter):
                break
            t_it = time.perf_counter()
            if i == 0:
                it = prior  # unperturbed first pass: every query is the prior's (batch 1, broadcast)
            else:
                # Site 1: smoothed Gaussian noise on the commands; candidate 0 unperturbed.
                eps = ema_smooth(torch.randn(B, h, 2, generator=generator), cfg.alpha_sm) / gain[:, None]
                eps = eps.to(dev)  # (B, h, 2)
                eps[0] = 0
                sigma = cfg.sigma0 * cfg.sigma_decay ** (i - 1)
                cmds = intent + sigma * action_std * eps
                cmds = torch.stack([cmds[..., 0].clamp_min(0), cmds[..., 1]], dim=-1)  # demonstrations never reverse
                # One batched pass; when the image terms read the executed pass, this one is read
                # for its pose logits only and skips the visual codebook.
                it = yield ctx.decode_call(m.intent_queries(poses=integrate_unicycle(cmds, dt)),
                                           image=cfg.safety_from != "executed")
            # Site 2: top-K Gumbel-max with temporally smoothed Gumbel noise; candidate 0 greedy.
            rho, a_gum = gumbel_temperature(cfg.rho0, i), gumbel_smoothing(i)
            logits = it.pose.logits.expand(B, -1, -1)  # (B, h, V)
            g = None
            if cfg.gumbel:
                g = ema_smooth(gumbel_noise(logits.shape, generator), a_gum).to(dev)  # (B, h, V)
                g[0] = 0
            pose_codes = topk_gumbel_max(logits, cfg.top_k, rho, g)  # (B, h)
            poses = ctx.rollout(pose_codes, prior.action.codes.expand(B, -1)).poses  # (B, h, 3) scored path
            actions = unicycle_actions(poses, dt)  # (B, h, 2): what the robot would execute
            action_codes = ctx.action_codes_for(actions)  # coupled: the codes of those commands
            seen = it.image
            if cfg.safety_from == "executed":  # the future of the path that is scored and driven
                seen = (yield ctx.decode_call(m.intent_queries(poses=poses, actions=actions))).image
            pred_lat = None
            if goal_lat is not None:
                pred_lat = m.decode_deterministic(m.pose_codebook.lookup(pose_codes), m.action_codebook.lookup(action_codes),
                                                  seen.quantized.expand(B, -1, -1, -1)).latents  # (B, h, C, h_l, w_l)
            inputs = dict(
                c_geo=geometric_goal_cost(poses, goal_xy, cfg.goal_cost),
                c_img=visual_goal_cost(pred_lat, goal_lat, True) if pred_lat is not None else poses.new_zeros(B, h),
                c_prior=prior_nll(prior.pose.logits, pose_codes) + prior_nll(prior.action.logits, action_codes),
                c_ent=visual_entropy(seen.logits).expand(B, -1),
                c_vq=visual_quantisation_error(seen.error).expand(B, -1),
            )
            cands = {"pose_codes": pose_codes, "action_codes": action_codes, "poses": poses, "actions": actions}
            if i == 0:
                first = {"inputs": inputs, **cands}
            cand_poses.append(poses)
            if i == 1 and cfg.weights.normalize:
                # One scale for every iteration from here on, from the prior's candidates and the
                # widest search together; iteration 0 is scored again on it, so the prior's own
                # future pays its C_ent and C_vq like any other (normalised alone it paid none).
                both = {k: torch.cat([first["inputs"][k], inputs[k]]) for k in inputs}
                reference = kpc_reference(**both, weights=cfg.weights)
                terms0 = kpc_cost(**first["inputs"], weights=cfg.weights, reference=reference)
                cand_costs[0] = terms0["total"]
                best = self._keep_best(first, terms0, 0, None)
            terms = kpc_cost(**inputs, weights=cfg.weights, reference=reference)
            cand_costs.append(terms["total"])
            best = self._keep_best(cands, terms, i, best)
            # Momentum update of the intent toward the best candidate's commands.
            intent = intent + cfg.momentum * (best["actions"] - intent)
            done += 1
            last_iter = time.perf_counter() - t_it
        t_decode = time.perf_counter()
        poses, actions = best["poses"], best["actions"]
        if cfg.execute == "flow":
            poses, _ = ctx.flow_decode(best["pose_codes"], best["action_codes"], generator)
            actions = unicycle_actions(poses, dt)
        t_end = time.perf_counter()
        return self._result(
            actions=actions[0], poses=poses[0], cost_terms=best["terms"],
            candidate_poses=torch.cat(cand_poses), candidate_costs=torch.cat(cand_costs),
            pose_codes=best["pose_codes"][0], action_codes=best["action_codes"][0],
            iterations_done=done, iterations_requested=cfg.iterations,
            timing={"search": t_decode - t_search, "decode": t_end - t_decode})
