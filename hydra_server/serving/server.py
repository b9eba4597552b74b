"""The gRPC server around one model: HydraPlanner, grpc.health.v1, reflection, metrics.

    server = HydraServer(model, port=0)
    port = await server.start()      # binds, warms up, then health SERVING
    ...
    await server.stop(grace=5.0)     # health NOT_SERVING, drain in-flight calls, stop the worker

or ``server, port = await create_server(model, ...)``.

Health (service names ``""`` and ``"hydra.v1.HydraPlanner"``): NOT_SERVING from bind until the
warm-up plan has run, SERVING after, NOT_SERVING again as soon as draining begins (before the
listener closes, so a load balancer that watches health stops sending new calls first).
"""

from __future__ import annotations

import logging
import time

import grpc
from grpc_health.v1 import health_pb2, health_pb2_grpc
from grpc_health.v1.health import aio as health_aio

from google.protobuf import message_factory

from hydra_client._proto import hydra_pb2

from .auth import TokenAuthInterceptor, TokenTable
from .limits import ServingLimits
from .metrics import ServerMetrics
from .service import HydraPlannerService, Undecodable
from .worker import ModelWorker

__all__ = ["HydraServer", "create_server", "SERVICE_NAME"]

log = logging.getLogger(__name__)

SERVICE_NAME = hydra_pb2.DESCRIPTOR.services_by_name["HydraPlanner"].full_name  # "hydra.v1.HydraPlanner"
_HEALTH_NAMES = ("", SERVICE_NAME)


def _safe_deserializer(cls):
    """``cls.FromString`` that returns :class:`Undecodable` instead of raising: gRPC answers a
    deserializer's exception with UNKNOWN before any handler runs; the servicer turns this into
    INVALID_ARGUMENT naming the message type."""
    name = cls.DESCRIPTOR.full_name

    def deserialize(data: bytes):
        try:
            return cls.FromString(data)
        except Exception:  # noqa: BLE001 -- DecodeError, or invalid UTF-8 in a string field
            return Undecodable(name)
    return deserialize


def add_planner_service(servicer: HydraPlannerService, server) -> None:
    """Register ``hydra.v1.HydraPlanner`` like the generated ``add_HydraPlannerServicer_to_server``,
    from the same descriptor, but with request deserializers that never raise."""
    service = hydra_pb2.DESCRIPTOR.services_by_name["HydraPlanner"]
    handlers = {}
    for method in service.methods:
        request_cls = message_factory.GetMessageClass(method.input_type)
        response_cls = message_factory.GetMessageClass(method.output_type)
        make = {(False, False): grpc.unary_unary_rpc_method_handler,
                (False, True): grpc.unary_stream_rpc_method_handler,
                (True, False): grpc.stream_unary_rpc_method_handler,
                (True, True): grpc.stream_stream_rpc_method_handler}[(method.client_streaming, method.server_streaming)]
        handlers[method.name] = make(getattr(servicer, method.name),
                                     request_deserializer=_safe_deserializer(request_cls),
                                     response_serializer=response_cls.SerializeToString)
    server.add_generic_rpc_handlers((grpc.method_handlers_generic_handler(service.full_name, handlers),))
    server.add_registered_method_handlers(service.full_name, handlers)


