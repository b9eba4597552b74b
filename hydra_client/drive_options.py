"""The settings of a Drive session (:class:`hydra_client.DriveSession`), grouped and validated.

:meth:`hydra_client.HydraClient.drive` takes them as these dataclasses or as the flat keywords
they group (``goal_xy=``, ``planner=``, ``backoff_initial=``, ``m=``, ``record="run.mcap"``,
``record_max_mb=``, ...): :func:`drive_settings` folds the keywords into their dataclass.
"""
from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, fields, replace
from typing import Any

from hydra_client import requests as rq
from hydra_client._proto import hydra_pb2 as pb
from hydra_client.blending import DEFAULT_M, DEFAULT_MAX_CHUNKS, ChunkBlender
from hydra_client.recording import record_path

__all__ = ["BlendOptions", "DriveOptions", "DriveTarget", "LinkOptions", "RecordOptions", "drive_settings"]


@dataclass(frozen=True)
class DriveTarget:
    """The session's first goal or reference path (later ones: ``set_goal`` / ``set_path``);
    neither: the session waits for one. Frames default to odometry (:mod:`hydra_client.session`
    says why)."""

    goal_xy: Sequence[float] | None = None  # (x, y[, yaw]) metres/radians in goal_frame
    goal_image: Any = None                  # the goal view: uint8 RGB (H, W, 3) or JPEG/PNG bytes
    goal_visible: bool = False              # the goal is in view: only then does the image cost apply
    goal_frame: str = "odom"                # "odom" or "robot"
    path: Any = None                        # (N, 2) metres, nearest first: path following instead of a goal
    path_frame: str = "odom"                # as goal_frame
    mode: str = "sampling"                  # path following by "sampling" (prior candidates) or "cfg" (guidance)
    omega: float | None = None              # cfg guidance scale (> 0); None = the server's default

    def __post_init__(self):
        if self.path is not None and (self.goal_xy is not None or self.goal_image is not None):
            raise ValueError("path: give either a goal (goal_xy/goal_image) or a path, not both")
        self.request()  # the request builders check every field, naming it

    def request(self) -> pb.DriveRequest | None:
        """The DriveRequest that sets this target; None when there is none."""
        if self.goal_xy is not None or self.goal_image is not None:
            return pb.DriveRequest(goal=rq.goal_proto(self.goal_xy, self.goal_image, self.goal_visible,
                                                      self.goal_frame))
        if self.path is not None:
            return pb.DriveRequest(path=rq.path_update(self.path, self.path_frame, self.mode, self.omega))
        return None


@dataclass(frozen=True)
class DriveOptions:
    """The PlanOptions of every plan of the session, sent once in its DriveConfig (see
    :func:`hydra_client.requests.options_proto`); None = the server's default."""

    planner: str = "dlp"                          # Discrete Latent Planning; the others: requests.PLANNERS
    iterations: int | None = None                 # N
    candidates: int | None = None                 # B
    horizon: int | None = None                    # steps planned, 1..H
    weights: Mapping[str, float] | None = None    # KPC weights: img, prior, ent, vq, gamma, raw_units
    constraints: Mapping[str, Any] | None = None  # max_speed, no_left_turns, no_right_turns
    budget_ms: float | None = None                # planner time budget per plan, ms
    seed: int | None = None                       # reproducible sampling; None/0 = unseeded
    omit_candidates: bool = True                  # a control loop needs no branch tree: less on the wire

    def __post_init__(self):
        self.proto()  # options_proto checks every field, naming it

    def proto(self) -> pb.PlanOptions:
        return rq.options_proto(self.planner, self.iterations, self.candidates, self.horizon, self.weights,
                                self.constraints, self.budget_ms, self.seed, self.omit_candidates)


