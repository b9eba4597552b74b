"""A real hydra-server (``create_server``) on its own event loop thread, as in production, for tests
and benchmarks that need one in their process (torch and hydra_server.serving are imported only
when one is started)."""
from __future__ import annotations

import asyncio
import contextlib
import threading

__all__ = ["ServerThread"]


class ServerThread:
    """A real hydra-server (``create_server``) on its own event loop thread. ``stop()`` kills it
    mid-call like a crash would (grace 0); ``port`` binds a given port (e.g. to restart on it)."""

    def __init__(self, model, port: int = 0, **kwargs):
        from hydra_server.serving.server import create_server

        self.loop = asyncio.new_event_loop()
        self.thread = threading.Thread(target=self.loop.run_forever, name="hydra-server", daemon=True)
        self.thread.start()
        kwargs.setdefault("reflection", False)
        self.server, self.port = self._call(create_server(model, port=port, **kwargs))
        self.stopped = False

    def _call(self, coro, timeout: float = 60.0):
        return asyncio.run_coroutine_threadsafe(coro, self.loop).result(timeout)

    @property
    def address(self) -> str:
        return f"127.0.0.1:{self.port}"

    def stop(self, grace: float = 0.0) -> None:
        if self.stopped:
            return
        self.stopped = True
        with contextlib.suppress(Exception):
            self._call(self.server.stop(grace=grace))
        self.loop.call_soon_threadsafe(self.loop.stop)
        self.thread.join(10)
