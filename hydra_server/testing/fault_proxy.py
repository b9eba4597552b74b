"""Link faults between a hydra client and a hydra-server on loopback, for the link-fault tests and
benchmarks/link_faults.py; both proxies run in background threads, controlled from the test's.

:class:`FaultProxy` is a TCP proxy with faults switchable at run time: ``delay`` (a latency on
every chunk, pipelined so it does not accumulate), ``drop`` (RST every open connection),
``stall`` / ``unstall`` (a half-open link: no FIN, no RST, the peers just wait) and ``refuse``
(reset new connections at once). TCP never reorders, so :class:`ReorderProxy` does it one level
up: a gRPC proxy for the Drive RPC only (raw bytes) that, while ``reorder`` is True, releases
responses pairwise swapped (1 0 3 2 ...); other RPCs are UNIMPLEMENTED through it. Each fault in
detail: docs/benchmarking.md §6.
"""
from __future__ import annotations

import asyncio
import contextlib
import socket
import struct
import threading
from concurrent import futures

import grpc

__all__ = ["DRIVE_METHOD", "FaultProxy", "ReorderProxy"]

DRIVE_METHOD = "/hydra.v1.HydraPlanner/Drive"
_CHUNK = 64 * 1024


def _reset(writer: asyncio.StreamWriter) -> None:
    """Close abruptly: SO_LINGER 0 makes the close send RST instead of FIN."""
    sock = writer.get_extra_info("socket")
    if sock is not None:
        with contextlib.suppress(OSError):
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
    writer.transport.abort()


