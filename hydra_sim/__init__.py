"""hydra-sim: a pybullet (DIRECT, TinyRenderer) simulator for Hydra navigation.

Robot side: never imports torch. Modules:

- :mod:`hydra_sim.scene`: seeded scenarios (``unobstructed``, ``obstructed``, ``corner``; the
  path-following ``obstructed_goal``, ``long_distance``, ``corridor``; ``training``) as pure
  data, with a 2-D occupancy grid.
- :mod:`hydra_sim.world`: :class:`SimWorld`, a kinematic differential-drive robot with contact
  collision checks, speed/acceleration limits and an ego camera.
- :mod:`hydra_sim.expert`: A* + smoothing + pure pursuit demonstrations.
- :mod:`hydra_sim.record`: episodes in the GNM layout.
- :mod:`hydra_sim.evaluate`: closed-loop trials through ``hydra_client`` (Plan and FollowPath).
- :mod:`hydra_sim.cli`: ``hydra-sim record`` and ``hydra-sim eval``.
"""
from hydra_sim.scene import (
    ALL_FAMILIES,
    FAMILIES,
    FOLLOW_FAMILIES,
    PAPER_START_YAW_OFFSETS,
    PAPER_START_YAW_OFFSETS_DEG,
    ROBOT_RADIUS,
    OccupancyGrid,
    Scenario,
    generate_scenario,
)

__all__ = [
    "ALL_FAMILIES",
    "FAMILIES",
    "FOLLOW_FAMILIES",
    "PAPER_START_YAW_OFFSETS",
    "PAPER_START_YAW_OFFSETS_DEG",
    "ROBOT_RADIUS",
    "OccupancyGrid",
    "Scenario",
    "generate_scenario",
]
