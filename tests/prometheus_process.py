"""A real Prometheus server (Debian's ``prometheus`` binary) on loopback for tests: the config they
give it, a temporary TSDB, a free port, and its HTTP API read as JSON. ``PROMETHEUS`` is None
where the binary is not installed; tests skip then (``.ci/run`` installs it).
"""
from __future__ import annotations

import json
import shutil
import socket
import subprocess
import time
import urllib.error
import urllib.parse
import urllib.request
from collections.abc import Callable
from pathlib import Path
from typing import Any

import yaml

__all__ = ["PROMETHEUS", "Prometheus", "free_port"]

PROMETHEUS = shutil.which("prometheus")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Prometheus:
    """``Prometheus(config, workdir)`` writes ``config`` (a prometheus.yml as a dict) under
    ``workdir``, starts the server there and waits until it is ready; ``close()`` stops it."""

    def __init__(self, config: dict, workdir: Path, *, timeout: float = 30.0):
        if PROMETHEUS is None:
            raise FileNotFoundError("prometheus is not on PATH (Debian package 'prometheus')")
        workdir.mkdir(parents=True, exist_ok=True)
        (workdir / "prometheus.yml").write_text(yaml.safe_dump(config))
        self.log_path = workdir / "prometheus.log"
        self.base = f"http://127.0.0.1:{free_port()}"
        with open(self.log_path, "w") as log:
            self.proc = subprocess.Popen(
                [PROMETHEUS, f"--config.file={workdir / 'prometheus.yml'}", f"--storage.tsdb.path={workdir / 'data'}",
                 f"--web.listen-address={self.base.removeprefix('http://')}"],
                stdout=subprocess.DEVNULL, stderr=log)
        try:
            self.wait_for(self._ready, timeout, "prometheus ready")
        except BaseException:
            self.close()
            raise

    def _ready(self) -> bool:
        try:
            with urllib.request.urlopen(f"{self.base}/-/ready", timeout=2) as r:
                return r.status == 200
        except OSError:
            return False

    def get(self, path: str, **params: Any) -> dict:
        """GET ``path`` of the HTTP API; a bad query's 400 comes back as its JSON error body."""
        url = f"{self.base}{path}?{urllib.parse.urlencode(params)}"
        try:
            with urllib.request.urlopen(url, timeout=10) as r:
                return json.loads(r.read())
        except urllib.error.HTTPError as e:
            return json.loads(e.read())

    def query(self, expr: str, at: float | None = None) -> dict:
        """An instant query, now or at unix time ``at``: the API's whole answer (status, data, error)."""
        return self.get("/api/v1/query", query=expr, **({} if at is None else {"time": f"{at:.3f}"}))

    def wait_for(self, predicate: Callable[[], Any], timeout: float, what: str, every: float = 0.25) -> Any:
        """Poll ``predicate`` until it returns something truthy (returned); AssertionError naming
        ``what`` and the server's last log lines after ``timeout`` seconds or if it exits."""
        deadline = time.monotonic() + timeout
        while True:
            value = predicate()
            if value:
                return value
            if time.monotonic() > deadline or self.proc.poll() is not None:
                raise AssertionError(f"{what}: not within {timeout:g} s; prometheus log:\n{self.log_tail()}")
            time.sleep(every)

    def log_tail(self, chars: int = 2000) -> str:
        return self.log_path.read_text()[-chars:] if self.log_path.exists() else ""

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)
