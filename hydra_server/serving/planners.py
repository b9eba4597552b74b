"""Request options -> a configured planner: which planner, its N/B/horizon/weights, code
constraints and seed (proto ``PlanOptions``, ``FollowMode``, ``omega``).

Zero/unset option fields keep each planner's defaults. The enum names a
:data:`hydra_client.planners.TABLE` entry, which says which options apply to it; the planner
itself comes from :mod:`hydra_server.planning.registry`. Limits are checked here, in the handler,
so a bad request is INVALID_ARGUMENT before it takes a queue slot. Constraints and the seed apply
to every planner.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch

from hydra_client._proto import hydra_pb2
from hydra_client.planners import FOLLOW, GOAL, PlannerEntry, from_enum

from ..planning.base import Planner
from ..planning.costs import KPCWeights
from ..planning.motion import CodeConstraints, CodeMotionTable
from ..planning.registry import FOLLOWERS, PLANNERS, build_planner
from .wire import WireError, check_enum

__all__ = ["PlannerFactory", "PlannerChoice", "PLANNERS", "FOLLOW_MODES", "MAX_ITERATIONS", "MAX_CANDIDATES",
           "MAX_CANDIDATE_EVALUATIONS"]

FOLLOW_MODES = FOLLOWERS  # FollowPath's modes by name (GetModelInfo.follow_modes)
# Request-size limits: far above the paper's 3 x 18 (DLP) and 33 (path following), low enough
# that one request cannot hold the model worker for minutes or exhaust device memory.
MAX_ITERATIONS = 64
MAX_CANDIDATES = 512
# ... and on their product, the candidate decodes one request may ask for (the paper: 3 x 18 = 54):
# 64 x 512 would hold the worker for thousands of decoder passes.
MAX_CANDIDATE_EVALUATIONS = 4096
# Guidance scale: the paper uses ~1; 100 is far past useful, and float32 costs stay finite.
MAX_OMEGA = 100.0


@dataclass
class PlannerChoice:
    """What one request runs: the planner, its constraints, and its seeded generator (or None);
    ``name``, ``overrides`` and ``seed`` say how it was built, for the recording (``--record``)."""

    planner: Planner
    constraints: CodeConstraints | None
    generator: torch.Generator | None
    budget_s: float | None  # options.budget_ms in seconds; None = no planner budget requested
    name: str = ""  # the registry name
    overrides: dict = field(default_factory=dict)  # the registry overrides it was built with
    seed: int = 0  # the request's seed, 0 = none


def _generator(seed: int) -> torch.Generator | None:
    # CPU generator: the planners draw on CPU and move, so a seed reproduces on any device.
    return None if seed == 0 else torch.Generator().manual_seed(int(seed))


class PlannerFactory:
    """Builds a planner per request. Planner objects are cheap (they hold a config); the model
    and the per-model code motion table are shared by all of them."""

    def __init__(self, model, motion: CodeMotionTable | None = None):
        self.model = model
        self.motion = motion if motion is not None else CodeMotionTable(model)
        self.horizon = model.config.horizon

    # --- shared option parsing ---------------------------------------------------------------
    def _common(self, o: hydra_pb2.PlanOptions, field: str) -> dict:
        if o.iterations > MAX_ITERATIONS:
            raise WireError(f"{field}.iterations", f"{o.iterations} exceeds the limit of {MAX_ITERATIONS}")
        if o.candidates > MAX_CANDIDATES:
            raise WireError(f"{field}.candidates", f"{o.candidates} exceeds the limit of {MAX_CANDIDATES}")
        if o.iterations * o.candidates > MAX_CANDIDATE_EVALUATIONS:
            raise WireError(f"{field}.candidates", f"iterations x candidates = {o.iterations} x {o.candidates} "
                                                   f"exceeds the limit of {MAX_CANDIDATE_EVALUATIONS}")
        if o.horizon > self.horizon:
            raise WireError(f"{field}.horizon", f"{o.horizon} exceeds the model's horizon H={self.horizon}")
        budget = None
        if o.budget_ms != 0:
            if not (math.isfinite(o.budget_ms) and o.budget_ms > 0):
                raise WireError(f"{field}.budget_ms", f"expected a finite time > 0 ms (0 = none), got {o.budget_ms}")
            budget = o.budget_ms / 1000.0
        return {"iterations": o.iterations or None, "candidates": o.candidates or None,
                "horizon": o.horizon or None, "budget_s": budget,
                "constraints": self._constraints(o, f"{field}.constraints"), "generator": _generator(o.seed),
                "seed": int(o.seed)}

    def _constraints(self, o: hydra_pb2.PlanOptions, field: str) -> CodeConstraints | None:
        if not o.HasField("constraints"):
            return None
        c = o.constraints
        max_speed = None
        if c.HasField("max_speed"):
            if not (math.isfinite(c.max_speed) and c.max_speed >= 0):
                raise WireError(f"{field}.max_speed", f"expected a finite speed >= 0 m/s, got {c.max_speed}")
            max_speed = float(c.max_speed)
        cc = CodeConstraints(max_speed=max_speed, no_left_turns=c.no_left_turns, no_right_turns=c.no_right_turns)
        if not cc.active:
            return None
        # Checked here on the CPU motion table so "nothing left to choose" is the client's error,
        # not a failure inside the worker.
        m = self.motion
        if not bool(cc.allows(m.pose_speed, m.pose_yaw_rate).any()):
            raise WireError(field, "these constraints forbid every pose code: relax max_speed or the turn limits")
        if not bool(cc.allows(m.action_speed, m.action_yaw_rate).any()):
            raise WireError(field, "these constraints forbid every action code: relax max_speed or the turn limits")
        return cc

    @staticmethod
    def _weights(o: hydra_pb2.PlanOptions, field: str) -> KPCWeights:
        w, kw = o.weights, {}
        for name in ("img", "prior", "ent", "vq", "gamma"):
            if o.HasField("weights") and w.HasField(name):
                kw[name] = float(getattr(w, name))
        if o.HasField("weights") and w.HasField("raw_units"):
            kw["normalize"] = not w.raw_units
        try:
            return KPCWeights(**kw)
        except ValueError as e:
            raise WireError(field, str(e)) from None

    def _overrides(self, entry: PlannerEntry, c: dict, options: hydra_pb2.PlanOptions, field: str,
                   omega: float | None = None) -> dict:
        """The registry overrides for the options that apply to ``entry``, in the table's order;
        the weights are parsed (so checked) only where they apply."""
        out = {}
        for k in entry.options:
            if k == "weights":
                out[k] = self._weights(options, f"{field}.weights")
            else:
                out[k] = omega if k == "omega" else c[k]
        return out

    def _build(self, name: str, field: str, **overrides) -> Planner:
        try:
            return build_planner(name, self.model, self.motion, **overrides)
        except ValueError as e:  # the planner configs name their own field (e.g. "dlp.horizon=...")
            raise WireError(field, str(e)) from None

    # --- public ----------------------------------------------------------------------------
    def for_plan(self, options: hydra_pb2.PlanOptions, field: str = "options") -> PlannerChoice:
        """Plan RPC: the table's planner for ``options.planner`` (UNSPECIFIED = PLANNER_DLP)."""
        entry = from_enum(GOAL, check_enum(f"{field}.planner", options.planner, hydra_pb2.PlannerKind))
        c = self._common(options, field)
        return self._choice(entry.name, field, c, self._overrides(entry, c, options, field))

    def _choice(self, name: str, field: str, c: dict, args: dict) -> PlannerChoice:
        return PlannerChoice(self._build(name, field, **args), c["constraints"], c["generator"], c["budget_s"],
                             name=name, overrides=args, seed=c["seed"])

    def for_follow(self, mode: int, omega: float, options: hydra_pb2.PlanOptions, *, mode_field: str = "mode",
                   omega_field: str = "omega", field: str = "options") -> PlannerChoice:
        """FollowPath: the table's follow mode for ``mode`` (UNSPECIFIED = FOLLOW_MODE_SAMPLING);
        ``omega`` 0 = the server default 1.0, > 1 allowed."""
        entry = from_enum(FOLLOW, check_enum(mode_field, mode, hydra_pb2.FollowMode))
        if omega != 0 and not (math.isfinite(omega) and 0 < omega <= MAX_OMEGA):
            raise WireError(omega_field, f"expected a guidance scale in (0, {MAX_OMEGA:g}] (0 = default 1.0), "
                                         f"got {omega}")
        c = self._common(options, field)
        args = self._overrides(entry, c, options, field, omega=float(omega) if omega else None)
        return self._choice(entry.name, field, c, args)