class HydraServer:
    """One grpc.aio server holding one model on one device.

    Args:
        model: a HydraModel (put in eval mode here) on its device.
        host, port: where to listen (port 0 = any free port; :meth:`start` returns the bound one).
        max_queue: requests allowed to wait for the model worker (RESOURCE_EXHAUSTED past it).
        max_message_mb: largest request/reply message in MiB (RESOURCE_EXHAUSTED past it).
        latency_budget_ms: a plan slower than this counts in ``hydra_latency_budget_violations_total``.
        reflection: serve grpc.reflection (lets grpcurl and friends discover the API).
        metrics_port: serve Prometheus /metrics here (0 = any free port, None = off);
            ``metrics_host`` defaults to ``host``.
        trained, checkpoint_metadata, device: reported by GetModelInfo (device defaults to the model's).
        robot_ids: robot ids allowed as a metric label (others are labelled ``other``).
        credentials: ``grpc.ServerCredentials`` (TLS or mutual TLS, see .auth.server_credentials);
            None = a plaintext port. The listen policy is the CLI's (.auth.check_listen_policy).
        tokens: per-robot bearer tokens (.auth.TokenTable); None = no authentication.
        limits: stream and Drive observation-rate limits (.limits.ServingLimits).
        precision: "auto", "fp32" or "bf16" for every model call (.precision).
        compile: torch.compile the intent decoder for the default request's shapes at warm-up
            (.compile; other shapes run eager). Off by default: on CPU it did not pay.
    """

    def __init__(self, model, *, host: str = "127.0.0.1", port: int = 0, max_queue: int = 8,
                 max_message_mb: float = 16, latency_budget_ms: float = 1000, reflection: bool = True,
                 metrics_port: int | None = None, metrics_host: str | None = None, trained: bool = True,
                 checkpoint_metadata: dict[str, str] | None = None, device: str | None = None,
                 robot_ids: tuple[str, ...] = (), credentials: grpc.ServerCredentials | None = None,
                 tokens: TokenTable | None = None, limits: ServingLimits | None = None,
                 precision: str = "fp32", compile: bool = False):
        if not max_message_mb > 0:
            raise ValueError(f"max_message_mb={max_message_mb!r} is invalid: expected > 0")
        if not latency_budget_ms > 0:
            raise ValueError(f"latency_budget_ms={latency_budget_ms!r} is invalid: expected > 0")
        self.model = model.eval()
        self.host, self.requested_port = host, port
        self.max_message_bytes = int(max_message_mb * 1024 * 1024)
        self.reflection = reflection
        self.metrics_port_requested = metrics_port
        self.metrics_host = metrics_host if metrics_host is not None else host
        self.metrics = ServerMetrics(latency_budget_s=latency_budget_ms / 1000.0, robot_ids=robot_ids,
                                     queue_capacity=max_queue)
        self.worker = ModelWorker(max_queue, on_depth=self.metrics.queue_depth.set)
        self.service = HydraPlannerService(model, self.worker, self.metrics, trained=trained,
                                           checkpoint_metadata=checkpoint_metadata, device=device,
                                           tokens=tokens, limits=limits, precision=precision, compile=compile)
        self.credentials, self.tokens = credentials, tokens
        self.health = health_aio.HealthServicer()
        self.port: int | None = None
        self.metrics_port: int | None = None
        self._server: grpc.aio.Server | None = None
        self._stopped = False

    async def _set_health(self, status) -> None:
        for name in _HEALTH_NAMES:
            await self.health.set(name, status)

    async def start(self, *, warm_up: bool = True) -> int:
        """Bind and start serving (health NOT_SERVING), then warm up and flip to SERVING.
        ``warm_up=False`` leaves it NOT_SERVING until :meth:`warm_up` is awaited. Returns the port."""
        options = [("grpc.max_receive_message_length", self.max_message_bytes),
                   ("grpc.max_send_message_length", self.max_message_bytes),
                   # Robots ping every second to detect half-open links (hydra_client's channel
                   # options); gRPC's default policy would answer that with GOAWAY "too many pings".
                   ("grpc.http2.min_recv_ping_interval_without_data_ms", 500),
                   ("grpc.http2.max_ping_strikes", 0),
                   ("grpc.keepalive_permit_without_calls", 1)]
        interceptors = [TokenAuthInterceptor(self.tokens, on_denied=self.metrics.observe_auth_denied)] \
            if self.tokens is not None else []
        server = grpc.aio.server(options=options, interceptors=interceptors)
        add_planner_service(self.service, server)
        health_pb2_grpc.add_HealthServicer_to_server(self.health, server)
        await self._set_health(health_pb2.HealthCheckResponse.NOT_SERVING)
        if self.reflection:
            from grpc_reflection.v1alpha import reflection
            reflection.enable_server_reflection(
                (SERVICE_NAME, health_pb2.DESCRIPTOR.services_by_name["Health"].full_name, reflection.SERVICE_NAME),
                server)
        address = f"{self.host}:{self.requested_port}"
        try:
            port = (server.add_secure_port(address, self.credentials) if self.credentials is not None
                    else server.add_insecure_port(address))
        except RuntimeError as e:
            raise OSError(f"cannot listen on {address}: {e}") from None
        if port == 0:
            raise OSError(f"cannot listen on {address}")
        await server.start()
        self._server, self.port = server, port
        if self.metrics_port_requested is not None:
            self.metrics_port = self.metrics.start_http(self.metrics_port_requested, self.metrics_host)
        log.info("listening on %s:%d (%s%s)%s", self.host, port, "TLS" if self.credentials is not None else "plaintext",
                 f", {len(self.tokens)} robot tokens" if self.tokens is not None else "",
                 f", metrics on http://{self.metrics_host}:{self.metrics_port}/metrics" if self.metrics_port else "")
        if warm_up:
            try:
                await self.warm_up()
            except BaseException:
                await self.stop(grace=0)
                raise
        return port

    async def warm_up(self) -> None:
        """Run one tiny plan through the worker, then report SERVING."""
        seconds = await self.service.warm_up()
        log.info("warm-up plan took %.0f ms; serving", seconds * 1e3)
        await self._set_health(health_pb2.HealthCheckResponse.SERVING)

    async def begin_drain(self) -> None:
        """Health NOT_SERVING, new calls UNAVAILABLE, Drive sessions end after their current plan;
        unary calls and Imagine streams in flight continue."""
        self.service.begin_drain()
        await self._set_health(health_pb2.HealthCheckResponse.NOT_SERVING)

    async def stop(self, grace: float | None = 5.0) -> None:
        """Drain: :meth:`begin_drain`, wait up to ``grace`` seconds for calls in flight (then
        cancel them), stop the model worker and the metrics endpoint. Idempotent."""
        if self._stopped:
            return
        self._stopped = True
        t0 = time.perf_counter()
        await self.begin_drain()
        if self._server is not None:
            await self._server.stop(grace)
        await self.worker.stop(timeout=max(1.0, grace or 0.0), drain=False)
        self.service.close()
        self.metrics.stop_http()
        log.info("stopped after %.1f s of draining", time.perf_counter() - t0)

    async def wait_for_termination(self) -> None:
        if self._server is not None:
            await self._server.wait_for_termination()


