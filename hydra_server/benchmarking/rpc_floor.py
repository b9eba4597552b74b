"""What any unary call costs on this host before hydra-server does any work: the floors under
hydra-bench's gRPC overhead.

:func:`bare_grpc_floor` times an empty health ``Check`` on a plain ``grpc.aio`` server (no
interceptors, no service of ours) on its own event-loop thread, the set-up hydra-server runs on;
:func:`tcp_floor` a one-byte echo over a loopback TCP socket between two threads. Each is timed
back to back and after sitting idle (threads parked): the difference between the two is the
host's wake-up cost per thread hand-off, and the bare server's after-idle time is what a call
costs however thin the server's own part is.
"""

from __future__ import annotations

import asyncio
import socket
import threading
import time

from ..timing import percentile

__all__ = ["bare_grpc_floor", "tcp_floor"]


def _times(call, gap_s: float, back_to_back: int, after_idle: int, warmup: int = 20) -> dict:
    """Median ms of ``call()`` back to back and after sleeping ``gap_s`` before each."""
    for _ in range(warmup):
        call()
    b2b, idle = [], []
    for out, n, gap in ((b2b, back_to_back, 0.0), (idle, after_idle, gap_s)):
        for _ in range(n):
            if gap:
                time.sleep(gap)
            t0 = time.perf_counter()
            call()
            out.append((time.perf_counter() - t0) * 1e3)
    return {"back_to_back_ms_p50": percentile(b2b, 50), "after_idle_ms_p50": percentile(idle, 50),
            "gap_s": gap_s, "after_idle_n": after_idle}


def bare_grpc_floor(gap_s: float = 0.5, back_to_back: int = 50, after_idle: int = 5) -> dict:
    """An empty health Check on a plain grpc.aio server in this process (see the module docstring)."""
    import grpc
    from grpc_health.v1 import health_pb2, health_pb2_grpc
    from grpc_health.v1.health import aio as health_aio

    loop = asyncio.new_event_loop()
    started: dict = {}
    ready = threading.Event()

    async def start():
        server = grpc.aio.server()
        health_pb2_grpc.add_HealthServicer_to_server(health_aio.HealthServicer(), server)
        started["port"] = server.add_insecure_port("127.0.0.1:0")
        await server.start()
        started["server"] = server
        ready.set()

    def serve():
        asyncio.set_event_loop(loop)
        loop.run_until_complete(start())
        loop.run_forever()

    thread = threading.Thread(target=serve, name="bare-grpc-floor", daemon=True)
    thread.start()
    if not ready.wait(30):
        raise RuntimeError("the bare gRPC server did not start within 30 s")
    try:
        with grpc.insecure_channel(f"127.0.0.1:{started['port']}") as channel:
            check = health_pb2_grpc.HealthStub(channel).Check
            request = health_pb2.HealthCheckRequest()
            return _times(lambda: check(request, timeout=10), gap_s, back_to_back, after_idle)
    finally:
        asyncio.run_coroutine_threadsafe(started["server"].stop(None), loop).result(10)
        loop.call_soon_threadsafe(loop.stop)
        thread.join(10)
        loop.close()


def tcp_floor(gap_s: float = 0.5, back_to_back: int = 200, after_idle: int = 5) -> dict:
    """A one-byte echo between two threads over a loopback TCP connection (TCP_NODELAY)."""
    listener = socket.create_server(("127.0.0.1", 0))
    port = listener.getsockname()[1]

    def echo():
        conn, _ = listener.accept()
        with conn:
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            while data := conn.recv(16):
                conn.sendall(data)

    thread = threading.Thread(target=echo, name="tcp-floor-echo", daemon=True)
    thread.start()
    try:
        with socket.create_connection(("127.0.0.1", port), timeout=10) as client:
            client.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)

            def ping():
                client.sendall(b"x")
                if client.recv(16) != b"x":
                    raise RuntimeError("the loopback echo answered something else")

            return _times(ping, gap_s, back_to_back, after_idle)
    finally:
        listener.close()
        thread.join(10)
