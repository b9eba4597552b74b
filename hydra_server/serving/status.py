"""What a failed call answers: the servicer's exceptions -> a gRPC status and message.

Status codes (proto/hydra/v1/hydra.proto):

- INVALID_ARGUMENT ``"field: message"`` for anything wrong in the request (the field is named);
- RESOURCE_EXHAUSTED when the worker queue is full, a serving limit is reached (.limits) or the
  device ran out of memory for this request (gRPC itself answers it for over-size messages);
- UNAUTHENTICATED without a known bearer token when the server has tokens (interceptor, .auth);
  PERMISSION_DENIED when a request's robot_id is not its token's robot;
- DEADLINE_EXCEEDED when the call's deadline passed while it waited for the worker;
- UNAVAILABLE while the server drains;
- INTERNAL ``"internal error (request id X)"`` for anything unexpected; the traceback is logged
  server-side with the same id, never sent.
"""

from __future__ import annotations

import contextlib
import logging

import grpc
import torch

from .limits import LimitExceeded
from .wire import WireError
from .worker import DeadlineExpired, QueueFull, WorkerStopped

__all__ = ["Draining", "Undecodable", "NonFinitePlan", "PermissionDenied", "decoded", "validation",
           "is_out_of_memory", "grpc_status", "robot_label", "ROBOT_ID_MAX"]

log = logging.getLogger(__name__)

# Longest robot id echoed in a log line or an error message.
ROBOT_ID_MAX = 64


class Draining(Exception):
    """The server is shutting down and takes no new calls."""


class Undecodable:
    """What the server's request deserializer hands over for bytes that are not a valid message
    of the method's type (see server.add_planner_service): INVALID_ARGUMENT, not UNKNOWN."""

    def __init__(self, type_name: str):
        self.type_name = type_name

    def error(self) -> WireError:
        return WireError("request", f"not a valid {self.type_name} message (corrupt or truncated protobuf bytes)")


def decoded(request):
    """``request``, or the WireError for an :class:`Undecodable`."""
    if isinstance(request, Undecodable):
        raise request.error()
    return request


class NonFinitePlan(RuntimeError):
    """A planner produced NaN/inf: never sent to a robot as a plan (INTERNAL, logged)."""


class PermissionDenied(Exception):
    """An authenticated client asked to act as another robot."""


def is_out_of_memory(e: BaseException) -> bool:
    """A device (CUDA) or host allocation failure: that request was too big for what is free now,
    not a server bug; the next, smaller or later, request can succeed."""
    if isinstance(e, torch.OutOfMemoryError):
        return True
    return isinstance(e, RuntimeError) and ("out of memory" in str(e) or "can't allocate memory" in str(e))


@contextlib.contextmanager
def validation():
    """Request validation: any ValueError raised here is the client's (INVALID_ARGUMENT); the same
    exception from inside the worker would be a server bug (INTERNAL)."""
    try:
        yield
    except WireError:
        raise
    except ValueError as e:
        raise WireError("request", str(e)) from e


def robot_label(robot_id: str) -> str:
    """A robot id as a log field (quoted, truncated; ``-`` for none)."""
    return repr(robot_id[:ROBOT_ID_MAX]) if robot_id else "-"


def grpc_status(e: BaseException, rpc: str, rid: str) -> tuple[grpc.StatusCode, str]:
    """The status and message ``rpc`` (request id ``rid``) ends with for ``e``, logged at the
    level it deserves."""
    if isinstance(e, WireError):
        log.info("%s %s: invalid argument: %s", rpc, rid, e)
        return grpc.StatusCode.INVALID_ARGUMENT, str(e)
    if isinstance(e, (QueueFull, LimitExceeded)):
        log.warning("%s %s: %s", rpc, rid, e)
        return grpc.StatusCode.RESOURCE_EXHAUSTED, str(e)
    if isinstance(e, PermissionDenied):
        log.warning("%s %s: %s", rpc, rid, e)
        return grpc.StatusCode.PERMISSION_DENIED, str(e)
    if is_out_of_memory(e):
        log.error("%s %s: out of memory: %s", rpc, rid, e)
        if torch.cuda.is_available():
            torch.cuda.empty_cache()  # give the cached blocks back before the next request
        return (grpc.StatusCode.RESOURCE_EXHAUSTED,
                f"out of memory on the server's device for this request (request id {rid}); "
                f"retry later or with fewer candidates/iterations")
    if isinstance(e, DeadlineExpired):
        return grpc.StatusCode.DEADLINE_EXCEEDED, str(e)
    if isinstance(e, (Draining, WorkerStopped)):
        return grpc.StatusCode.UNAVAILABLE, "server is draining (shutting down); retry on another server"
    log.error("%s %s: internal error", rpc, rid, exc_info=e)
    return grpc.StatusCode.INTERNAL, f"internal error (request id {rid})"
