"""Everything one server is told: where it listens, what it serves, its limits and security.

``hydra-server`` builds one :class:`ServerConfig` from its flags before the model loads, so a bad
option fails fast; the server and the servicer read it as given. Validated once, here.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from typing import Any, Mapping

from ..planning.frame_cache import FrameCacheConfig
from .limits import ServingLimits
from .metrics import validate_robot_ids

__all__ = ["ServerConfig"]


@dataclass(frozen=True)
class ServerConfig:
    host: str = "127.0.0.1"
    port: int = 0  # 0 = any free port
    # Requests allowed to wait for the model worker (RESOURCE_EXHAUSTED past it).
    max_queue: int = 8
    # Largest request/reply message in MiB (RESOURCE_EXHAUSTED past it).
    max_message_mb: float = 16
    # A plan slower than this counts in hydra_latency_budget_violations_total.
    latency_budget_ms: float = 1000
    # grpc.reflection lets grpcurl and friends discover the API.
    reflection: bool = True
    metrics_port: int | None = None  # Prometheus /metrics (0 = any free port, None = off)
    metrics_host: str | None = None  # None = host
    # Robot ids allowed as the 'robot' metric label (others are labelled 'other').
    robot_ids: tuple[str, ...] = ()
    # grpc.ServerCredentials (TLS or mutual TLS, see .auth); None = a plaintext port.
    credentials: Any = None
    tokens: Any = None  # .auth.TokenTable of per-robot bearer tokens; None = no authentication
    limits: ServingLimits = field(default_factory=ServingLimits)
    # "auto", "fp32" or "bf16" for every model call (checked when resolved on the device, model.precision).
    precision: str = "fp32"
    # torch.compile the intent decoder for the default request's shapes at warm-up (.compile).
    compile: bool = False
    # Reported by GetModelInfo; device None = the model's.
    trained: bool = True
    checkpoint_metadata: Mapping[str, str] = field(default_factory=dict)
    device: str | None = None
    # --record: every plan written to MCAP files here (None = off), rotated at record_max_mb,
    # at most record_max_files kept (.recording.recorder).
    record_dir: str | os.PathLike | None = None
    record_max_mb: float = 256
    record_max_files: int = 8
    # --foxglove-port: the recorder's channels served live over Foxglove's WebSocket protocol
    # (0 = any free port, None = off). It has no authentication: loopback unless told otherwise.
    foxglove_port: int | None = None
    foxglove_host: str = "127.0.0.1"
    # Cross-robot batching (.worker, planning.batching): up to this many queued DLP plans share
    # each model pass; 1 = off. Off by default: it can pay only where one pass leaves the device
    # idle (expected on a GPU, unmeasured), and did not on a 2-core CPU (benchmarks/results/fleet.md).
    batch_max_robots: int = 1
    # How long the worker holds a batch open for more robots after the first, in ms: a bound on
    # the latency batching adds (0 = only plans already queued join).
    batch_window_ms: float = 2.0
    # Latents of each robot's recent frames (planning.frame_cache, .frame_caches): a Drive window
    # then VAE-encodes only its new frame. Exact, so on by default; max_frames=0 turns it off.
    frame_cache: FrameCacheConfig = field(default_factory=FrameCacheConfig)

    def __post_init__(self):
        if not (isinstance(self.max_queue, int) and not isinstance(self.max_queue, bool) and self.max_queue >= 1):
            raise ValueError(f"max_queue={self.max_queue!r} is invalid: expected an integer >= 1")
        for name in ("max_message_mb", "latency_budget_ms"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name}={v!r} is invalid: expected > 0")
        if self.record_dir is not None and not (isinstance(self.record_dir, (str, os.PathLike))
                                                and str(self.record_dir)):
            raise ValueError(f"record_dir={self.record_dir!r} is invalid: expected a directory path or None")
        v = self.record_max_mb
        if not (isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and v > 0):
            raise ValueError(f"record_max_mb={v!r} is invalid: expected > 0")
        v = self.record_max_files
        if not (isinstance(v, int) and not isinstance(v, bool) and v >= 1):
            raise ValueError(f"record_max_files={v!r} is invalid: expected an integer >= 1")
        if not (isinstance(self.foxglove_host, str) and self.foxglove_host):
            raise ValueError(f"foxglove_host={self.foxglove_host!r} is invalid: expected a listen address")
        for name in ("port", "metrics_port", "foxglove_port"):
            v = getattr(self, name)
            if v is not None and not (isinstance(v, int) and not isinstance(v, bool) and 0 <= v <= 65535):
                raise ValueError(f"{name}={v!r} is invalid: expected a port in 0..65535")
        v = self.batch_max_robots
        if not (isinstance(v, int) and not isinstance(v, bool) and 1 <= v <= 64):
            raise ValueError(f"batch_max_robots={v!r} is invalid: expected an integer in 1..64 (1 = no batching)")
        v = self.batch_window_ms
        if not (isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and 0 <= v <= 1000):
            raise ValueError(f"batch_window_ms={v!r} is invalid: expected milliseconds in 0..1000")
        if self.limits is None:  # None = the defaults, as for every other optional field
            object.__setattr__(self, "limits", ServingLimits())
        if not isinstance(self.limits, ServingLimits):
            raise ValueError(f"limits={self.limits!r} is invalid: expected a ServingLimits")
        if self.frame_cache is None:
            object.__setattr__(self, "frame_cache", FrameCacheConfig())
        if not isinstance(self.frame_cache, FrameCacheConfig):
            raise ValueError(f"frame_cache={self.frame_cache!r} is invalid: expected a FrameCacheConfig")
        object.__setattr__(self, "robot_ids", validate_robot_ids(self.robot_ids))
        object.__setattr__(self, "checkpoint_metadata", dict(self.checkpoint_metadata or {}))

    @property
    def max_message_bytes(self) -> int:
        return int(self.max_message_mb * 1024 * 1024)

    @property
    def metrics_listen_host(self) -> str:
        return self.metrics_host if self.metrics_host is not None else self.host
