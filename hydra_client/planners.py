"""The planners and path-following modes a ``hydra-server`` runs, by name: the one table the
client, the server (its registry, request parsing and GetModelInfo) and the simulator derive their
lists from.

A ``goal`` entry is a planner for Plan and Drive goals (``PlanOptions.planner``); a ``follow``
entry a mode for FollowPath and Drive paths (``FollowMode``). ``options`` are the request options
that apply to it; the server ignores the others.
"""
from __future__ import annotations

from dataclasses import dataclass

from hydra_client._proto import hydra_pb2 as pb

__all__ = [
    "DEFAULTS",
    "FOLLOW",
    "FOLLOW_MODES",
    "GOAL",
    "KINDS",
    "OPTIONS",
    "PLANNERS",
    "TABLE",
    "PlannerEntry",
    "entry",
    "enums",
    "from_enum",
    "names",
]

GOAL, FOLLOW = "goal", "follow"
KINDS = (GOAL, FOLLOW)
# Every request option a planner may take: N, B, steps, the KPC weights, the guidance scale.
OPTIONS = ("iterations", "candidates", "horizon", "weights", "omega")
_ENUMS = {GOAL: pb.PlannerKind, FOLLOW: pb.FollowMode}


@dataclass(frozen=True)
class PlannerEntry:
    name: str  # the wire-independent name: registry, CLI flags, GetModelInfo, recordings
    enum: int  # its PlannerKind (goal) or FollowMode (follow) value
    kind: str  # GOAL or FOLLOW
    options: tuple[str, ...]  # the request options that apply, in OPTIONS order

    def __post_init__(self) -> None:
        if not (self.name and self.name == self.name.lower()):
            raise ValueError(f"name={self.name!r} is invalid: expected a non-empty lower-case name")
        if self.kind not in KINDS:
            raise ValueError(f"{self.name}.kind={self.kind!r} is invalid: expected one of {', '.join(KINDS)}")
        if self.enum == 0 or self.enum not in _ENUMS[self.kind].values():
            raise ValueError(f"{self.name}.enum={self.enum!r} is invalid: expected a non-zero "
                             f"{_ENUMS[self.kind].DESCRIPTOR.name} value")
        if self.options != tuple(o for o in OPTIONS if o in self.options):
            raise ValueError(f"{self.name}.options={self.options!r} is invalid: expected some of {OPTIONS}, "
                             "each once, in that order")


TABLE = (
    # Discrete Latent Planning with the KPC: the only planner the weights (Eq. kpc) apply to.
    PlannerEntry("dlp", pb.PLANNER_DLP, GOAL, ("iterations", "candidates", "horizon", "weights")),
    # The baselines, measured as published: their costs have no KPC weights.
    PlannerEntry("cem", pb.PLANNER_CEM, GOAL, ("iterations", "candidates", "horizon")),
    PlannerEntry("mppi", pb.PLANNER_MPPI, GOAL, ("iterations", "candidates", "horizon")),
    # Path following is one pass (no iterations) scored on the path, not the KPC (no weights).
    PlannerEntry("cfg", pb.FOLLOW_MODE_CFG, FOLLOW, ("candidates", "horizon", "omega")),
    PlannerEntry("sampling", pb.FOLLOW_MODE_SAMPLING, FOLLOW, ("candidates", "horizon", "omega")),
)
# What an UNSPECIFIED (0) enum asks for, as hydra.proto says.
DEFAULTS = {GOAL: "dlp", FOLLOW: "sampling"}
_BY_NAME = {e.name: e for e in TABLE}
_BY_ENUM = {(e.kind, e.enum): e for e in TABLE}


def names(kind: str) -> tuple[str, ...]:
    """The names of ``kind``'s entries, in table order (the proto enums' order)."""
    return tuple(e.name for e in TABLE if e.kind == kind)


def enums(kind: str) -> dict[str, int]:
    """Name -> enum value of ``kind``'s entries."""
    return {e.name: e.enum for e in TABLE if e.kind == kind}


PLANNERS = names(GOAL)
FOLLOW_MODES = names(FOLLOW)


def entry(name: str) -> PlannerEntry:
    """The entry called ``name``; ValueError if there is none."""
    if name not in _BY_NAME:
        raise ValueError(f"planner={name!r} is unknown: expected one of {', '.join(_BY_NAME)}")
    return _BY_NAME[name]


def from_enum(kind: str, value: int) -> PlannerEntry:
    """The ``kind`` entry for enum ``value``; 0 (UNSPECIFIED) is :data:`DEFAULTS`' entry."""
    if kind not in KINDS:
        raise ValueError(f"kind={kind!r} is invalid: expected one of {', '.join(KINDS)}")
    if value == 0:
        return _BY_NAME[DEFAULTS[kind]]
    if (kind, value) not in _BY_ENUM:
        raise ValueError(f"{kind} enum value {value!r} is unknown: expected one of "
                         f"{', '.join(str(v) for v in enums(kind).values())} or 0")
    return _BY_ENUM[(kind, value)]
