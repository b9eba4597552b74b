"""The one interface every planner implements."""

from __future__ import annotations

import time
from abc import ABC, abstractmethod

import numpy as np
import torch

from ..model.hydra import HydraModel
from .batching import Steps, run_alone
from .context import PlanningContext
from .frame_cache import FrameCache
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
    # True: search_steps yields its decoder passes, so batched plans share them (.batching);
    # False: only the context's passes are shared and the search runs in one go.
    batchable: bool = False

    def __init__(self, model: HydraModel, motion: CodeMotionTable | None = None):
        self.model = model
        self.motion = motion if motion is not None else CodeMotionTable(model)

    def plan(self, history: History, goal: Goal, *, constraints: CodeConstraints | None = None,
             deadline: Deadline | None = None, generator: torch.Generator | None = None,
             frame_cache: FrameCache | None = None) -> Plan:
        """``frame_cache``: the robot's latents of frames seen before (:mod:`.frame_cache`); the
        plan is the same with or without it, only the frames it holds are not encoded again."""
        return run_alone(self.model, self.plan_steps(history, goal, constraints=constraints, deadline=deadline,
                                                     generator=generator, frame_cache=frame_cache))

    def plan_steps(self, history: History, goal: Goal, *, constraints: CodeConstraints | None = None,
                   deadline: Deadline | None = None, generator: torch.Generator | None = None,
                   frame_cache: FrameCache | None = None) -> Steps:
        """:meth:`plan` as a generator of model calls, for :func:`.batching.run_batched`."""
        t0 = time.perf_counter()
        forbidden_pose, forbidden_action = self.motion.forbidden(constraints)
        ctx = yield from PlanningContext.steps(self.model, history, self.horizon, forbidden_pose, forbidden_action,
                                               frame_cache)
        plan = yield from self.search_steps(ctx, goal, deadline or Deadline(None), generator)
        plan.timing = {**ctx.timing, **plan.timing, "total": time.perf_counter() - t0}
        return plan

    def search_steps(self, ctx: PlanningContext, goal: Goal, deadline: Deadline,
                     generator: torch.Generator | None) -> Steps:
        """The search as a generator of model calls; by default :meth:`search` in one go."""
        return self.search(ctx, goal, deadline, generator)
        yield  # noqa: unreachable -- makes this a generator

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
