"""``python -m hydra_server.grpc_health_probe``: exit 0 when a hydra-server answers SERVING on
``grpc.health.v1`` (Docker's HEALTHCHECK, and other probes where the grpc_health_probe binary is
not installed).

Imports only grpc and the health stubs (no torch), so a probe costs milliseconds, not seconds.
Exit codes: 0 SERVING, 1 NOT_SERVING or unknown service, 2 unreachable or timed out.
"""
from __future__ import annotations

import argparse
import math
import sys

import grpc
from grpc_health.v1 import health_pb2, health_pb2_grpc


def check(address: str, service: str = "", timeout: float = 3.0) -> int:
    """The exit code for one Check of ``service`` ("" = the whole server) at ``address``."""
    try:
        with grpc.insecure_channel(address) as channel:
            resp = health_pb2_grpc.HealthStub(channel).Check(health_pb2.HealthCheckRequest(service=service),
                                                             timeout=timeout)
    except grpc.RpcError as e:
        code = e.code()
        print(f"healthcheck {address}: {code.name if code else 'error'}: {e.details()}", file=sys.stderr)
        return 1 if code == grpc.StatusCode.NOT_FOUND else 2
    status = health_pb2.HealthCheckResponse.ServingStatus.Name(resp.status)
    print(f"healthcheck {address}: {status}")
    return 0 if resp.status == health_pb2.HealthCheckResponse.SERVING else 1


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m hydra_server.grpc_health_probe", description=__doc__.splitlines()[0])
    ap.add_argument("--address", default="127.0.0.1:50051", help="HOST:PORT of the server")
    ap.add_argument("--service", default="", help="service name to check ('' = the whole server)")
    ap.add_argument("--timeout", type=float, default=3.0, help="seconds")
    args = ap.parse_args(argv)
    if not (math.isfinite(args.timeout) and 0 < args.timeout <= 3600):  # inf would never end the probe
        ap.error(f"--timeout={args.timeout} is invalid: expected finite seconds in (0, 3600]")
    return check(args.address, args.service, args.timeout)


if __name__ == "__main__":
    sys.exit(main())
