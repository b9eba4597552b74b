"""N real hydra-servers on loopback, each on its own gRPC and metrics port, for the tests and
benchmarks that need several: client-side balancing, failover, scraping.

    with Fleet(model, n=2) as fleet:
        client = HydraClient(fleet.target)   # "ipv4:127.0.0.1:P1,127.0.0.1:P2"
        fleet[0].calls("Plan")               # read from server 0's /metrics over HTTP
        fleet[0].kill()                      # hard stop: no NOT_SERVING first, calls cut

In-process servers (:class:`~.server_thread.ServerThread`, each with its own copy of ``model``)
start in a fraction of a second; ``processes=True`` runs each as ``hydra-server --checkpoint
preset:NAME`` instead, where ``kill()`` is a SIGKILL.
"""
from __future__ import annotations

import copy
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.request

__all__ = ["Fleet", "FleetServer", "ProcessServer", "ThreadServer"]


class FleetServer:
    """One server of a fleet: ``port``, ``metrics_port``, ``address``; :meth:`kill` (a crash as
    its clients see it), :meth:`stop` (graceful: drain, then close)."""

    port: int
    metrics_port: int
    alive: bool = True

    @property
    def address(self) -> str:
        return f"127.0.0.1:{self.port}"

    def scrape(self, timeout: float = 5.0) -> str:
        """The /metrics text, as Prometheus would read it."""
        with urllib.request.urlopen(f"http://127.0.0.1:{self.metrics_port}/metrics", timeout=timeout) as r:
            return r.read().decode()

    def value(self, sample: str, **labels: str) -> float:
        """The sum of the scraped ``sample`` (a sample name: ``hydra_drive_sessions_active``,
        ``..._count``, ``..._total``) over the series whose labels include ``labels``."""
        from prometheus_client.parser import text_string_to_metric_families

        return sum(s.value for family in text_string_to_metric_families(self.scrape()) for s in family.samples
                   if s.name == sample and labels.items() <= s.labels.items())

    def calls(self, rpc: str, code: str | None = None) -> int:
        """Finished ``rpc`` calls (with status ``code``, or any): ``hydra_request_duration_seconds_count``."""
        labels = {"rpc": rpc} if code is None else {"rpc": rpc, "code": code}
        return int(self.value("hydra_request_duration_seconds_count", **labels))

    def kill(self) -> None:
        raise NotImplementedError

    def stop(self, grace: float = 1.0) -> None:
        raise NotImplementedError


class ThreadServer(FleetServer):
    """A :class:`~.server_thread.ServerThread` with a metrics port."""

    def __init__(self, model, **fields):
        from .server_thread import ServerThread

        fields.setdefault("metrics_port", 0)
        self.thread = ServerThread(model, **fields)
        self.server = self.thread.server
        self.port, self.metrics_port = self.thread.port, self.server.metrics_port

    def warm_up(self) -> None:
        """Run the warm-up of a server started with ``warm_up=False``: health turns SERVING."""
        self.thread._call(self.server.warm_up())

    def drain(self) -> None:
        """Start draining (health NOT_SERVING, new calls UNAVAILABLE) and stay so, listener open."""
        self.thread._call(self.server.begin_drain())

    def kill(self) -> None:
        """Close the listener and cut every call at once, without the drain (no NOT_SERVING first:
        health-checking clients learn of it from the closed connections, as after a crash);
        then free the worker and the metrics port."""
        if self.alive:
            self.alive = False
            self.thread._call(self.server._server.stop(None))
            self.thread.stop(grace=0.0)

    def stop(self, grace: float = 1.0) -> None:
        if self.alive:
            self.alive = False
            self.thread.stop(grace=grace)


