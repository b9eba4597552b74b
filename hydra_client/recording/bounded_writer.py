"""The queue and writer thread both recorders write through: the robot's
(:class:`.session_recorder.SessionRecorder`) and the server's ``--record``
(:class:`hydra_server.serving.recording.recorder.Recorder`). Standard library only, so the robot
install needs nothing for it."""
from __future__ import annotations

import logging
import queue
import threading
from typing import Any

__all__ = ["BoundedWriter"]

log = logging.getLogger(__name__)


class BoundedWriter:
    """A bounded queue drained by one writer thread: ``submit`` never blocks (a full queue drops
    the record and counts it), a writer failure disables writing with one logged error, ``close``
    writes what is queued and finishes. Subclasses give ``_write(record)`` and ``_finish()`` (run
    once on the writer thread at the end, after a failure too), then call ``_start()``. Shared with
    the server's ``--record`` (hydra_server.serving.recording.recorder).

    Args:
        where: what is written to, for the log line (``recording to WHERE disabled: ...``).
        queue_size: records waiting for the writer.
        on_drop, on_error: optional callbacks (metrics) for a dropped record and the one failure.
        logger: where the failure is logged.
    """

    def __init__(self, where: Any, queue_size: int, *, name: str = "hydra-recorder", on_drop=None, on_error=None,
                 logger: logging.Logger = log):
        self._where, self._log = where, logger
        self._queue: queue.Queue = queue.Queue(maxsize=int(queue_size))
        self._on_drop, self._on_error = on_drop, on_error
        self.dropped = 0
        self.written = 0
        self.failed: str | None = None  # the error that disabled writing
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)

    def _start(self) -> None:
        self._thread.start()

    @property
    def enabled(self) -> bool:
        return self.failed is None and not self._stop.is_set()

    def submit(self, record: Any) -> bool:
        """Queue one record for writing; False when dropped (queue full) or writing is off."""
        if not self.enabled:
            return False
        try:
            self._queue.put_nowait(record)
            return True
        except queue.Full:
            self.dropped += 1
            if self._on_drop is not None:
                self._on_drop()
            return False

    def _write(self, record: Any) -> None:
        raise NotImplementedError

    def _finish(self) -> None:
        raise NotImplementedError

    def _fail(self, e: BaseException) -> None:
        self.failed = f"{type(e).__name__}: {e}"
        self._log.error("recording to %s disabled: %s", self._where, self.failed)
        if self._on_error is not None:
            self._on_error()
        while True:  # free what is queued: nothing more will be written
            try:
                self._queue.get_nowait()
            except queue.Empty:
                break

    def _run(self) -> None:
        while True:
            try:
                record = self._queue.get(timeout=0.1)
            except queue.Empty:
                if self._stop.is_set():
                    break
                continue
            if self.failed is not None:
                continue
            try:
                self._write(record)
                self.written += 1
            except Exception as e:  # noqa: BLE001 -- any writer failure ends recording, never its caller
                self._fail(e)
        try:
            self._finish()
        except Exception as e:  # noqa: BLE001 -- after a failure the file is broken already: logged once
            if self.failed is None:
                self._fail(e)

    def close(self, timeout: float = 10.0) -> None:
        """Write what is queued (for up to ``timeout`` seconds), then finish. Idempotent."""
        self._stop.set()
        if self._thread.is_alive() and threading.current_thread() is not self._thread:
            self._thread.join(timeout)
