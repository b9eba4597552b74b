"""The one interface every planner implements."""

from __future__ import annotations

import time
from abc import ABC, abstractmethod

import numpy as np
import torch

from ..model.hydra import HydraModel
from .context import PlanningContext
from .motion import CodeConstraints, CodeMotionTable
from .types import Deadline, Goal, History, Plan

__all__ = ["Planner"]


def _np(t: torch.Tensor) -> np.ndarray:
    return t.detach().float().cpu().numpy()


class Planner(ABC):
    """``plan(history, goal, ...) -> Plan``. Subclasses implement :meth:`search` on a prepared
    :class:`PlanningContext` and set ``name``.

    ``motion`` (the per-model code motion table) is computed once per model load; pass the same
    table to every planner of a model to share it.
    """

    name: str = "planner"
    horizon: int

    def __init__(self, model: HydraModel, motion: CodeMotionTable | None = None):
        self.model = model
        self.motion = motion if motion is not None else CodeMotionTable(model)

    def plan(self, history: History, goal: Goal, *, constraints: CodeConstraints | None = None,
             deadline: Deadline | None = None, generator: torch.Generator | None = None) -> Plan:
        t0 = time.perf_counter()
        forbidden_pose, forbidden_action = self.motion.forbidden(constraints)
        with torch.inference_mode():
            ctx = PlanningContext(self.model, history, self.horizon, forbidden_pose, forbidden_action)
            plan = self.search(ctx, goal, deadline or Deadline(None), generator)
        plan.timing = {**ctx.timing, **plan.timing, "total": time.perf_counter() - t0}
        return plan

    @abstractmethod
    def search(self, ctx: PlanningContext, goal: Goal, deadline: Deadline,
               generator: torch.Generator | None) -> Plan:
        ...

    def _result(self, *, actions, poses, cost_terms: dict[str, torch.Tensor | float], candidate_poses,
                candidate_costs, pose_codes, action_codes, iterations_done: int, iterations_requested: int,
                timing: dict[str, float]) -> Plan:
        return Plan(
            planner=self.name, actions=_np(actions), poses=_np(poses),
            cost_terms={k: float(v) for k, v in cost_terms.items()},
            candidate_poses=_np(candidate_poses), candidate_costs=_np(candidate_costs),
            pose_codes=pose_codes.detach().cpu().numpy().astype(np.int64),
            action_codes=action_codes.detach().cpu().numpy().astype(np.int64),
            iterations_done=iterations_done, iterations_requested=iterations_requested,
            timing=timing, dt=self.model.config.dt)
