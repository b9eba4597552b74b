"""Optional robot-side Prometheus metrics (needs ``prometheus-client``: ``pip install
'hydra-nav[metrics]'``). The server's metrics say how long planning took on the workstation;
these say what the robot lived through: the round trip over its link, how old a plan was when
the robot first drove on it, and how often the deadman had to stop it.

Pass one :class:`ClientMetrics` to :class:`~hydra_client.HydraClient` (``metrics=``), which hands
it to its Drive sessions; give it to a :class:`~hydra_client.ChunkBlender` and
:class:`~hydra_client.Deadman` you drive yourself. The metric catalogue: deploy/README.md,
"Robot client".
"""
from __future__ import annotations

from typing import Any, Optional

__all__ = ["ClientMetrics"]

# 1 ms .. 5 s: loopback plans of a tiny model up to a slow link to a paper-size model.
RTT_BUCKETS = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 0.75, 1.0, 1.5, 2.5, 5.0)
# A 64^2 JPEG is a few kB, a raw 224^2 RGB frame 150 kB.
BYTES_BUCKETS = (256, 1024, 4096, 16384, 65536, 262144, 1048576, 4194304)


class ClientMetrics:
    """The robot-side metrics on ``registry`` (default: a fresh one); ``port`` (0 = any free
    port) also serves them over HTTP on ``host``."""

    def __init__(self, registry: Any = None, port: Optional[int] = None, host: str = "127.0.0.1"):
        try:
            from prometheus_client import CollectorRegistry, Counter, Histogram, start_http_server
        except ImportError as e:  # the client itself never needs it
            raise ImportError("ClientMetrics needs prometheus-client: pip install 'hydra-nav[metrics]'") from e
        self.registry = registry if registry is not None else CollectorRegistry()
        r = self.registry
        self.rtt = Histogram("hydra_client_rtt_seconds", "Round-trip time of a request", ("rpc",),
                             buckets=RTT_BUCKETS, registry=r)
        self.plan_age = Histogram("hydra_client_plan_age_seconds",
                                  "Plan age (now minus its observation stamp) when first executed",
                                  buckets=RTT_BUCKETS, registry=r)
        self.deadman_stops = Counter("hydra_client_deadman_stops", "Deadman stopping ramps started", ("reason",),
                                     registry=r)
        for reason in ("link", "stale"):
            self.deadman_stops.labels(reason=reason)
        self.reconnects = Counter("hydra_client_reconnects", "Drive streams reopened", registry=r)
        self.observation_bytes = Histogram("hydra_client_observation_bytes", "Serialized bytes per observation sent",
                                           buckets=BYTES_BUCKETS, registry=r)
        self.commands = Counter("hydra_client_commands", "Control commands issued", registry=r)
        self._http = None
        self.port: Optional[int] = None
        if port is not None:
            self._http, _ = start_http_server(port, addr=host, registry=r)
            self.port = int(self._http.server_port)

    def close(self) -> None:
        """Stop the HTTP endpoint, if one was started."""
        if self._http is not None:
            self._http.shutdown()
            self._http.server_close()
            self._http = None
