"""The NWM baseline: CEM over continuous action sequences, every candidate decoded to pixels
(Sec. "Problem Formulation", Eq. wm_dynamics; Table global_planning: NWM/B, Continuous (CEM),
3 iterations x 18 samples x length 12).

The model serves as a decoupled world model: the planner proposes actions from outside its
manifold, the model rolls each out (actions as conditions, poses masked), and every candidate's
frames are rendered (visual flow head, then the VAE decoder) and compared with the goal image in
pixel space. That rendering is what makes the NWM loop slow, and it is kept even without a goal
image because the benchmark measures exactly that loop. Cost, CEM update and code constraints:
docs/planners.md §3.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import torch

from .action_box import ActionBox
from .base import Planner
from .checks import config_error, is_finite as _finite, is_int as _is_int, number_pair
from .context import PlanningContext
from .costs import geometric_goal_cost
from .types import Deadline, Goal, Plan, pixels

__all__ = ["CEMConfig", "CEMPlanner"]


def _bad(field: str, value, expected: str) -> ValueError:
    return config_error("cem", field, value, expected)


def _pair(field: str, value, positive: bool) -> tuple[float, float]:
    return number_pair("cem", field, value, positive)


@dataclass(frozen=True)
class CEMConfig:
    # Table global_planning (NWM/B): 3 iterations x 18 samples x length 12, the same as DLP.
    iterations: int = 3
    candidates: int = 18
    # None = the model's horizon H (12 in the paper, Table global_planning's length 12).
    horizon: int | None = None
    # Elites refitted per iteration: 4 of 18 (~22 %), within the usual 10-25 % of CEM.
    elites: int = 4
    # Sampling box: 1 m/s and 1 rad/s cover the Jackal/Spot commands of the paper's trials.
    max_speed: float = 1.0
    max_yaw_rate: float = 1.0
    # None = (max_speed / 2, 0): start in the middle of the speed range, driving straight.
    init_mean: tuple[float, float] | None = None
    # None = (max_speed / 2, max_yaw_rate / 2): the first iteration spans the whole box at ~1 sigma.
    init_std: tuple[float, float] | None = None
    # Visual flow-head Euler steps per candidate; None = the model's nfe_visual (50 in the paper).
    visual_nfe: int | None = None
    # Weight of the pixel MSE (in [0, 1]^2 units) against C_geo in metres.
    pixel_weight: float = 1.0
    # Candidates per VAE-decode call: 6 x 12 frames at 224^2 keeps the SD decoder's peak activation
    # memory to a few GB; it changes memory only, never the result.
    decode_chunk: int = 6

    def __post_init__(self) -> None:
        for f in ("iterations", "candidates", "elites", "decode_chunk"):
            v = getattr(self, f)
            if not (_is_int(v) and v >= 1):
                raise _bad(f, v, "an integer >= 1")
        if self.elites > self.candidates:
            raise _bad("elites", self.elites, f"at most candidates={self.candidates}")
        for f in ("horizon", "visual_nfe"):
            v = getattr(self, f)
            if v is not None and not (_is_int(v) and v >= 1):
                raise _bad(f, v, "an integer >= 1 or None")
        for f in ("max_speed", "max_yaw_rate"):
            v = getattr(self, f)
            if not (_finite(v) and v > 0):
                raise _bad(f, v, "a finite number > 0")
        if not (_finite(self.pixel_weight) and self.pixel_weight >= 0):
            raise _bad("pixel_weight", self.pixel_weight, "a finite number >= 0")
        # None stays None (not resolved here), so dataclasses.replace(max_speed=...) moves the default.
        if self.init_mean is not None:
            object.__setattr__(self, "init_mean", _pair("init_mean", self.init_mean, False))
        if self.init_std is not None:
            object.__setattr__(self, "init_std", _pair("init_std", self.init_std, True))

    @property
    def initial_mean(self) -> tuple[float, float]:
        """mu of the first iteration, (v m/s, w rad/s) per step."""
        return (self.max_speed / 2, 0.0) if self.init_mean is None else self.init_mean

    @property
    def initial_std(self) -> tuple[float, float]:
        """sigma of the first iteration, (v m/s, w rad/s) per step."""
        return (self.max_speed / 2, self.max_yaw_rate / 2) if self.init_std is None else self.init_std


class CEMPlanner(Planner):
    name = "cem"

    def __init__(self, model, config: CEMConfig | None = None, motion=None):
        super().__init__(model, motion)
        self.config = config or CEMConfig()
        H = model.config.horizon
        self.horizon = self.config.horizon or H
        if self.horizon > H:
            raise _bad("horizon", self.horizon, f"at most the model's horizon {H}")
        self.visual_nfe = self.config.visual_nfe or model.config.nfe_visual

    def search(self, ctx: PlanningContext, goal: Goal, deadline: Deadline,
               generator: torch.Generator | None) -> Plan:
        cfg, dev = self.config, ctx.device
        B, h = cfg.candidates, self.horizon
        t_search = time.perf_counter()
        box = ActionBox.from_limits(cfg.max_speed, cfg.max_yaw_rate, self.motion, ctx.forbidden_action)
        goal_xy = None if goal.position is None else goal.position.to(dev)
        goal_pixels = self._goal_pixels(ctx, goal)  # (3, S, S) or None
        mu = box.clip(torch.tensor(cfg.initial_mean, device=dev).expand(h, 2))  # (h, 2)
        sigma = torch.tensor(cfg.initial_std, device=dev).expand(h, 2).clone()  # (h, 2)

        best: dict | None = None
        cand_poses, cand_costs = [], []
        done, last_iter, render = 0, 0.0, 0.0
        for i in range(cfg.iterations):
            # Anytime: never start an iteration expected to end past the deadline (one always runs).
            if i > 0 and not deadline.allows(last_iter):
                break
            t_it = time.perf_counter()
            # CPU draw then move, so a seeded CPU generator gives the same candidates on any device.
            eps = torch.randn(B, h, 2, generator=generator).to(dev)  # (B, h, 2)
            actions = box.clip(mu + sigma * eps)  # (B, h, 2) v in [0, v_max], w in [w_min, w_max]
            ev = self._evaluate(ctx, actions, goal_xy, goal_pixels, generator)
            render += ev["render_seconds"]
            total = ev["total"]  # (B,)
            cand_poses.append(ev["poses"])
            cand_costs.append(total)
            b = int(total.argmin())
            if best is None or float(total[b]) < best["total"]:
                best = {"total": float(total[b]), "terms": {k: ev[k][b] for k in ("geo", "img", "total")},
                        "actions": actions[b], "poses": ev["poses"][b],
                        "pose_codes": ev["pose_codes"][b], "action_codes": ev["action_codes"][b]}
            # Refit N(mu, sigma) per step and dimension to the elites (cheapest candidates).
            elite = total.topk(cfg.elites, largest=False).indices  # (E,)
            mu = actions[elite].mean(0)  # (h, 2)
            sigma = actions[elite].std(0, unbiased=False)  # (h, 2)
            done += 1
            last_iter = time.perf_counter() - t_it
        t_end = time.perf_counter()
        return self._result(
            actions=best["actions"], poses=best["poses"], cost_terms=best["terms"],
            candidate_poses=torch.cat(cand_poses), candidate_costs=torch.cat(cand_costs),
            pose_codes=best["pose_codes"], action_codes=best["action_codes"],
            iterations_done=done, iterations_requested=cfg.iterations,
            timing={"search": t_end - t_search, "render": render})

    def _goal_pixels(self, ctx: PlanningContext, goal: Goal) -> torch.Tensor | None:
        """The goal image (3, S, S) in [0, 1]: given, or the goal latent VAE-decoded once. NWM is an
        image-goal planner, so the goal image is used whether or not ``goal.visible`` is set."""
        if goal.image is not None:
            S = self.model.config.image_size
            if tuple(goal.image.shape) != (3, S, S):
                raise ValueError(f"goal.image: expected shape (3, {S}, {S}), got {tuple(goal.image.shape)}")
            return pixels(goal.image, ctx.device)
        if goal.latent is not None:
            return self.model.decode_latents(goal.latent.to(ctx.device).float()[None, None])[0, 0]
        return None

    def _evaluate(self, ctx: PlanningContext, actions: torch.Tensor, goal_xy: torch.Tensor | None,
                  goal_pixels: torch.Tensor | None, generator: torch.Generator | None) -> dict:
        """Roll out actions (B, h, 2) and render every candidate's frames; cost per candidate."""
        m, cfg = self.model, self.config
        it = ctx.rollout_actions(actions)  # actions given, poses masked (Eq. wm_dynamics)
        roll = ctx.rollout(it.pose.codes, it.action.codes)  # deterministic pose head, integrated
        t0 = time.perf_counter()
        # Every candidate rendered: visual flow head (visual_nfe steps), then the VAE decoder.
        latents = m.flow_decode_image(it.image.quantized, nfe=self.visual_nfe,
                                      generator=generator)  # (B, h, C, h_l, w_l)
        frames = torch.cat([m.decode_latents(latents[j:j + cfg.decode_chunk])
                            for j in range(0, latents.shape[0], cfg.decode_chunk)])  # (B, h, 3, S, S)
        render = time.perf_counter() - t0
        c_geo = geometric_goal_cost(roll.poses, goal_xy)  # (B,)
        if goal_pixels is None:
            c_pix = c_geo.new_zeros(c_geo.shape)
        else:
            c_pix = (frames[:, -1] - goal_pixels).pow(2).flatten(1).mean(-1)  # (B,) final frame MSE
        img = cfg.pixel_weight * c_pix
        return {"geo": c_geo, "img": img, "total": c_geo + img, "poses": roll.poses,
                "pose_codes": roll.pose_codes, "action_codes": roll.action_codes, "render_seconds": render}