async def create_server(model, *, host: str = "127.0.0.1", port: int = 0, max_queue: int = 8,
                        max_message_mb: float = 16, latency_budget_ms: float = 1000, reflection: bool = True,
                        metrics_port: int | None = None, trained: bool = True,
                        checkpoint_metadata: dict[str, str] | None = None, device: str | None = None,
                        warm_up: bool = True, robot_ids: tuple[str, ...] = (),
                        metrics_host: str | None = None, credentials: grpc.ServerCredentials | None = None,
                        tokens: TokenTable | None = None, limits: ServingLimits | None = None,
                        precision: str = "fp32", compile: bool = False) -> tuple[HydraServer, int]:
    """Build, start and (unless ``warm_up=False``) warm up a :class:`HydraServer`; returns it and its port."""
    server = HydraServer(model, host=host, port=port, max_queue=max_queue, max_message_mb=max_message_mb,
                         latency_budget_ms=latency_budget_ms, reflection=reflection, metrics_port=metrics_port,
                         trained=trained, checkpoint_metadata=checkpoint_metadata, device=device,
                         robot_ids=robot_ids, metrics_host=metrics_host, credentials=credentials,
                         tokens=tokens, limits=limits, precision=precision, compile=compile)
    port = await server.start(warm_up=warm_up)
    return server, port