class FaultProxy:
    """TCP proxy 127.0.0.1:``port`` -> ``upstream`` with runtime faults (see the module docstring).

    ``upstream`` is (host, port), looked up at every new connection, so the server behind it may be
    restarted on the same port. Use as a context manager or call :meth:`close`.
    """

    def __init__(self, upstream_port: int, upstream_host: str = "127.0.0.1"):
        self.upstream = (upstream_host, int(upstream_port))
        self._delay = 0.0
        self._refuse = False
        self._links: set = set()  # (client writer, upstream writer, tasks, flowing event) per open connection
        self.accepted = 0  # connections accepted (refused ones included)
        self.dropped = 0   # connections reset by drop()
        self._loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self._loop.run_forever, name="faultproxy", daemon=True)
        self._thread.start()
        self._stall_new = False
        self._server = self._call(asyncio.start_server(self._handle, "127.0.0.1", 0))
        self.port = self._server.sockets[0].getsockname()[1]

    def _call(self, coro, timeout: float = 10.0):
        return asyncio.run_coroutine_threadsafe(coro, self._loop).result(timeout)

    def _run(self, fn):
        """Run ``fn()`` on the proxy's loop and wait: a fault is in effect when its call returns."""
        async def _do():
            return fn()
        return self._call(_do())

    @property
    def address(self) -> str:
        return f"127.0.0.1:{self.port}"

    # --- faults (any thread) -------------------------------------------------------------------
    def delay(self, seconds: float) -> None:
        """Latency added to every chunk forwarded from now on (0 = none)."""
        self._delay = max(0.0, float(seconds))

    def stall(self, new_connections: bool = True) -> None:
        """Stop forwarding bytes on every open connection (they stay open). With
        ``new_connections`` (default) connections accepted from now on are stalled too (the whole
        link is frozen); without, only the existing ones are: a half-open TCP connection whose
        peer is gone while a fresh connection would work."""
        def _stall():
            self._stall_new = bool(new_connections)
            for link in self._links:
                link[3].clear()
        self._run(_stall)

    def unstall(self) -> None:
        def _unstall():
            self._stall_new = False
            for link in self._links:
                link[3].set()
        self._run(_unstall)

    def refuse(self, on: bool = True) -> None:
        """Reset new connections right after accepting them (while ``on``)."""
        self._refuse = bool(on)

    def drop(self) -> int:
        """Reset every open connection now; returns how many."""
        async def _drop():
            links, self._links = list(self._links), set()
            for cw, uw, tasks, _ in links:
                for t in tasks:
                    t.cancel()
                _reset(cw)
                _reset(uw)
            self.dropped += len(links)
            return len(links)
        return self._call(_drop())

    def heal(self) -> None:
        """Clear every fault (delay 0, flowing, accepting)."""
        self.delay(0.0)
        self.refuse(False)
        self.unstall()

    @property
    def open_connections(self) -> int:
        return len(self._links)

    # --- forwarding (proxy thread) -------------------------------------------------------------
    async def _handle(self, cr: asyncio.StreamReader, cw: asyncio.StreamWriter) -> None:
        self.accepted += 1
        if self._refuse:
            _reset(cw)
            return
        try:
            ur, uw = await asyncio.open_connection(*self.upstream)
        except OSError:  # nothing listens upstream (server down): the client sees a reset
            _reset(cw)
            return
        flowing = asyncio.Event()
        if not self._stall_new:
            flowing.set()
        tasks = (asyncio.ensure_future(self._pump(cr, uw, flowing)), asyncio.ensure_future(self._pump(ur, cw, flowing)))
        link = (cw, uw, tasks, flowing)
        self._links.add(link)
        try:
            await asyncio.gather(*tasks)
        except (asyncio.CancelledError, OSError):
            pass
        finally:
            if link in self._links:  # ended by a peer, not by drop(): pass the close on
                self._links.discard(link)
                for t in tasks:
                    t.cancel()
                for w in (cw, uw):
                    w.transport.abort()

    async def _pump(self, src: asyncio.StreamReader, dst: asyncio.StreamWriter, flowing: asyncio.Event) -> None:
        """One direction: a reader that timestamps chunks and a writer that sends each at
        arrival + delay (pipelined), both pausing while stalled."""
        q: asyncio.Queue = asyncio.Queue()

        async def read():
            try:
                while True:
                    await flowing.wait()
                    data = await src.read(_CHUNK)
                    q.put_nowait((self._loop.time() + self._delay, data))
                    if not data:
                        return
            except OSError:  # reset by the source: tell the writer, which ends the link
                q.put_nowait((0.0, None))

        reader = asyncio.ensure_future(read())
        try:
            while True:
                due, data = await q.get()
                wait = due - self._loop.time()
                if wait > 0:
                    await asyncio.sleep(wait)
                await flowing.wait()
                if data is None:
                    raise ConnectionResetError("source reset")
                if not data:  # EOF from the source: half-close toward the destination
                    with contextlib.suppress(OSError):
                        dst.write_eof()
                    return
                dst.write(data)
                await dst.drain()
        finally:
            reader.cancel()

    def close(self) -> None:
        if self._loop.is_closed():
            return
        with contextlib.suppress(Exception):
            self.drop()
        self._server.close()
        with contextlib.suppress(Exception):
            self._call(self._server.wait_closed(), timeout=2.0)
        self._loop.call_soon_threadsafe(self._loop.stop)
        self._thread.join(5)
        if not self._thread.is_alive():
            self._loop.close()

    def __enter__(self) -> FaultProxy:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class ReorderProxy:
    """gRPC proxy for Drive only, 127.0.0.1:``port`` -> ``upstream`` ("host:port"). While
    ``reorder`` is True each response is held and released right after the next one (pairs
    swapped); a response still held when the upstream stream ends is released then."""

    def __init__(self, upstream: str, reorder: bool = False):
        self.reorder = bool(reorder)
        self.forwarded = 0  # responses passed to clients
        self.swapped = 0    # responses released after their successor
        unlimited = [("grpc.max_receive_message_length", -1), ("grpc.max_send_message_length", -1)]
        self._channel = grpc.insecure_channel(upstream, options=unlimited)
        self._drive = self._channel.stream_stream(DRIVE_METHOD)  # no (de)serializers: raw bytes
        self._server = grpc.server(futures.ThreadPoolExecutor(max_workers=8, thread_name_prefix="reorderproxy"),
                                   options=unlimited)
        handler = grpc.stream_stream_rpc_method_handler(self._forward)  # no (de)serializers either

        class _Generic(grpc.GenericRpcHandler):
            def service(self, details):
                return handler if details.method == DRIVE_METHOD else None

        self._server.add_generic_rpc_handlers((_Generic(),))
        self.port = self._server.add_insecure_port("127.0.0.1:0")
        self._server.start()

    @property
    def address(self) -> str:
        return f"127.0.0.1:{self.port}"

    def _forward(self, request_iterator, context):
        md = [(k, v) for k, v in context.invocation_metadata() if not k.startswith((":", "grpc-")) and k != "user-agent"]
        call = self._drive(request_iterator, metadata=md)
        context.add_callback(call.cancel)  # client gone -> upstream stream cancelled
        held: bytes | None = None
        try:
            for resp in call:
                if held is None and self.reorder:
                    held = resp
                    continue
                self.forwarded += 1
                yield resp
                if held is not None:
                    self.forwarded += 1
                    self.swapped += 1
                    yield held
                    held = None
        except grpc.RpcError as e:
            if held is not None:
                yield held
            with contextlib.suppress(Exception):
                context.set_trailing_metadata(e.trailing_metadata() or ())
            context.abort(e.code(), e.details() or "")
        if held is not None:
            yield held

    def close(self) -> None:
        self._server.stop(0).wait(5)
        self._channel.close()

    def __enter__(self) -> ReorderProxy:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
