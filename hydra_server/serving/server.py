"""The gRPC server around one model: HydraPlanner, grpc.health.v1, reflection, metrics.

    server = HydraServer(model, ServerConfig(port=0))
    port = await server.start()      # binds, warms up, then health SERVING
    ...
    await server.stop(grace=5.0)     # health NOT_SERVING, drain in-flight calls, stop the worker

or ``server, port = await create_server(model, config)`` (or ``create_server(model, port=0, ...)``
with :class:`~.config.ServerConfig` fields).

Health (service names ``""`` and ``"hydra.v1.HydraPlanner"``): NOT_SERVING from bind until the
warm-up plan has run, SERVING after, NOT_SERVING again as soon as draining begins (before the
listener closes, so a load balancer that watches health stops sending new calls first).
"""

from __future__ import annotations

import asyncio
import dataclasses
import logging
import math
import time

import grpc
from grpc_health.v1 import health_pb2, health_pb2_grpc
from grpc_health.v1.health import aio as health_aio

from google.protobuf import message_factory

from hydra_client._proto import hydra_pb2

from .auth import TokenAuthInterceptor
from .config import ServerConfig
from .metrics import ServerMetrics
from .service import HydraPlannerService
from .status import Undecodable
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
        config: where to listen, limits, security and what GetModelInfo reports (.config).
    """

    def __init__(self, model, config: ServerConfig | None = None):
        self.config = config = config if config is not None else ServerConfig()
        self.model = model.eval()
        self.metrics = ServerMetrics(latency_budget_s=config.latency_budget_ms / 1000.0, robot_ids=config.robot_ids,
                                     queue_capacity=config.max_queue)
        self.worker = ModelWorker(config.max_queue, on_depth=self.metrics.queue_depth.set,
                                  batch_max=config.batch_max_robots, batch_window=config.batch_window_ms / 1e3,
                                  on_batch=self.metrics.observe_batch)
        self.recorder = None
        if config.record_dir is not None or config.foxglove_port is not None:
            from .recording.recorder import Recorder  # foxglove-sdk only when recording or live view

            self.recorder = Recorder(config.record_dir, max_mb=config.record_max_mb,
                                     max_files=config.record_max_files, on_drop=self.metrics.recording_dropped.inc,
                                     on_error=self.metrics.recording_errors.inc, live_port=config.foxglove_port,
                                     live_host=config.foxglove_host)
            if self.recorder.live_port is not None:
                log.info("live view (Foxglove WebSocket) on ws://%s:%d", config.foxglove_host, self.recorder.live_port)
        self.service = HydraPlannerService(model, self.worker, self.metrics, config, recorder=self.recorder)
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
        cfg = self.config
        options = [("grpc.max_receive_message_length", cfg.max_message_bytes),
                   ("grpc.max_send_message_length", cfg.max_message_bytes),
                   # Robots ping every second to detect half-open links (hydra_client's channel
                   # options); gRPC's default policy would answer that with GOAWAY "too many pings".
                   ("grpc.http2.min_recv_ping_interval_without_data_ms", 500),
                   ("grpc.http2.max_ping_strikes", 0),
                   ("grpc.keepalive_permit_without_calls", 1)]
        interceptors = [TokenAuthInterceptor(cfg.tokens, on_denied=self.metrics.observe_auth_denied)] \
            if cfg.tokens is not None else []
        server = grpc.aio.server(options=options, interceptors=interceptors)
        add_planner_service(self.service, server)
        health_pb2_grpc.add_HealthServicer_to_server(self.health, server)
        await self._set_health(health_pb2.HealthCheckResponse.NOT_SERVING)
        if cfg.reflection:
            from grpc_reflection.v1alpha import reflection
            reflection.enable_server_reflection(
                (SERVICE_NAME, health_pb2.DESCRIPTOR.services_by_name["Health"].full_name, reflection.SERVICE_NAME),
                server)
        address = f"{cfg.host}:{cfg.port}"
        try:
            port = (server.add_secure_port(address, cfg.credentials) if cfg.credentials is not None
                    else server.add_insecure_port(address))
        except RuntimeError as e:
            raise OSError(f"cannot listen on {address}: {e}") from None
        if port == 0:
            raise OSError(f"cannot listen on {address}")
        await server.start()
        self._server, self.port = server, port
        if cfg.metrics_port is not None:
            try:
                self.metrics_port = self.metrics.start_http(cfg.metrics_port, cfg.metrics_listen_host)
            except OSError as e:  # a bare "[Errno 98] Address already in use" says neither port nor what for
                await self.stop(grace=0)
                raise OSError(f"metrics port {cfg.metrics_port} on {cfg.metrics_listen_host}: "
                              f"{e.strerror or e}") from e
        log.info("listening on %s:%d (%s%s)%s", cfg.host, port, "TLS" if cfg.credentials is not None else "plaintext",
                 f", {len(cfg.tokens)} robot tokens" if cfg.tokens is not None else "",
                 f", metrics on http://{cfg.metrics_listen_host}:{self.metrics_port}/metrics" if self.metrics_port
                 else "")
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
        unary calls and Imagine streams in flight continue. Health first: a client watching it
        (hydra_client's default service config) stops picking this server for new calls as the
        status reaches it, and one that still sends gets UNAVAILABLE, which it retries elsewhere."""
        await self._set_health(health_pb2.HealthCheckResponse.NOT_SERVING)
        self.service.begin_drain()

    async def stop(self, grace: float | None = 5.0) -> None:
        """Drain: :meth:`begin_drain`, wait up to ``grace`` seconds for calls in flight (then
        cancel them), stop the model worker and the metrics endpoint. Idempotent."""
        if grace is not None and not (math.isfinite(grace) and grace >= 0):
            raise ValueError(f"grace={grace!r} is invalid: expected finite seconds >= 0 (or None)")
        if self._stopped:
            return
        self._stopped = True
        t0 = time.perf_counter()
        await self.begin_drain()
        if self._server is not None:
            await self._server.stop(grace)
        await self.worker.stop(timeout=max(1.0, grace or 0.0), drain=False)
        self.service.close()
        if self.recorder is not None:
            # Off the event loop: writing what is queued and closing the file may take a moment.
            await asyncio.get_running_loop().run_in_executor(None, self.recorder.close)
            log.info("recording: %d plans written, %d dropped%s", self.recorder.written, self.recorder.dropped,
                     f", stopped by {self.recorder.failed}" if self.recorder.failed else "")
        self.metrics.stop_http()
        log.info("stopped after %.1f s of draining", time.perf_counter() - t0)

    async def wait_for_termination(self) -> None:
        if self._server is not None:
            await self._server.wait_for_termination()


async def create_server(model, config: ServerConfig | None = None, *, warm_up: bool = True,
                        **fields) -> tuple[HydraServer, int]:
    """Build, start and (unless ``warm_up=False``) warm up a :class:`HydraServer`; returns it and its
    port. ``fields`` are :class:`~.config.ServerConfig` fields, over ``config`` when given."""
    if config is None:
        config = ServerConfig(**fields)
    elif fields:
        config = dataclasses.replace(config, **fields)
    server = HydraServer(model, config)
    port = await server.start(warm_up=warm_up)
    return server, port
