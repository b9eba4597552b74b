"""The VertiFormer baseline: one-iteration MPPI over continuous actions with a geometric cost
(Sec. "Planning: Real-Time Feasibility via Discrete Search", Table global_planning: VertiFormer,
Continuous (MPPI), 1 iteration x 18 samples x length 12).

Gaussian action samples around a nominal sequence are rolled out through the model as forward
dynamics and scored by C_geo (plus an optional latent image term); the new nominal is their
softmax(-J / lambda) average. Without a discrete manifold VertiFormer cannot use C_prior, C_ent
or C_vq, and nothing is decoded to pixels, which is why it is fast. Details: docs/planners.md §4.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import torch

from .action_box import ActionBox
from .base import Planner
from .checks import config_error, is_finite as _finite, is_int as _is_int, number_pair
from .context import PlanningContext
from .costs import geometric_goal_cost, visual_goal_cost
from .types import Deadline, Goal, Plan

__all__ = ["MPPIConfig", "MPPIPlanner"]


def _bad(field: str, value, expected: str) -> ValueError:
    return config_error("mppi", field, value, expected)


def _pair(field: str, value, positive: bool) -> tuple[float, float]:
    return number_pair("mppi", field, value, positive)


@dataclass(frozen=True)
class MPPIConfig:
    # Table global_planning (VertiFormer): 1 iteration x 18 samples x length 12.
    iterations: int = 1
    candidates: int = 18
    # None = the model's horizon H (12 in the paper).
    horizon: int | None = None
    # lambda of w = softmax(-J / lambda): at 1.0 a candidate 1 m worse in C_geo weighs e^-1 as much.
    temperature: float = 1.0
    # Exploration noise (v m/s, w rad/s) per step: 0.3 m/s and 0.3 rad/s (~17 deg/s) vary
    # a 3 s rollout by about a metre and 50 deg at the horizon.
    noise_std: tuple[float, float] = (0.3, 0.3)
    # Sampling box: 1 m/s and 1 rad/s, the same limits as the CEM baseline.
    max_speed: float = 1.0
    max_yaw_rate: float = 1.0
    # C_img weight; 0 = geometric cost only (Table global_planning's VertiFormer is goal-position driven).
    image_weight: float = 0.0

    def __post_init__(self) -> None:
        for f in ("iterations", "candidates"):
            v = getattr(self, f)
            if not (_is_int(v) and v >= 1):
                raise _bad(f, v, "an integer >= 1")
        if self.horizon is not None and not (_is_int(self.horizon) and self.horizon >= 1):
            raise _bad("horizon", self.horizon, "an integer >= 1 or None")
        for f in ("temperature", "max_speed", "max_yaw_rate"):
            v = getattr(self, f)
            if not (_finite(v) and v > 0):
                raise _bad(f, v, "a finite number > 0")
        if not (_finite(self.image_weight) and self.image_weight >= 0):
            raise _bad("image_weight", self.image_weight, "a finite number >= 0")
        try:
            std = tuple(float(x) for x in self.noise_std)
        except (TypeError, ValueError):
            raise _bad("noise_std", self.noise_std, "a pair of numbers (v, w)") from None
        if len(std) != 2 or not all(math.isfinite(s) and s >= 0 for s in std):
            raise _bad("noise_std", self.noise_std, "a pair of finite numbers >= 0")
        object.__setattr__(self, "noise_std", std)


class MPPIPlanner(Planner):
    name = "mppi"

    def __init__(self, model, config: MPPIConfig | None = None, motion=None):
        super().__init__(model, motion)
        self.config = config or MPPIConfig()
        H = model.config.horizon
        self.horizon = self.config.horizon or H
        if self.horizon > H:
            raise _bad("horizon", self.horizon, f"at most the model's horizon {H}")

    def search(self, ctx: PlanningContext, goal: Goal, deadline: Deadline,
               generator: torch.Generator | None) -> Plan:
        cfg, dev = self.config, ctx.device
        B, h = cfg.candidates, self.horizon
        t_search = time.perf_counter()
        box = ActionBox.from_limits(cfg.max_speed, cfg.max_yaw_rate, self.motion, ctx.forbidden_action)
        goal_xy = None if goal.position is None else goal.position.to(dev)
        goal_lat = ctx.goal_latent(goal) if cfg.image_weight > 0 and goal.visible else None
        nominal = box.clip(torch.tensor([cfg.max_speed / 2, 0.0], device=dev).expand(h, 2))  # (h, 2)
        std = torch.tensor(cfg.noise_std, device=dev)  # (2,)

        cand_poses, cand_costs = [], []
        done, last_iter = 0, 0.0
        for i in range(cfg.iterations):
            if i > 0 and not deadline.allows(last_iter):
                break
            t_it = time.perf_counter()
            # CPU draw then move, so a seeded CPU generator gives the same samples on any device.
            eps = torch.randn(B, h, 2, generator=generator).to(dev) * std  # (B, h, 2)
            samples = box.clip(nominal + eps)  # (B, h, 2)
            ev = self._evaluate(ctx, samples, goal_xy, goal_lat)
            cand_poses.append(ev["poses"])
            cand_costs.append(ev["total"])
            weights = torch.softmax(-ev["total"] / cfg.temperature, dim=0)  # (B,)
            nominal = (weights[:, None, None] * samples).sum(0)  # (h, 2)
            done += 1
            last_iter = time.perf_counter() - t_it
        # One more rollout: the averaged sequence's own poses and codes.
        final = self._evaluate(ctx, nominal[None], goal_xy, goal_lat)
        t_end = time.perf_counter()
        return self._result(
            actions=nominal, poses=final["poses"][0], cost_terms={k: final[k][0] for k in ("geo", "img", "total")},
            candidate_poses=torch.cat(cand_poses), candidate_costs=torch.cat(cand_costs),
            pose_codes=final["pose_codes"][0], action_codes=final["action_codes"][0],
            iterations_done=done, iterations_requested=cfg.iterations,
            timing={"search": t_end - t_search})

    def _evaluate(self, ctx: PlanningContext, actions: torch.Tensor, goal_xy: torch.Tensor | None,
                  goal_lat: torch.Tensor | None) -> dict:
        """Forward dynamics of actions (B, h, 2) and their cost J (B,)."""
        m = self.model
        it = ctx.rollout_actions(actions)  # actions given, poses masked
        roll = ctx.rollout(it.pose.codes, it.action.codes)  # deterministic pose head, integrated
        c_geo = geometric_goal_cost(roll.poses, goal_xy)  # (B,)
        if goal_lat is None:
            img = c_geo.new_zeros(c_geo.shape)
        else:
            lat = m.decode_deterministic(it.pose.quantized, it.action.quantized,
                                         it.image.quantized).latents  # (B, h, C, h_l, w_l)
            img = self.config.image_weight * visual_goal_cost(lat, goal_lat, True).mean(-1)  # (B,)
        return {"geo": c_geo, "img": img, "total": c_geo + img, "poses": roll.poses,
                "pose_codes": roll.pose_codes, "action_codes": roll.action_codes}