@dataclass(frozen=True)
class LinkOptions:
    """How the session keeps its stream open: reconnect backoff, the context it replays, and when a
    silent stream counts as dead (see :mod:`hydra_client.session`)."""

    backoff_initial: float = 0.1  # first reconnect delay, s: a restarted server is back at once
    backoff_max: float = 2.0      # the delay doubles up to this, s: a dead server is not hammered
    replay: int = 8               # observations re-sent after a reconnect: the model's context K = 8
    # Seconds of server silence while observations flow before the stream is reopened (a half-open
    # TCP link never reports its loss); None = never.
    stall_timeout: float | None = 5.0

    def __post_init__(self):
        if not (self.backoff_initial > 0 and self.backoff_max >= self.backoff_initial):
            raise ValueError(f"backoff_initial/backoff_max: need 0 < backoff_initial <= backoff_max, "
                             f"got {self.backoff_initial}, {self.backoff_max}")
        if int(self.replay) < 0:
            raise ValueError(f"replay: must be >= 0, got {self.replay}")
        if self.stall_timeout is not None and not self.stall_timeout > 0:
            raise ValueError(f"stall_timeout: must be > 0 seconds or None, got {self.stall_timeout}")


@dataclass(frozen=True)
class BlendOptions:
    """ACT temporal ensembling of the plans' action chunks (:class:`hydra_client.ChunkBlender`, which
    the pose-path tracker shares)."""

    m: float = DEFAULT_M                  # weight exponent; negative favours newer chunks (blending.py)
    max_chunks: int = DEFAULT_MAX_CHUNKS  # chunks kept: bounds the per-tick cost

    def __post_init__(self):
        ChunkBlender(self.m, self.max_chunks)  # its checks, naming the field


@dataclass(frozen=True)
class RecordOptions:
    """An MCAP recording of the session (:mod:`hydra_client.recording`, the ``[record]`` extra).

    Errors name the fields by their :meth:`HydraClient.drive` keywords: ``record``,
    ``record_max_mb``, ``record_max_files``, ``record_queue``.
    """

    path: Any = None       # a new .mcap file (str or os.PathLike); None = no recording
    max_mb: float = 256.0  # rotate to NAME-1.mcap, NAME-2.mcap, ... past this size
    max_files: int = 8     # files kept, the oldest deleted: the disk used stays bounded
    queue: int = 256       # records waiting for the writer; more are dropped, never blocking the robot

    def __post_init__(self):
        if self.path is not None:
            record_path(self.path)  # type and suffix, and that the file is new (checked again at the start)
        for name in ("max_mb", "max_files", "queue"):
            val = getattr(self, name)
            if isinstance(val, bool) or not isinstance(val, (int, float)) or not (math.isfinite(val) and val > 0):
                raise ValueError(f"record_{name}: must be a number > 0, got {val!r}")


_GROUPS = {"target": DriveTarget, "options": DriveOptions, "link": LinkOptions, "blend": BlendOptions}
_RECORD_KEYWORDS = {"record_max_mb": "max_mb", "record_max_files": "max_files", "record_queue": "queue"}


def drive_settings(kwargs: Mapping[str, Any]) -> dict:
    """:class:`DriveSession` keyword arguments from :meth:`HydraClient.drive`'s.

    Each flat keyword goes into its group's dataclass, over the one given for that group
    (``drive(options=DriveOptions(planner="cem"), seed=7)`` plans with CEM and seed 7);
    ``record`` may be a path or a :class:`RecordOptions`. Other keywords pass through as given.
    """
    out = dict(kwargs)
    for group, cls in _GROUPS.items():
        flat = {f.name: out.pop(f.name) for f in fields(cls) if f.name in out}
        if flat:
            out[group] = replace(or_default(out.get(group), cls, group), **flat)
    flat = {field: out.pop(key) for key, field in _RECORD_KEYWORDS.items() if key in out}
    record = out.get("record")
    if record is not None and not isinstance(record, RecordOptions):
        out["record"] = RecordOptions(record, **flat)
    elif flat:
        out["record"] = RecordOptions(**flat) if record is None else replace(record, **flat)
    return out


def or_default(value: Any, cls: type, name: str) -> Any:
    """``value`` when it is a ``cls``, ``cls()`` for None; ValueError naming ``name`` otherwise."""
    if value is None:
        return cls()
    if not isinstance(value, cls):
        raise ValueError(f"{name}: expected a {cls.__name__} or None, got {type(value).__name__}")
    return value
