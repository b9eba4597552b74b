"""A planner from its name and overrides: the one factory the server and the benchmarks share.

``hydra-server`` (per request) and ``hydra-bench`` (per workload) both build their planners here,
so a benchmark measures exactly the configuration the server runs. An override of ``None`` keeps
the planner's default (the paper's N=3, B=18, H). Which overrides apply to which planner:

- ``dlp``: iterations, candidates, horizon, weights (Eq. kpc).
- ``cem`` / ``mppi``: iterations, candidates, horizon; their costs have no KPC weights (the
  baselines are measured as published), so ``weights`` is ignored.
- ``cfg`` / ``sampling`` (path following): candidates, horizon, omega; one pass, so
  ``iterations`` and ``weights`` do not apply.
"""

from __future__ import annotations

__all__ = ["PLANNERS", "FOLLOWERS", "planner_config", "build_planner"]

PLANNERS = ("dlp", "cem", "mppi")  # search planners (the Plan RPC)
FOLLOWERS = ("cfg", "sampling")  # path followers (the FollowPath RPC)


def _classes(name: str):
    # Imported on use: a baseline does not depend on DLP, nor DLP on the baselines.
    if name == "dlp":
        from .dlp import DiscreteLatentPlanner, DLPConfig
        return DiscreteLatentPlanner, DLPConfig
    if name == "cem":
        from .cem import CEMConfig, CEMPlanner
        return CEMPlanner, CEMConfig
    if name == "mppi":
        from .mppi import MPPIConfig, MPPIPlanner
        return MPPIPlanner, MPPIConfig
    if name == "cfg":
        from .cfg import CFGConfig, CFGPathFollower
        return CFGPathFollower, CFGConfig
    if name == "sampling":
        from .sampling import SamplingConfig, SamplingPathFollower
        return SamplingPathFollower, SamplingConfig
    raise ValueError(f"planner={name!r} is unknown: expected one of {', '.join(PLANNERS + FOLLOWERS)}")


def planner_config(name: str, *, iterations: int | None = None, candidates: int | None = None,
                   horizon: int | None = None, weights=None, omega: float | None = None):
    """The config of planner ``name`` with the given overrides; a bad value is the config's own
    ``ValueError`` (which names the field, e.g. ``dlp.horizon=...``)."""
    _, config_cls = _classes(name)
    if name in FOLLOWERS:
        kw = dict(num_candidates=candidates, horizon=horizon, omega=omega)
    else:
        kw = dict(iterations=iterations, candidates=candidates, horizon=horizon)
        if name == "dlp":
            kw["weights"] = weights
        elif name == "cem" and candidates is not None:
            # Keep the default elite count valid for a small B: at most half the candidates.
            kw["elites"] = max(1, min(config_cls.elites, candidates // 2 or 1))
    return config_cls(**{k: v for k, v in kw.items() if v is not None})


def build_planner(name: str, model, motion=None, **overrides):
    """Planner ``name`` on ``model`` (sharing ``motion``, the model's code motion table, when
    given) configured by :func:`planner_config` ``(name, **overrides)``."""
    planner_cls, _ = _classes(name)
    return planner_cls(model, planner_config(name, **overrides), motion)
