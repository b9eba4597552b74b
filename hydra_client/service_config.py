"""The gRPC service config a HydraClient's channel starts with: round_robin over every address the
target resolves to, client-side health checking, and retries of the idempotent unary calls.

gRPC's C core does the balancing, health watching and retrying; this only writes its JSON. What a
robot sees when a server drains or dies: docs/client.md §6.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass

from hydra_client._proto import hydra_pb2 as pb

__all__ = ["HEALTH_SERVICE", "RETRIED_METHODS", "ServiceConfig"]

_SERVICE = pb.DESCRIPTOR.services_by_name["HydraPlanner"].full_name  # "hydra.v1.HydraPlanner"
# The name hydra-server reports grpc.health.v1 status under (SERVING after warm-up, NOT_SERVING
# while draining); its Kubernetes readiness probe checks the same one.
HEALTH_SERVICE = _SERVICE
# Reads that change nothing on the server, so another server may answer a failed attempt. Not
# Imagine (a stream the caller may already be consuming) nor Drive (a session: DriveSession
# reopens it itself, with the context it needs).
RETRIED_METHODS = ("Plan", "FollowPath", "GetModelInfo")
_POLICIES = ("round_robin", "pick_first")
_MAX_ATTEMPTS = 5  # gRPC caps maxAttempts at 5


def _seconds(value: float) -> str:
    return f"{value:.9f}s"  # protobuf JSON Duration: at most nine fractional digits


@dataclass(frozen=True)
class ServiceConfig:
    """What :data:`hydra_client.DEFAULT_CHANNEL_OPTIONS` puts in ``grpc.service_config``; pass
    ``("grpc.service_config", ServiceConfig(...).json())`` in ``HydraClient(options=...)`` to change it."""

    # round_robin: a connection to every resolved address, calls rotated over the healthy ones.
    # pick_first puts all of a client's calls on one server and does no health checking.
    policy: str = "round_robin"
    # Watch each server's grpc.health.v1 status: one reporting NOT_SERVING (warming up, draining)
    # gets no new calls. A server without the health service counts as healthy.
    health_check: bool = True
    # Attempts per retried call, the first included (1 = no retries): a second attempt is enough
    # to step past one dead or draining server; all of them share the call's deadline.
    max_attempts: int = 3
    # The n-th retry waits uniform(0, min(initial * 2^(n-1), max)): short, since it goes to
    # another server, which is not the one that just failed.
    initial_backoff_s: float = 0.05
    max_backoff_s: float = 0.5

    def __post_init__(self):
        if self.policy not in _POLICIES:
            raise ValueError(f"policy={self.policy!r} is invalid: expected one of {_POLICIES}")
        if not isinstance(self.health_check, bool):
            raise ValueError(f"health_check={self.health_check!r} is invalid: expected True or False")  # noqa: TRY004
        v = self.max_attempts
        if not (isinstance(v, int) and not isinstance(v, bool) and 1 <= v <= _MAX_ATTEMPTS):
            raise ValueError(f"max_attempts={v!r} is invalid: expected an integer in 1..{_MAX_ATTEMPTS} "
                             "(1 = no retries; gRPC caps it at 5)")
        for name in ("initial_backoff_s", "max_backoff_s"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name}={v!r} is invalid: expected finite seconds > 0")
        if self.max_backoff_s < self.initial_backoff_s:
            raise ValueError(f"max_backoff_s={self.max_backoff_s!r} is invalid: expected >= initial_backoff_s "
                             f"({self.initial_backoff_s!r})")

    def to_dict(self) -> dict:
        """The service config as gRPC reads it (doc/service_config.md of gRPC)."""
        config: dict = {"loadBalancingConfig": [{self.policy: {}}]}
        if self.health_check:
            config["healthCheckConfig"] = {"serviceName": HEALTH_SERVICE}
        if self.max_attempts > 1:
            config["methodConfig"] = [{
                "name": [{"service": _SERVICE, "method": m} for m in RETRIED_METHODS],
                "retryPolicy": {"maxAttempts": self.max_attempts,
                                "initialBackoff": _seconds(self.initial_backoff_s),
                                "maxBackoff": _seconds(self.max_backoff_s),
                                "backoffMultiplier": 2,
                                # Only UNAVAILABLE: no server answered (dead, draining, unreachable).
                                # Retrying DEADLINE_EXCEEDED or RESOURCE_EXHAUSTED would pile more
                                # work on a fleet that is already slow or full.
                                "retryableStatusCodes": ["UNAVAILABLE"]},
            }]
        return config

    def json(self) -> str:
        return json.dumps(self.to_dict(), separators=(",", ":"), sort_keys=True)
