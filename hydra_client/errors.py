"""The one exception the client raises for a failed RPC."""
from __future__ import annotations

import re
from typing import Optional

import grpc

__all__ = ["HydraError", "from_rpc_error"]

# Trailing-metadata keys a server may use for the request id (gRPC keys are lower case).
_REQUEST_ID_KEYS = ("request-id", "x-request-id", "hydra-request-id", "request_id")
# Fallback: the id quoted in the status details, e.g. "internal error (request id 3f2a...)".
_REQUEST_ID_RE = re.compile(r"request[ _-]?id[\s:=]+\"?([A-Za-z0-9_.\-]+)", re.IGNORECASE)

# Codes worth retrying after a pause: the server is draining/unreachable, busy, or was too slow.
_RETRYABLE = {grpc.StatusCode.UNAVAILABLE, grpc.StatusCode.RESOURCE_EXHAUSTED, grpc.StatusCode.DEADLINE_EXCEEDED}


class HydraError(Exception):
    """A failed call to hydra-server.

    Attributes:
        code: the ``grpc.StatusCode`` (None when the failure did not come with one).
        code_name: its name, e.g. "INVALID_ARGUMENT", "DEADLINE_EXCEEDED", "UNAVAILABLE".
        details: the server's message (for INVALID_ARGUMENT it names the offending field).
        request_id: the server's request id when it sent one (INTERNAL errors carry it; it is
            also in the server log), else None.
    """

    def __init__(self, code: Optional[grpc.StatusCode], details: str = "", request_id: Optional[str] = None):
        self.code = code
        self.code_name = code.name if code is not None else "UNKNOWN"
        self.details = details or ""
        self.request_id = request_id
        msg = f"{self.code_name}: {self.details}" if self.details else self.code_name
        if request_id and request_id not in self.details:
            msg += f" (request id {request_id})"
        super().__init__(msg)

    @property
    def retryable(self) -> bool:
        """True for UNAVAILABLE, RESOURCE_EXHAUSTED and DEADLINE_EXCEEDED."""
        return self.code in _RETRYABLE


def _request_id(err: grpc.RpcError, details: str) -> Optional[str]:
    trailing = None
    try:
        trailing = err.trailing_metadata()
    except Exception:  # not every RpcError is a Call
        pass
    for key, value in trailing or ():
        if key.lower() in _REQUEST_ID_KEYS:
            return value.decode() if isinstance(value, bytes) else str(value)
    m = _REQUEST_ID_RE.search(details or "")
    return m.group(1) if m else None


def from_rpc_error(err: grpc.RpcError) -> HydraError:
    """Wrap a ``grpc.RpcError`` (keeping its status code, details and any request id)."""
    code = details = None
    try:
        code = err.code()
        details = err.details()
    except Exception:  # an RpcError that is not a Call (e.g. raised by an interceptor)
        details = str(err)
    details = details or ""
    return HydraError(code, details, _request_id(err, details))
