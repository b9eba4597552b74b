"""What ``hydra-server`` checks before it loads a model: the ``--record`` directory can be
written and the ports it will listen on are free. Each error names the flag, so a typo costs a
second, not a model load and a server that said it was ready. A check passed here can still fail
later (another process may take the port in between); the server's own errors name the port then.
"""

from __future__ import annotations

import errno
import logging
import os
import shutil
import socket
import tempfile
from pathlib import Path

__all__ = ["check_port_free", "check_record_dir"]

log = logging.getLogger(__name__)


def check_record_dir(flag: str, path: str | os.PathLike, max_mb: float) -> None:
    """``path`` exists as a directory (created if missing) that this process can write a file in;
    OSError naming ``flag`` otherwise. Warns when the disk has less room than one file."""
    d = Path(path)
    try:
        d.mkdir(parents=True, exist_ok=True)
    except FileExistsError:
        raise OSError(f"{flag} {d}: not a directory") from None
    except OSError as e:
        raise OSError(f"{flag} {d}: cannot create the directory: {e.strerror or e}") from None
    if not d.is_dir():
        raise OSError(f"{flag} {d}: not a directory")
    try:  # permissions alone do not say (root, read-only mounts): write a file
        fd, probe = tempfile.mkstemp(prefix=".hydra-write-check-", dir=d)
        os.close(fd)
        os.unlink(probe)
    except OSError as e:
        raise OSError(f"{flag} {d}: cannot write a file there: {e.strerror or e}") from None
    free = shutil.disk_usage(d).free
    if free < max_mb * 1024 * 1024:
        log.warning("%s %s: %.0f MiB free on its disk, less than one file (--record-max-mb %g): recording stops "
                    "when the disk is full (planning goes on)", flag, d, free / 2 ** 20, max_mb)


def check_port_free(flag: str, host: str, port: int | None) -> None:
    """Nothing listens on ``host:port`` (None and 0, any free port, pass); OSError naming ``flag``
    and the port otherwise (in use, not allowed, an address that is not this machine's)."""
    if not port:
        return
    name = host.strip("[]")
    try:
        family, kind, proto, _, address = socket.getaddrinfo(name, port, type=socket.SOCK_STREAM,
                                                             flags=socket.AI_PASSIVE)[0]
    except socket.gaierror as e:
        raise OSError(f"{flag} {port}: cannot resolve the listen address {host!r}: {e.strerror}") from None
    with socket.socket(family, kind, proto) as probe:
        # As the servers bind: an earlier run's connections in TIME_WAIT do not hold the port, a
        # listener does (Linux refuses this bind while another socket listens there).
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            probe.bind(address)
            probe.listen(1)
        except OSError as e:
            why = "already in use" if e.errno == errno.EADDRINUSE else (e.strerror or str(e))
            raise OSError(f"{flag} {port}: cannot listen on {host}:{port}: {why}") from None
