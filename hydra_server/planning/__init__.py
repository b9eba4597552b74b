"""Deployment-time use of the Hydra model: planners behind one interface, their costs, Imagine.

    from hydra_server.planning import DiscreteLatentPlanner, History, Goal
    plan = DiscreteLatentPlanner(model).plan(history, Goal(position=[6.0, 1.0]))
"""

from .base import Planner
from .cem import CEMConfig, CEMPlanner
from .cfg import CFGConfig, CFGPathFollower
from .costs import KPCWeights
from .dlp import DiscreteLatentPlanner, DLPConfig
from .frame_cache import FrameCache, FrameCacheConfig
from .imagine import ImaginedFrame, imagine
from .motion import CodeConstraints, CodeMotionTable
from .mppi import MPPIConfig, MPPIPlanner
from .sampling import SamplingConfig, SamplingPathFollower
from .types import Deadline, Goal, History, Plan

__all__ = ["Planner", "DiscreteLatentPlanner", "DLPConfig", "CFGPathFollower", "CFGConfig", "SamplingPathFollower",
           "SamplingConfig", "CEMPlanner", "CEMConfig", "MPPIPlanner", "MPPIConfig", "imagine", "ImaginedFrame",
           "KPCWeights", "FrameCache", "FrameCacheConfig", "CodeConstraints", "CodeMotionTable", "Deadline", "Goal", "History", "Plan"]
