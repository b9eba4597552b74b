"""Deployment-time use of the Hydra model: planners behind one interface, their costs, Imagine.

    from hydra_server.planning import DiscreteLatentPlanner, History, Goal
    plan = DiscreteLatentPlanner(model).plan(history, Goal(position=[6.0, 1.0]))
"""

from .base import Planner
from .costs import KPCWeights
from .motion import CodeConstraints, CodeMotionTable
from .types import Deadline, Goal, History, Plan

__all__ = ["Planner", "KPCWeights", "CodeConstraints", "CodeMotionTable", "Deadline", "Goal", "History", "Plan"]
