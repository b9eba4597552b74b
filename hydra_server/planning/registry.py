"""A planner from its name and overrides: the one factory the server and the benchmarks share.

``hydra-server`` (per request) and ``hydra-bench`` (per workload) both build their planners here,
so a benchmark measures exactly the configuration the server runs. The names, and which overrides
(iterations, candidates, horizon, weights, omega) apply to which planner, are the table's
(:data:`hydra_client.planners.TABLE`, ``options``); an override that does not apply is ignored, and
``None`` keeps the planner's default (the paper's N=3, B=18, H). A benchmark may also set any
other field of the planner's config by its own name (CEM's ``visual_nfe``, say).
"""

from __future__ import annotations

import dataclasses
import importlib
from typing import NamedTuple

from hydra_client.planners import FOLLOW_MODES, PLANNERS, entry

__all__ = ["PLANNERS", "FOLLOWERS", "planner_config", "build_planner"]

FOLLOWERS = FOLLOW_MODES  # the path followers (the FollowPath RPC); PLANNERS: the search planners (Plan)


class _Implementation(NamedTuple):
    module: str  # under hydra_server.planning
    planner: str  # the Planner class
    config: str  # its config dataclass
    candidates_field: str = "candidates"  # the config field the ``candidates`` override sets


# Keyed by the table's names (a test checks they match). Modules import on use: a baseline does
# not depend on DLP, nor DLP on the baselines.
_IMPLEMENTATIONS = {
    "dlp": _Implementation(".dlp", "DiscreteLatentPlanner", "DLPConfig"),
    "cem": _Implementation(".cem", "CEMPlanner", "CEMConfig"),
    "mppi": _Implementation(".mppi", "MPPIPlanner", "MPPIConfig"),
    "cfg": _Implementation(".cfg", "CFGPathFollower", "CFGConfig", "num_candidates"),
    "sampling": _Implementation(".sampling", "SamplingPathFollower", "SamplingConfig", "num_candidates"),
}


def _classes(name: str):
    impl = _IMPLEMENTATIONS[entry(name).name]
    module = importlib.import_module(impl.module, __package__)
    return getattr(module, impl.planner), getattr(module, impl.config)


def planner_config(name: str, *, iterations: int | None = None, candidates: int | None = None,
                   horizon: int | None = None, weights=None, omega: float | None = None, **fields):
    """The config of planner ``name`` with the given overrides and config ``fields``; a bad value
    is the config's own ``ValueError`` (which names the field, e.g. ``dlp.horizon=...``)."""
    _, config_cls = _classes(name)
    given = dict(iterations=iterations, candidates=candidates, horizon=horizon, weights=weights, omega=omega)
    field_of = {"candidates": _IMPLEMENTATIONS[name].candidates_field}
    kw = {field_of.get(k, k): given[k] for k in entry(name).options if given[k] is not None}
    known = {f.name for f in dataclasses.fields(config_cls)}
    for k in fields:
        if k not in known or k in kw:
            raise ValueError(f"{name}.{k} is invalid: expected a field of {config_cls.__name__} "
                             f"that no override sets ({', '.join(sorted(known - set(kw)))})")
    if "elites" in known and "elites" not in fields and kw.get("candidates") is not None:
        # Keep the default elite count valid for a small B: at most half the candidates.
        kw["elites"] = max(1, min(config_cls.elites, kw["candidates"] // 2 or 1))
    return config_cls(**kw, **fields)


def build_planner(name: str, model, motion=None, **overrides):
    """Planner ``name`` on ``model`` (sharing ``motion``, the model's code motion table, when
    given) configured by :func:`planner_config` ``(name, **overrides)``."""
    planner_cls, _ = _classes(name)
    return planner_cls(model, planner_config(name, **overrides), motion)