def _free_port() -> int:
    # hydra-server's --metrics-port 0 means "off", so the metrics port is picked here.
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class ProcessServer(FleetServer):
    """``hydra-server --checkpoint preset:NAME`` in a child process (one torch thread).
    :meth:`wait_ready` parses the port from its log; call it before using the server."""

    def __init__(self, preset: str = "tiny", *, args: tuple = ()):
        self.metrics_port = _free_port()
        env = {**os.environ, "OMP_NUM_THREADS": "1", "GRPC_VERBOSITY": "ERROR",
               "PYTHONPATH": os.pathsep.join(p for p in (os.getcwd(), os.environ.get("PYTHONPATH")) if p)}
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "hydra_server.serving.cli", "--checkpoint", f"preset:{preset}", "--device", "cpu",
             "--port", "0", "--metrics-port", str(self.metrics_port), "--no-reflection", "--log-level", "INFO",
             *args], stderr=subprocess.PIPE, text=True, env=env)
        self.log: list[str] = []
        self.port = 0

    def wait_ready(self, timeout: float = 120.0) -> None:
        deadline = time.monotonic() + timeout
        while not self.port and time.monotonic() < deadline:
            line = self.proc.stderr.readline()
            if not line:
                break
            self.log.append(line)
            m = re.search(r"hydra-server ready: .* port (\d+)", line)
            self.port = int(m.group(1)) if m else 0
        if not self.port:
            self.kill()
            raise RuntimeError("hydra-server did not start:\n" + "".join(self.log[-20:]))
        # Keep reading, so the server never blocks on a full stderr pipe.
        threading.Thread(target=lambda: self.log.extend(self.proc.stderr), daemon=True).start()

    def kill(self) -> None:
        """SIGKILL: the kernel closes its sockets; no GOAWAY, no drain."""
        if self.alive:
            self.alive = False
            self.proc.kill()
            self.proc.wait(10)

    def stop(self, grace: float = 1.0) -> None:
        """SIGTERM: the server drains for its --grace (5 s unless ``args`` says otherwise)."""
        if self.alive:
            self.alive = False
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(grace + 30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)


class Fleet:
    """``n`` servers on loopback: in this process (a copy of ``model`` each, ``fields`` are
    :class:`~hydra_server.serving.config.ServerConfig` fields; the last ``cold`` of them skip the
    warm-up and report NOT_SERVING until :meth:`ThreadServer.warm_up`, like a replacement still
    loading), or with ``processes=True`` ``hydra-server`` child processes of ``preset``
    (``args``: more flags), started in parallel. Indexable; :attr:`target` names all of them for
    one client. A context manager."""

    def __init__(self, model=None, n: int = 2, *, cold: int = 0, processes: bool = False, preset: str = "tiny",
                 args: tuple = (), **fields):
        if not (isinstance(n, int) and n >= 1):
            raise ValueError(f"n={n!r} is invalid: expected an integer >= 1")
        if processes == (model is not None):
            raise ValueError("model: give a model for in-process servers, or processes=True without one")
        if not (isinstance(cold, int) and 0 <= cold <= n) or (cold and processes):
            raise ValueError(f"cold={cold!r} is invalid: expected 0..n servers, in-process only")
        self.servers: list[FleetServer] = []
        try:
            if processes:
                self.servers = [ProcessServer(preset, args=args) for _ in range(n)]
                for s in self.servers:
                    s.wait_ready()
            else:
                for i in range(n):
                    self.servers.append(ThreadServer(model if i == 0 else copy.deepcopy(model),
                                                     warm_up=i < n - cold, **fields))
        except BaseException:
            self.close()
            raise

    @property
    def addresses(self) -> list[str]:
        return [s.address for s in self.servers]

    @property
    def target(self) -> str:
        """One gRPC target for every server, dead ones included (a client's list is fixed)."""
        return "ipv4:" + ",".join(self.addresses)

    def __getitem__(self, i: int) -> FleetServer:
        return self.servers[i]

    def __len__(self) -> int:
        return len(self.servers)

    def __iter__(self):
        return iter(self.servers)

    def close(self) -> None:
        for s in self.servers:
            s.kill()

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()
